"""The receding horizon's closed-loop gradient in the weights: its cost, and against central differences.

`python -m benchmarks.bench_tuning_mpc [--duration 2] [--payload 340] [--repeats 3]`

The objective of `duhsls tune --controller mpc` (`tuning.mpc.training_objective`:
the hover of Table 4 flown by the receding horizon of `tuning.MPC_TUNING`,
cut to `--duration`, on one plant of `--payload` kg, scored by
`ObjectiveCoefficients()`) at the paper's weights. Reports the compile and
call times of its value and of its value and gradient, the gradient's norm
(over log Q and log R) and its entries for log Q[0, 0] and log R[2, 2], and
the central differences of the value along each for steps 1e-6 to 1e-2 (log
units), with the share of the samples whose thrust angles sit at a limit.
Writes benchmarks/results/tuning_mpc_gradient.json (`--output`);
`--duration 10 --output benchmarks/results/tuning_mpc_gradient_10s.json`
is the default tuning's flight length.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from duhsls_jax import provenance  # noqa: E402
from duhsls_jax.control import mpc  # noqa: E402
from duhsls_jax.model.params import Params, control_limits  # noqa: E402
from duhsls_jax.model.simulation import simulate  # noqa: E402
from duhsls_jax.studies import scenarios, tuning  # noqa: E402
from duhsls_jax.studies.tuning import mpc as mpc_tuning  # noqa: E402

from .common import RESULTS_DIR, machine_info, time_jitted, write_json  # noqa: E402

FD_STEPS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
ENTRIES = (("log_q", 0), ("log_r", 2))  # log Q[0, 0] (x_s), log R[2, 2] (lambda_1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0, help="flight, s (default %(default)s)")
    parser.add_argument("--payload", type=float, default=340.0, help="plant m3, kg (default %(default)s)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--output", type=Path, default=RESULTS_DIR / "tuning_mpc_gradient.json")
    args = parser.parse_args(argv)
    started = provenance.start()
    config = dataclasses.replace(tuning.MPC_TUNING, duration=args.duration)
    problem = scenarios.scenario_problem("hover", duration=config.duration, ts=config.ts)
    payloads = jnp.asarray([args.payload])
    static = {"config": config.mpc_config(), "integrator": config.integrator}

    def value(log_weights):
        return mpc_tuning.training_objective(log_weights, Params(), problem, payloads, config.coefficients,
                                             **static)[0]

    def value_and_grad(log_weights):
        return jax.value_and_grad(value)(log_weights)

    start = tuning.paper_log_weights()
    value_timing, at_start = time_jitted(value, (start,), args.repeats)
    grad_timing, (_, grads) = time_jitted(value_and_grad, (start,), args.repeats)
    forward = jax.jit(value)
    entries = {}
    for field, index in ENTRIES:
        def shifted(step, field=field, index=index):
            return float(forward(start._replace(**{field: getattr(start, field).at[index].add(step)})))

        entries[f"{field}[{index}]"] = {
            "gradient": float(getattr(grads, field)[index]),
            "central_differences": {f"{h:g}": (shifted(h) - shifted(-h)) / (2 * h) for h in FD_STEPS}}
    controller = mpc.receding_horizon(problem._replace(weights=start.to_weights()), static["config"])
    run = simulate(controller, problem.initial_state, Params(m3=args.payload),
                   steps=problem.control_ref.shape[0], dt=config.ts)
    angles = np.asarray(run.controls[:, 2:])
    at_limit = np.zeros(angles.shape, bool)
    for limit in control_limits(Params(), run.controls.dtype):
        at_limit |= np.isclose(angles, np.asarray(limit[2:]), rtol=0, atol=1e-6)
    results = {
        "machine": machine_info(),
        "settings": {"scenario": "hover", "duration_s": args.duration, "ts": config.ts,
                     "plant_payload_kg": args.payload, "mpc": dataclasses.asdict(static["config"]),
                     "weights": "the paper's Q and R", "coefficients": config.coefficients._asdict()},
        "objective": float(at_start),
        "value": value_timing,
        "value_and_grad": grad_timing,
        "gradient_over_value_median": grad_timing["median_s"] / value_timing["median_s"],
        "gradient_norm": float(jnp.sqrt(jnp.sum(grads.log_q**2) + jnp.sum(grads.log_r**2))),
        "entries": entries,
        "thrust_angle_samples_at_a_limit": float(np.mean(np.any(at_limit, axis=1))),
        "notes": "central differences of the flown loop's value; the gradient holds each re-plan's "
                 "line-search choice and clamped controls fixed",
    }
    write_json(args.output, results, started)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
