"""The receding-horizon iLQR (MPC): the offset-free targets, the latency of a re-plan, the real-time factor.

`python -m benchmarks.bench_mpc [--cores 1] [--duration 50] [--latency-duration 20] ...`

On `--cores` cores (default 1: the process pins itself before JAX starts):

- targets: `studies.mpc_flight.fly` flights of `--duration` s against the
  300 kg, no-wind design model, the offline iLQR law flown beside each on
  the same plant (the baseline): hover on 240 and 380 kg plants (terminal
  position error), hover in the constant 10 m/s and the step wind (x_s
  error over the last 10 s, % of the initial deviation), tracking 1 and 2
  on a 380 kg plant (e_ss of Eq. 44 over t >= 10 s);
- latency: one re-plan (`RecedingHorizon.step` at a re-plan sample, jitted,
  called from Python) at every re-plan of a `--latency-duration` s hover
  flight stepped from Python on the 380 kg plant: median, 99th percentile,
  min and max;
- real-time factor: flight time over the wall time of the compiled 50 s
  flight (the targets' 380 kg hover), its first call (compile) apart.

Settings: horizon 200 samples (2 s), a re-plan every 10 samples (10 Hz),
one iteration per re-plan (the tracking targets: at most
`--tracking-iterations`, default `mpc_flight.TRACKING_ITERATIONS`, each
re-plan stopping when it converges), Ts = 0.01 s, RK4 plants, plans
predicting with Euler steps (`--prediction-integrator`), float64, terminal
cost the stationary LQR value at hover with the rest of the command's LQR
value as its target, the payload and wind estimated. Compared (`--no-compare` leaves them out): F = Q
on the 380 kg hover; the command at the horizon's end as the terminal
target on tracking 1; one iteration per re-plan on tracking 1 and 2; RK4
plans on the 380 kg hover and tracking 1 and 2, and their re-plan latency;
integral action on the load position alone, and no estimate, on the 380 kg
hover and in the constant 10 m/s wind. Writes benchmarks/results/mpc.json
(`--output`).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from .common import RESULTS_DIR

TARGETS = (  # (name, scenario, payload kg, wind, the measure its target bounds)
    ("payload_240", "hover", 240.0, "none", "terminal_position_error_m"),
    ("payload_380", "hover", 380.0, "none", "terminal_position_error_m"),
    ("wind_constant10", "hover", 300.0, "constant10", "x_s_error_percent"),
    ("wind_step", "hover", 300.0, "step", "x_s_error_percent"),
    ("tracking1_380", "tracking1", 380.0, "none", "e_ss_m"),
    ("tracking2_380", "tracking2", 380.0, "none", "e_ss_m"),
)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_mpc",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--cores", type=int, default=1, help="CPU cores this process may use (default 1)")
    parser.add_argument("--duration", type=float, default=50.0, help="flight time of the targets, s")
    parser.add_argument("--latency-duration", type=float, default=20.0, help="the latency flight, s")
    parser.add_argument("--horizon", type=int, default=200)
    parser.add_argument("--replan-interval", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=1)
    parser.add_argument("--prediction-integrator", default="euler", choices=("euler", "rk4"),
                        help="the plans' model step (the plants integrate with RK4; default euler)")
    parser.add_argument("--tracking-iterations", type=int,
                        help="the iteration cap of the tracking targets' re-plans (default "
                             "studies.mpc_flight.TRACKING_ITERATIONS)")
    parser.add_argument("--targets", default=",".join(t[0] for t in TARGETS), help="comma list of targets")
    parser.add_argument("--no-compare", dest="compare", action="store_false",
                        help="leave out the alternatives: F = Q on the 380 kg hover; integral action "
                             "alone and no estimate on the 380 kg hover and in the 10 m/s wind")
    parser.add_argument("--output", type=Path, default=RESULTS_DIR / "mpc.json")
    return parser.parse_args(argv)


def _measure(report, measure):
    flown = report["mpc"]
    return flown.get(measure, flown["steady_state"].get(measure))


def _target(name, scenario, payload, wind, measure, config, args, log, estimator="mass-wind") -> dict:
    import dataclasses

    from duhsls_jax.control import mpc
    from duhsls_jax.studies import mpc_flight

    settings, estimate_wind = mpc_flight.ESTIMATORS[estimator]
    config = dataclasses.replace(config, estimate_wind=estimate_wind)
    start = time.perf_counter()
    report = mpc_flight.fly(scenario, payload=payload, wind=wind, duration=args.duration, config=config,
                            estimator=mpc.estimator_settings(**settings))["report"]
    first = time.perf_counter() - start
    offline = report["offline"]
    record = {"scenario": scenario, "payload_kg": payload, "wind": wind, "measure": measure,
              "estimator": estimator, "iterations": config.iterations, "terminal": config.terminal,
              "mpc": _measure(report, measure),
              "offline": offline.get(measure, offline["steady_state"].get(measure)),
              "mpc_flight": report["mpc"], "offline_flight": offline, "timing": report["timing"],
              "fly_call_s": first}
    log(f"{name}: {measure} MPC {record['mpc']:.4g}, offline law {record['offline']:.4g}; "
        f"{report['mpc']['replans']} re-plans, {report['mpc']['fallbacks']} fallbacks, "
        f"{report['timing']['real_time_factor']:.3g}x real time")
    return record


def _latency(config, args, log) -> dict:
    """Per-re-plan wall times of a flight stepped from Python (one jitted step per sample)."""
    import jax
    import jax.numpy as jnp

    from duhsls_jax.control import mpc
    from duhsls_jax.model.discretisation import model_step
    from duhsls_jax.model.params import Params
    from duhsls_jax.studies import scenarios

    ts = config.solver.ts
    problem = scenarios.scenario_problem("hover", duration=args.latency_duration, ts=ts)
    controller = mpc.receding_horizon(problem, config)
    plant, step = Params(m3=380.0), model_step(ts)
    fly = jax.jit(lambda x, u, t: step(x, u, t, plant))
    act = jax.jit(controller.step)
    state = jax.block_until_ready(jax.jit(controller.init)(problem.initial_state))
    x = problem.initial_state
    start = time.perf_counter()
    jax.block_until_ready(act(state, config.replan_interval, jnp.asarray(ts * config.replan_interval), x))
    compile_s = time.perf_counter() - start
    replans, between = [], []
    for k in range(problem.control_ref.shape[0]):
        t = jnp.asarray(k * ts)
        start = time.perf_counter()
        control, state = jax.block_until_ready(act(state, k, t, x))
        (replans if k and k % config.replan_interval == 0 else between).append(time.perf_counter() - start)
        x = fly(x, control, t)
    replans_ms, between_ms = 1e3 * np.asarray(replans), 1e3 * np.asarray(between)
    figures = {"replans": len(replans), "median_ms": float(np.median(replans_ms)),
               "p99_ms": float(np.percentile(replans_ms, 99)), "min_ms": float(replans_ms.min()),
               "max_ms": float(replans_ms.max()), "between_replans_median_ms": float(np.median(between_ms)),
               "first_call_s": compile_s, "flight_s": args.latency_duration,
               "terminal_position_error_m": float(np.hypot(*(np.asarray(x[:2]) - scenarios.HOVER_COMMAND)))}
    log(f"latency: one re-plan, median {figures['median_ms']:.3g} ms, p99 {figures['p99_ms']:.3g} ms "
        f"({len(replans)} re-plans); a sample between re-plans {figures['between_replans_median_ms']:.3g} ms")
    return figures


def run(args, log=print) -> dict:
    import dataclasses

    from duhsls_jax.control import ilqr, mpc

    config = mpc.MPCConfig(horizon=args.horizon, replan_interval=args.replan_interval,
                           iterations=args.iterations,
                           solver=ilqr.ILQRConfig(ts=0.01, integrator=args.prediction_integrator))
    names = args.targets.split(",") if args.targets else []
    from duhsls_jax.studies import mpc_flight

    tracking = dataclasses.replace(config,
                                   iterations=args.tracking_iterations or mpc_flight.TRACKING_ITERATIONS)
    results = {"settings": {"horizon": config.horizon, "replan_interval": config.replan_interval,
                            "iterations": config.iterations, "tracking_iterations": tracking.iterations,
                            "warmup_iterations": config.warmup_iterations,
                            "terminal": config.terminal, "ts": 0.01, "integrator": "rk4",
                            "prediction_integrator": config.solver.integrator, "dtype": "float64",
                            "duration_s": args.duration, "cores": args.cores,
                            "design_model": "300 kg, no wind"},
               "targets": {}}
    for name, scenario, payload, wind, measure in TARGETS:
        if name in names:
            flown = tracking if scenario != "hover" else config
            results["targets"][name] = _target(name, scenario, payload, wind, measure, flown, args, log)
    if args.compare:
        stage = dataclasses.replace(config, terminal="stage")
        rk4 = dataclasses.replace(config, solver=dataclasses.replace(config.solver, integrator="rk4"))
        rk4_tracking = dataclasses.replace(rk4, iterations=tracking.iterations)
        hold = dataclasses.replace(tracking, terminal="lqr-hold")
        results["compared"] = {
            "terminal_stage_payload_380": _target("terminal F = Q, payload_380", "hover", 380.0, "none",
                                                  "terminal_position_error_m", stage, args, log),
            "terminal_hold_tracking1_380": _target("terminal target held, tracking1_380", "tracking1", 380.0,
                                                   "none", "e_ss_m", hold, args, log),
            **{f"iterations_1_{name}": _target(f"one iteration, {name}", scenario, payload, wind, measure,
                                               config, args, log)
               for name, scenario, payload, wind, measure in TARGETS if scenario != "hover"},
            **{f"prediction_rk4_{name}": _target(f"RK4 plans, {name}", scenario, payload, wind, measure,
                                                 rk4 if scenario == "hover" else rk4_tracking, args, log)
               for name, scenario, payload, wind, measure in TARGETS
               if name in ("payload_380", "tracking1_380", "tracking2_380")},
            **{f"estimator_{estimator}_{name}": _target(f"estimator {estimator}, {name}", scenario, payload,
                                                        wind, measure, config, args, log, estimator)
               for estimator in ("integral", "off")
               for name, scenario, payload, wind, measure in TARGETS
               if name in ("payload_380", "wind_constant10")}}
    if "payload_380" in results["targets"]:
        timing = results["targets"]["payload_380"]["timing"]
        results["real_time"] = {"flight_s": args.duration, "wall_s": timing["flight_s"],
                                "real_time_factor": timing["real_time_factor"],
                                "per_sample_ms": timing["per_sample_ms"]}
    if args.latency_duration > 0:
        results["latency"] = _latency(config, args, log)
        if args.compare and config.solver.integrator != "rk4":
            results["compared"]["latency_prediction_rk4"] = _latency(rk4, args, log)
    return results


def main(argv=None) -> dict:
    args = parse_args(argv)
    if hasattr(os, "sched_setaffinity"):  # before JAX sizes its thread pools
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:args.cores])
    import jax

    jax.config.update("jax_enable_x64", True)
    from duhsls_jax.cli.common import configure_jax

    configure_jax()  # float64 and the persistent compilation cache: a rerun does not compile again
    from .common import run_study

    args.devices = 1
    return run_study("mpc", "bench_mpc", argv, args,
                     "targets: one flight each, the offline iLQR law flown beside it on the same plant; "
                     "timing: wall time of the compiled flight (its first call, compile, apart); latency: "
                     "each re-plan's jitted step called from Python, block_until_ready; the machine is "
                     "shared: compare figures of one run only.", run)


if __name__ == "__main__":
    main()
