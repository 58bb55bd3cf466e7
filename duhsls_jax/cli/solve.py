"""`duhsls solve`: one problem solved by iLQR; solution.json (strict JSON) and solution.npz."""

from __future__ import annotations

import time

from .. import provenance
from ..studies.files import save_npz, write_json
from .common import (
    NOT_CONVERGED,
    OK,
    add_horizon,
    add_plant,
    check_solve_memory,
    count,
    default_of,
    output_folder,
    positive,
    say,
)


def add_parser(sub) -> None:
    from ..control import ilqr
    from ..control.cost import CONTROL_REFERENCES
    from ..studies import scenarios

    d = ilqr.ILQRConfig()
    solve = sub.add_parser("solve", help="solve one problem by iLQR")
    solve.add_argument("--scenario", choices=scenarios.SCENARIOS,
                       default=default_of(scenarios.scenario_problem, "name"),
                       help="the paper's problem (default %(default)s)")
    add_horizon(solve, default_of(scenarios.scenario_problem, "duration"), "horizon")
    solve.add_argument("--init", choices=ilqr.INITIALISATIONS,
                       default=default_of(ilqr.initial_guess, "method"),
                       help="initial guess (default %(default)s)")
    solve.add_argument("--variant", choices=ilqr.VARIANTS, default=d.variant,
                       help="solver variant, see ILQRConfig (default %(default)s)")
    solve.add_argument(
        "--control-ref",
        choices=CONTROL_REFERENCES,
        default=default_of(scenarios.scenario_problem, "control_ref"),
        help="u_ref of the cost: hover (deviation cost) or zero (paper-literal); default %(default)s",
    )
    add_plant(solve, d.integrator)
    solve.add_argument("--max-iterations", type=count, default=d.max_iterations,
                       help="iteration cap (default %(default)s)")
    solve.add_argument("--tolerance", type=positive, default=d.tolerance,
                       help="relative cost decrease to stop (default %(default)s)")
    solve.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                       help="precision of the problem and the solve (default %(default)s; float32 is "
                            "faster and less precise: docs/performance.md)")
    solve.add_argument("--gauss-newton", action="store_true",
                       help="the paper's Gauss-Newton iLQR and Step 5 stop: no control curvature, "
                            "no stationarity check (see ILQRConfig)")
    solve.add_argument("--show-iterations", action="store_true",
                       help="a progress bar of the iterations (the solver then leaves the compilation cache)")
    solve.add_argument("--out", required=True)
    solve.set_defaults(func=run)


def run(args, progress) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ..control import ilqr
    from ..model.params import Params, require_feasible_payload
    from ..studies import scenarios
    from ..studies.progress import notify

    params = Params(m3=args.payload)
    try:
        require_feasible_payload(params)
    except ValueError as error:
        raise ValueError(f"--payload {args.payload:g}: {error}") from None
    # From the flags alone, before the problem and its LQR guess are built.
    check_solve_memory(args, args.dtype)
    problem = scenarios.scenario_problem(
        args.scenario, duration=args.duration, ts=args.ts, params=params, control_ref=args.control_ref,
        dtype=jnp.dtype(args.dtype),
    )
    preset = ilqr.ILQRConfig.gauss_newton if args.gauss_newton else ilqr.ILQRConfig
    config = preset(
        ts=args.ts,
        integrator=args.integrator,
        variant=args.variant,
        max_iterations=args.max_iterations,
        tolerance=args.tolerance,
        on_iteration=(lambda attempt, cost, status: notify(
            progress, "solve", int(attempt), args.max_iterations, "iteration", f"J = {float(cost):.6g}")
        ) if args.show_iterations else None,
    )
    out = output_folder(args.out)
    started = provenance.start()
    say(f"solve: {args.scenario}, {problem.control_ref.shape[0]} steps, init {args.init}, "
        f"variant {args.variant}, control_ref {args.control_ref}")
    initial = jax.block_until_ready(ilqr.initial_guess(problem, args.init, config))
    ilqr.validate_problem(problem, initial, config, memory_limit_gb=args.memory_limit_gb)
    start = time.perf_counter()
    compiled = ilqr.solve_unchecked.lower(problem, initial, config).compile()  # compile timed apart
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    solution = jax.block_until_ready(compiled(problem, initial))
    solve_s = time.perf_counter() - start
    report = solution_report(problem, config, solution, compile_s, solve_s)
    report["init"] = args.init
    report["provenance"] = provenance.finish(started, output_dir=out)
    write_json(out / "solution.json", report)
    save_npz(
        out / "solution.npz",
        states=np.asarray(solution.states),
        controls=np.asarray(solution.controls),
        reference=np.asarray(problem.reference),
        gains=np.asarray(solution.gains),
        feedforward=np.asarray(solution.feedforward),
    )
    error = report["terminal_position_error_m"]
    say(f"status {report['status']} after {report['iterations']} iterations, cost {report['cost']:.6g}, "
        f"terminal position error {error:.4g} m, compile {compile_s:.1f} s, solve {solve_s:.1f} s -> {out}")
    return OK if solution.solver_status == ilqr.SolverStatus.CONVERGED else NOT_CONVERGED


def solution_report(problem, config, solution, compile_s, solve_s) -> dict:
    """solution.json's content: status (label, code, message), costs, timing and the whole problem."""
    import numpy as np

    from ..model.geometry import POSITION

    states = np.asarray(solution.states)
    command = np.asarray(problem.reference[-1, POSITION])
    return solution.solver_status.to_dict() | {
        "iterations": int(solution.iterations),
        "cost": float(solution.cost),
        # J after each attempt (rejected ones repeat the last value), padded with the final J.
        "cost_history": [float(c) for c in np.asarray(solution.cost_history)],
        "line_search_rollouts": int(solution.rollouts),
        "terminal_position_error_m": float(np.hypot(*(states[-1, POSITION] - command))),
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
