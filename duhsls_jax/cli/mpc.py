"""`duhsls mpc`: a receding-horizon iLQR flight on a plant unlike the design model (mpc.json, .npz, .png)."""

from __future__ import annotations

from pathlib import Path

from .. import provenance
from ..studies.files import save_npz, write_json
from .common import FAILED, OK, add_horizon, count, default_of, output_folder, positive, say, tuned_weights


def add_parser(sub) -> None:
    from ..control import mpc
    from ..studies import mpc_flight, scenarios

    d = mpc.MPCConfig()
    parser = sub.add_parser("mpc", help="fly the receding-horizon iLQR (MPC) beside the offline law")
    parser.add_argument("--scenario", choices=scenarios.SCENARIOS, default="hover",
                        help="the paper's flight (default %(default)s)")
    parser.add_argument("--payload", type=positive, default=default_of(mpc_flight.fly, "payload"),
                        help="the plant's load mass m3, kg; the design model's is 300 kg "
                             "(default %(default)s)")
    parser.add_argument("--wind", choices=mpc_flight.WINDS, default="none",
                        help="the plant's wind (Eq. 40); the design model has none (default %(default)s)")
    add_horizon(parser, default_of(mpc_flight.fly, "duration"), "flight time")
    parser.add_argument("--horizon", type=count, default=d.horizon,
                        help="samples each plan looks ahead (default %(default)s)")
    parser.add_argument("--replan-interval", type=count, default=d.replan_interval,
                        help="samples between re-plans (default %(default)s)")
    parser.add_argument("--iterations", type=count,
                        help="iLQR iterations per re-plan at most, 1: real-time iteration (default "
                             f"{d.iterations} for hover, {mpc_flight.TRACKING_ITERATIONS} for tracking)")
    parser.add_argument("--warmup-iterations", type=count, default=d.warmup_iterations,
                        help="iterations of the first plan (default %(default)s)")
    parser.add_argument("--terminal", choices=mpc.TERMINAL_COSTS, default=d.terminal,
                        help="terminal cost: lqr (the stationary LQR value at hover, its target the LQR "
                             "value of the rest of the command), lqr-hold (the same value, the command "
                             "at the horizon's end as its target) or stage (F = Q); default %(default)s")
    parser.add_argument("--prediction-integrator", choices=("euler", "rk4"), default=d.solver.integrator,
                        help="the plans' model step (the plant integrates with RK4); default %(default)s")
    parser.add_argument("--estimator", choices=tuple(mpc_flight.ESTIMATORS), default="mass-wind",
                        help="offset-free estimate: payload mass and wind speed (mass-wind), the mass alone, "
                             "integral action on the load position alone, or none (default %(default)s)")
    parser.add_argument("--weights", default=None, metavar="TUNING_JSON",
                        help="Q and R (and F for the offline law) of a `duhsls tune` result, e.g. of "
                             "`duhsls tune --controller mpc` (default: the paper's)")
    parser.add_argument("--no-offline", action="store_true", help="do not fly the offline law beside it")
    parser.add_argument("--out", required=True)
    parser.set_defaults(func=run)




def run(args, progress) -> int:
    from ..control import ilqr, mpc
    from ..control.cost import CostWeights
    from ..studies import mpc_flight, plotting

    out = output_folder(args.out)
    started = provenance.start()
    weights = None if args.weights is None else tuned_weights(Path(args.weights))
    settings, estimate_wind = mpc_flight.ESTIMATORS[args.estimator]
    iterations = args.iterations or mpc_flight.default_config(args.scenario).iterations
    config = mpc.MPCConfig(horizon=args.horizon, replan_interval=args.replan_interval,
                           iterations=iterations, warmup_iterations=args.warmup_iterations,
                           terminal=args.terminal, estimate_wind=estimate_wind,
                           solver=ilqr.ILQRConfig(ts=args.ts, integrator=args.prediction_integrator))
    say(f"mpc: {args.scenario}, plant {args.payload:g} kg, wind {args.wind}, {args.duration:g} s; horizon "
        f"{args.horizon} samples, re-plan every {args.replan_interval}, at most {iterations} iteration(s)")
    estimator = mpc.estimator_settings(**settings)
    flown = mpc_flight.fly(args.scenario, payload=args.payload, wind=args.wind, duration=args.duration,
                           ts=args.ts, config=config, estimator=estimator,
                           offline=not args.no_offline,
                           weights=None if weights is None else CostWeights.from_diagonals(weights))
    report, arrays = flown["report"], flown["arrays"]
    report["settings"]["weights"] = ("the paper's Q and R" if weights is None
                                     else f"tuned, from {args.weights}")
    report["settings"]["estimator_mode"] = args.estimator
    runs = {"MPC": (arrays["times"], arrays["states"])}
    if "offline_states" in arrays:
        runs["offline iLQR law"] = (arrays["times"], arrays["offline_states"])
    title = f"{args.scenario}: 300 kg design, {args.payload:g} kg plant, wind {args.wind}"
    plotting.compare_states_figure(runs, ("x_s", "y_s", "theta1", "theta2"), out / "mpc.png", title,
                                   reference=(arrays["times"], arrays["reference"]))
    report["figure"] = "mpc.png"
    report["provenance"] = provenance.finish(started, output_dir=out)
    write_json(out / "mpc.json", report)
    save_npz(out / "mpc.npz", **arrays)
    m = report["mpc"]
    line = (f"MPC: terminal error {m['terminal_position_error_m']:.4g} m, x_s steady error "
            f"{m['steady_state']['x_s_error_percent']:.3g} %, {m['replans']} re-plans, "
            f"{m['fallbacks']} fallbacks, "
            f"{report['timing']['real_time_factor']:.3g}x real time")
    if "offline" in report:
        line += f"; offline law: terminal error {report['offline']['terminal_position_error_m']:.4g} m"
    say(line + f" -> {out}")
    return OK if m["finite"] else FAILED
