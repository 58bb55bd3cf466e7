"""The `duhsls` command line: simulate, solve, reproduce, montecarlo, tune.

The CLI (not the library) turns on float64 and, for the batched commands,
exposes the CPU cores as XLA host devices; both happen before JAX computes
anything. JAX's persistent compilation cache is on (in
~/.cache/duhsls_jax/jax, or $DUHSLS_CACHE_DIR) so a second run does not recompile.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def _configure_jax(devices: int | None = None) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    if devices:
        jax.config.update("jax_num_cpu_devices", int(devices))
    cache = os.environ.get("DUHSLS_CACHE_DIR", str(Path.home() / ".cache" / "duhsls_jax" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")


def cmd_simulate(args) -> int:
    """Open-loop response from Table 4 under constant hover thrust (Figure 5's setting)."""
    import jax.numpy as jnp
    import numpy as np

    from . import plotting, scenarios
    from .dynamics import hover_control
    from .geometry import STATE_NAMES
    from .params import Params
    from .simulation import simulate, zero_order_hold_policy

    params = Params(m3=args.payload)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.ts > 0:
        raise ValueError(f"--ts {args.ts} s must be > 0")
    steps = int(round(args.duration / args.ts))
    if steps < 1:
        raise ValueError(f"--duration {args.duration} s is shorter than one step of --ts {args.ts} s")
    u = hover_control(params)
    chunk = max(1, int(round(args.chunk_s / args.ts)))
    states, state, done = [scenarios.table4_state()[None]], scenarios.table4_state(), 0
    while done < steps:
        n = min(chunk, steps - done)
        run = simulate(
            zero_order_hold_policy(jnp.tile(u, (n, 1))),
            state,
            params,
            steps=n,
            dt=args.ts,
            method=args.integrator,
        )
        states.append(run.states[1:])
        state, done = run.states[-1], done + n
        _progress(f"simulate: {done * args.ts:6.2f} / {steps * args.ts:.2f} s")
        if not bool(jnp.all(jnp.isfinite(state))):
            _progress("simulate: the state is no longer finite; stopping")
            break
    states = np.asarray(jnp.concatenate(states))
    times = args.ts * np.arange(states.shape[0])
    if args.format == "npz":
        np.savez(out / "simulation.npz", times=times, states=states, control=np.asarray(u))
    else:
        header = "t," + ",".join(STATE_NAMES)
        np.savetxt(
            out / "simulation.csv",
            np.column_stack([times, states]),
            delimiter=",",
            header=header,
            comments="",
        )
    plotting.open_loop_figure(times, states, out / "open_loop.png")
    finite = np.all(np.isfinite(states))
    max_angle = float(np.degrees(np.max(np.abs(states[:, 2:7])))) if finite else float("nan")
    _progress(
        f"wrote {out}/simulation.{args.format} and {out}/open_loop.png; largest angle {max_angle:.1f} deg "
        "(open-loop hover is unstable: the helicopters tumble within about 4 s)"
    )
    return 0


def cmd_solve(args) -> int:
    """Solve one problem with iLQR and write solution.json / solution.npz."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from . import ilqr, scenarios
    from .params import Params, require_feasible_payload

    params = Params(m3=args.payload)
    require_feasible_payload(params)
    problem = scenarios.scenario_problem(
        args.scenario, duration=args.duration, ts=args.ts, params=params, control_ref=args.control_ref,
        dtype=jnp.dtype(args.dtype),
    )
    config = ilqr.ILQRConfig(
        ts=args.ts,
        integrator=args.integrator,
        variant=args.variant,
        max_iterations=args.max_iterations,
        tolerance=args.tolerance,
        control_curvature=not args.gauss_newton,
        stationarity_check=not args.gauss_newton,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _progress(
        f"solve: {args.scenario}, {problem.control_ref.shape[0]} steps, init {args.init}, "
        f"variant {args.variant}, control_ref {args.control_ref}"
    )
    initial = jax.block_until_ready(ilqr.initial_guess(problem, args.init, config))
    start = time.perf_counter()
    compiled = ilqr._solve.lower(problem, initial, config).compile()  # compile timed apart
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    solution = jax.block_until_ready(compiled(problem, initial))
    solve_s = time.perf_counter() - start
    report = solution_report(problem, config, solution, compile_s, solve_s)
    report["init"] = args.init
    _write_json(out / "solution.json", report)
    np.savez(
        out / "solution.npz",
        states=np.asarray(solution.states),
        controls=np.asarray(solution.controls),
        reference=np.asarray(problem.reference),
        gains=np.asarray(solution.gains),
        feedforward=np.asarray(solution.feedforward),
    )
    _progress(
        f"status {report['status']} after {report['iterations']} iterations, "
        f"cost {report['cost']:.6g}, "
        f"terminal position error {report['terminal_position_error_m']:.4g} m, "
        f"compile {compile_s:.1f} s, solve {solve_s:.1f} s -> {out}"
    )
    return 0 if report["status"] == "converged" else 3


def solution_report(problem, config, solution, compile_s, solve_s) -> dict:
    """solution.json's content: status, costs, timing and the whole problem."""
    import numpy as np

    from . import ilqr

    states = np.asarray(solution.states)
    command = np.asarray(problem.reference[-1, :2])
    iterations = int(solution.iterations)
    return {
        "status": ilqr.status_name(solution.status),
        "iterations": iterations,
        "cost": float(solution.cost),
        # J after each attempt (rejected ones repeat the last value), padded with the final J.
        "cost_history": [float(c) for c in np.asarray(solution.cost_history)],
        "line_search_rollouts": int(solution.rollouts),
        "terminal_position_error_m": float(np.hypot(*(states[-1, :2] - command))),
        "dynamics_defect": float(solution.defect),
        "compile_s": compile_s,
        "solve_s": solve_s,
        "ts": config.ts,
        "horizon_steps": int(problem.control_ref.shape[0]),
        "integrator": config.integrator,
        "dtype": str(states.dtype),
        "variant": config.variant,
        "control_curvature": config.control_curvature,
        "stationarity_check": config.stationarity_check,
        "tolerance": config.tolerance,
        "max_iterations": config.max_iterations,
        "initial_state": np.asarray(problem.initial_state).tolist(),
        "Q": np.diag(np.asarray(problem.weights.Q)).tolist(),
        "R": np.diag(np.asarray(problem.weights.R)).tolist(),
        "F": np.diag(np.asarray(problem.weights.F)).tolist(),
        "weights_are_diagonals": True,
        "control_ref": np.asarray(problem.control_ref[0]).tolist(),
        "control_limits": {
            "lower": np.asarray(problem.control_lower).tolist(),
            "upper": np.asarray(problem.control_upper).tolist(),
        },
        "params": problem.params.to_dict(),
    }


def cmd_reproduce(args) -> int:
    """Every scenario of the paper; report.md, figures/*.png and results.json in --out."""
    import dataclasses

    from . import reproduce

    config = reproduce.QUICK if args.quick else reproduce.ReproduceConfig()
    overrides = {k: v for k, v in (("duration", args.duration), ("ts", args.ts)) if v is not None}
    config = dataclasses.replace(config, montecarlo=not args.skip_montecarlo, **overrides)
    def montecarlo(out_dir):
        from . import monte_carlo, sweep_report

        sweep = monte_carlo.SweepConfig(duration=config.duration, ts=config.ts,
                                        runs_per_mass=args.montecarlo_runs_per_mass)
        report = monte_carlo.run_sweep(sweep, out_dir)
        return report | {"table6_markdown": sweep_report.table6_markdown(report)}

    try:
        results = reproduce.run_reproduce(args.out, config, montecarlo_runner=montecarlo)
    except RuntimeError as error:
        print(f"duhsls reproduce: {error}", file=sys.stderr)
        return 1
    _progress(
        f"wrote {args.out}/report.md, results.json and figures/ in {results['timing_s']['total']:.0f} s"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="duhsls", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="open-loop response from Table 4 under hover thrust")
    sim.add_argument(
        "--duration",
        type=float,
        default=3.0,
        help="simulated time, s (default 3: the open-loop hover tumbles within about 4 s)",
    )
    sim.add_argument("--ts", type=float, default=0.01, help="time step, s")
    sim.add_argument("--integrator", choices=("rk4", "euler"), default="rk4")
    sim.add_argument("--payload", type=float, default=300.0, help="load mass m3, kg")
    sim.add_argument("--format", choices=("csv", "npz"), default="csv")
    sim.add_argument("--chunk-s", type=float, default=1.0, help="progress is reported every chunk, s")
    sim.add_argument("--out", required=True)
    sim.set_defaults(func=cmd_simulate)

    solve = sub.add_parser("solve", help="solve one problem by iLQR")
    solve.add_argument("--scenario", choices=("hover", "tracking1", "tracking2"), default="hover")
    solve.add_argument("--duration", type=float, default=50.0, help="horizon, s")
    solve.add_argument("--ts", type=float, default=0.01, help="sampling time, s")
    solve.add_argument("--init", choices=("lqr", "hover", "zero"), default="lqr")
    solve.add_argument("--variant", choices=("robust", "paper"), default="robust")
    solve.add_argument(
        "--control-ref",
        choices=("hover", "zero"),
        default="hover",
        help="u_ref of the cost: hover (deviation cost, default) or zero (paper-literal)",
    )
    solve.add_argument("--integrator", choices=("rk4", "euler"), default="rk4")
    solve.add_argument("--payload", type=float, default=300.0, help="load mass m3, kg")
    solve.add_argument("--max-iterations", type=int, default=100)
    solve.add_argument("--tolerance", type=float, default=1e-6, help="relative cost decrease to stop")
    solve.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                       help="precision of the problem and the solve (float32: about 2x faster at N = 5000)")
    solve.add_argument("--gauss-newton", action="store_true",
                       help="the paper's Gauss-Newton iLQR and Step 5 stop: no control curvature, "
                            "no stationarity check (see ILQRConfig)")
    solve.add_argument("--out", required=True)
    solve.set_defaults(func=cmd_solve)

    rep = sub.add_parser("reproduce", help="every scenario of the paper, with a report")
    rep.add_argument("--out", required=True)
    rep.add_argument("--quick", action="store_true", help="short horizons (4 s at Ts = 0.05 s): a smoke run")
    rep.add_argument("--duration", type=float, default=None, help="override the horizon, s")
    rep.add_argument("--ts", type=float, default=None, help="override the sampling time, s")
    rep.add_argument("--skip-montecarlo", action="store_true", help="leave out the Monte Carlo sweep")
    rep.add_argument("--montecarlo-runs-per-mass", type=int, default=20, help="Monte Carlo runs per payload")
    rep.add_argument("--devices", type=int, default=2, help="CPU cores exposed as XLA devices (CPU only)")
    rep.set_defaults(func=cmd_reproduce)

    from . import monte_carlo

    mc = sub.add_parser("montecarlo", help="the payload sweep of Table 6 / Figure 12 (batched, resumable)")
    monte_carlo.add_arguments(mc)
    mc.set_defaults(func=monte_carlo.run)

    from . import tuning

    tune = sub.add_parser("tune", help="gradient-based tuning of Q, R, F through iLQR and the closed loop")
    tuning.add_arguments(tune)
    tune.set_defaults(func=tuning.run)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _configure_jax(getattr(args, "devices", None))
    try:
        return args.func(args)
    except ValueError as error:
        print(f"duhsls {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
