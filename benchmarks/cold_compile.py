"""Cold compile time of the whole solver: a fresh process per measurement, two checkouts alternating.

    python -m benchmarks.cold_compile /path/to/base/checkout --horizons 1000,5000 --rounds 3

Each measurement runs in its own Python process with the persistent
compilation cache off and the checkout's directory first on `sys.path`, builds
the hover problem (Ts = 0.01 s, float64, RK4, the LQR guess) and times
lowering and XLA compilation of `ilqr.solve_unchecked` apart. Base and this tree
alternate, so a drift of the shared machine's speed falls on both alike.
Writes `<output-dir>/<name>.json` (default `benchmarks/results/`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from duhsls_jax import provenance

from .common import base_comparison_args, machine_info, write_json

_CHILD = """
import json, sys, time
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from duhsls_jax import ilqr, scenarios
n = int(sys.argv[1])
config = ilqr.ILQRConfig(ts=0.01)
problem = scenarios.scenario_problem("hover", duration=n * 0.01, ts=0.01, dtype=jnp.float64)
guess = jax.block_until_ready(ilqr.initial_guess(problem, "lqr", config))
start = time.perf_counter()
lowered = ilqr.solve_unchecked.lower(problem, guess, config)
lowered_at = time.perf_counter()
lowered.compile()
print(json.dumps({"lower_s": lowered_at - start, "compile_s": time.perf_counter() - lowered_at}))
"""


def _measure(tree: Path, n: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), JAX_ENABLE_COMPILATION_CACHE="false")
    out = subprocess.run([sys.executable, "-c", _CHILD, str(n)], env=env, cwd=tree, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> None:
    args = base_comparison_args(argv, __doc__.split("\n")[0], 3, "cold_compile",
                                "a checkout of the base version")
    trees = {"base": args.base.resolve(), "new": Path(__file__).resolve().parents[1]}
    started = provenance.start()
    results = {"machine": machine_info(), "base": trees["base"].name, "rounds": args.rounds, "runs": []}
    for n in (int(v) for v in args.horizons.split(",")):
        for r in range(args.rounds):
            for tag in (("base", "new") if r % 2 == 0 else ("new", "base")):
                record = {"tree": tag, "horizon": n, "round": r, **_measure(trees[tag], n)}
                results["runs"].append(record)
                print(json.dumps(record), flush=True)
    args.output_dir.mkdir(parents=True, exist_ok=True)
    path = args.output_dir / f"{args.name}.json"
    write_json(path, results, started)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
