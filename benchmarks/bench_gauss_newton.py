"""The Gauss-Newton reverse pass of unverified designs, at the paper's scale: how good a direction is it?

`python -m benchmarks.bench_gauss_newton` writes `benchmarks/results/gauss_newton.json`.
The default tuning objective (`tuning.TuningConfig()`: the design's online
law flown on 270 / 300 / 330 kg plants, 50 s at Ts = 0.01 s, N = 5000) and
its gradient in the log-weights, from the paper's weights:

- hover (a verified optimum): the exact KKT gradient against the
  Gauss-Newton one (`kkt_cotangents(..., exact=False)`, forced here at the
  verified design by tracing the reverse pass with `kkt.is_verified`
  answering False): cosine and length ratio;
- per scenario: a central difference of the objective along -g/|g|, g the
  gradient the tuning uses (exact where verified, else Gauss-Newton), both
  ends re-solved from the same warm start, against g's own slope -|g|.

Enables float64 itself. `--scenarios` (default hover,tracking1), `--steps`.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from duhsls_jax import provenance  # noqa: E402
from duhsls_jax.control import ilqr  # noqa: E402
from duhsls_jax.control.ilqr import kkt  # noqa: E402
from duhsls_jax.model.params import Params  # noqa: E402
from duhsls_jax.studies import scenarios, tuning  # noqa: E402

from .common import RESULTS_DIR, machine_info, write_json  # noqa: E402


def _flat(tree):
    return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])


def _along(log_weights, direction, h):
    leaves, treedef = jax.tree.flatten(log_weights)
    parts = np.split(h * direction, np.cumsum([x.size for x in leaves])[:-1])
    return jax.tree.unflatten(treedef, [x + jnp.asarray(p).reshape(x.shape) for x, p in zip(leaves, parts)])


def bench_scenario(name, steps, log=print) -> dict:
    config = tuning.TuningConfig()
    solver, params = config.solver(), Params()
    problem = scenarios.scenario_problem(name, duration=config.duration, ts=config.ts, params=params)
    problems = tuning.stack_trees([problem])
    start = tuning.stack_trees([ilqr.initial_guess(problem, "lqr", dataclasses.replace(solver,
                                                                                        differentiable=False))])
    payloads, weights = jnp.asarray(config.plant_payloads), tuning.paper_log_weights()

    def value_and_grad(log_weights, guess):
        t0 = time.perf_counter()
        (value, aux), grads = tuning.objective_and_grad(log_weights, params, problems, guess, payloads,
                                                        config.coefficients, config=solver, argnums=(0,),
                                                        unverified="gauss_newton")
        grad = _flat(grads[0])
        return float(value), aux, grad, time.perf_counter() - t0

    _, first, _, first_s = value_and_grad(weights, start)  # from the LQR guess; then from its design
    warm = first["guess"]
    value, aux, grad, call_s = value_and_grad(weights, warm)
    record = {"objective": value, "status": ilqr.status_name(int(aux["status"][0])),
              "kkt_residual": float(aux["kkt_residual"][0]), "first_call_s": first_s, "call_s": call_s,
              "exact": bool(kkt.is_verified(aux["status"][0], aux["kkt_residual"][0]))}
    log(f"{name}: objective {value:.6g}, {record['status']}, KKT residual {record['kkt_residual']:.1e}")
    if record["exact"]:
        verified = kkt.is_verified
        kkt.is_verified = lambda status, residual: jnp.zeros((), bool)
        try:
            jax.clear_caches()
            gauss_newton = value_and_grad(weights, warm)[2]
        finally:
            kkt.is_verified = verified
            jax.clear_caches()
        record["gauss_newton_cosine"] = float(grad @ gauss_newton / np.linalg.norm(grad)
                                              / np.linalg.norm(gauss_newton))
        record["gauss_newton_length_ratio"] = float(np.linalg.norm(gauss_newton) / np.linalg.norm(grad))
        log(f"  Gauss-Newton against exact: cosine {record['gauss_newton_cosine']:.4f}, length ratio "
            f"{record['gauss_newton_length_ratio']:.3f}")
    direction = -grad / np.linalg.norm(grad)
    record["slope"] = float(grad @ direction)
    record["differences"] = {}
    for h in steps:
        ends = [float(tuning.objective_value(_along(weights, direction, sign * h), params, problems, warm,
                                             payloads, config.coefficients, config=solver)[0])
                for sign in (1.0, -1.0)]
        record["differences"][f"{h:g}"] = (ends[0] - ends[1]) / (2 * h)
        log(f"  along -g/|g|, h = {h:g}: difference {record['differences'][f'{h:g}']:.6g}, "
            f"slope of g {record['slope']:.6g}")
    return record


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="hover,tracking1")
    parser.add_argument("--steps", default="1e-2,1e-3", help="step sizes along the direction, log units")
    parser.add_argument("--output", type=Path, default=RESULTS_DIR / "gauss_newton.json")
    args = parser.parse_args(argv)
    steps = [float(h) for h in args.steps.split(",")]
    started = provenance.start()
    results = {"machine": machine_info(), "settings": "tuning.TuningConfig() defaults, paper's weights",
               "scenarios": {name: bench_scenario(name, steps) for name in args.scenarios.split(",")}}
    write_json(args.output, results, started)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
