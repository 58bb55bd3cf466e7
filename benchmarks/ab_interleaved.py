"""Interleaved A/B of the solver: a base checkout against this tree, in one process, calls alternated.

    python -m benchmarks.ab_interleaved /path/to/base/checkout --horizons 1000,5000 --rounds 15

The base checkout's `duhsls_jax` is copied into a temporary directory as
`duhsls_base` (the package imports itself relatively), so both versions load
side by side. For each horizon (hover problem, Ts = 0.01 s, float64, RK4, the
LQR guess) it compiles, in each version, `ilqr.solve_unchecked`, one `ilqr.iteration`
and `linearize` (lowering and XLA compile times apart for the solver), then
times them in rounds whose order alternates (base first in even rounds), so a
drift of the shared machine's speed falls on both alike. Writes a JSON of
medians and minima (ms), compile times (s) and each solution (iterations,
cost, status) to `<output-dir>/<name>.json` (default `benchmarks/results/`).
"""

from __future__ import annotations

import importlib
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from duhsls_jax import provenance

from .common import base_comparison_args, machine_info, write_json

SOLVE_ROUNDS = 5  # whole solves take seconds: fewer rounds


def _compiled(package: str, n: int) -> tuple[dict, dict]:
    front = importlib.import_module(package)  # the front door's names are the stable API
    ilqr, scenarios, linearize_fn = front.ilqr, front.scenarios, front.linearize
    config = ilqr.ILQRConfig(ts=0.01)
    problem = scenarios.scenario_problem("hover", duration=n * 0.01, ts=0.01, dtype=jnp.float64)
    guess = jax.block_until_ready(ilqr.initial_guess(problem, "lqr", config))
    loop = jax.block_until_ready(ilqr.initial_loop(problem, guess, config))
    start = time.perf_counter()
    lowered = ilqr.solve_unchecked.lower(problem, guess, config)
    lowered_at = time.perf_counter()
    solve = lowered.compile()
    compiled_at = time.perf_counter()
    iteration = jax.jit(lambda p, state: ilqr.iteration(config, p, state)).lower(problem, loop).compile()
    step = config.step
    linearize = jax.jit(lambda p, s: linearize_fn(step, s.states, s.controls, p.params))
    linearize = linearize.lower(problem, loop).compile()
    solution = solve(problem, guess)
    record = {"solver_lower_s": lowered_at - start, "solver_compile_s": compiled_at - lowered_at,
              "iterations": int(solution.iterations), "cost": float(solution.cost),
              "status": int(solution.status)}
    calls = {"linearize": lambda: linearize(problem, loop), "iteration": lambda: iteration(problem, loop),
             "solve": lambda: solve(problem, guess)}
    return record, calls


def main(argv=None) -> None:
    args = base_comparison_args(argv, __doc__.split("\n")[0], 15, "ab_interleaved",
                                "a checkout of the base version (its duhsls_jax/ is copied)")
    jax.config.update("jax_enable_x64", True)
    copy = Path(tempfile.mkdtemp()) / "duhsls_base"
    shutil.copytree(args.base / "duhsls_jax", copy)
    sys.path.insert(0, str(copy.parent))
    started = provenance.start()
    results = {"machine": machine_info(), "base": Path(args.base).name, "rounds": args.rounds, "horizons": {}}
    for n in (int(v) for v in args.horizons.split(",")):
        records, calls = {}, {}
        for tag, package in (("base", "duhsls_base"), ("new", "duhsls_jax")):
            records[tag], calls[tag] = _compiled(package, n)
        samples = {tag: {name: [] for name in calls[tag]} for tag in calls}
        for r in range(args.rounds):
            for name in ("linearize", "iteration", "solve"):
                if name == "solve" and r >= SOLVE_ROUNDS:
                    continue
                for tag in ("base", "new") if r % 2 == 0 else ("new", "base"):
                    call = calls[tag][name]
                    if r == 0:
                        jax.block_until_ready(call())  # warm-up
                    start = time.perf_counter()
                    jax.block_until_ready(call())
                    samples[tag][name].append(time.perf_counter() - start)
        for tag in records:
            for name, values in samples[tag].items():
                records[tag][f"{name}_median_ms"] = 1e3 * statistics.median(values)
                records[tag][f"{name}_min_ms"] = 1e3 * min(values)
        results["horizons"][n] = records
        print(n, json.dumps(records, indent=1), flush=True)
    args.output_dir.mkdir(parents=True, exist_ok=True)
    path = args.output_dir / f"{args.name}.json"
    write_json(path, results, started)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
