"""`duhsls tune`: Q, R, F tuned by gradient through the iLQR design and the closed loop."""

from __future__ import annotations

import argparse

from .common import OK, count, no_repeats, non_negative, positive, say


def add_parser(sub) -> None:
    from ..control.ilqr import GRADIENTS
    from ..control.ilqr.kkt import UNVERIFIED
    from ..studies.tuning import CONTROLLERS, TuningConfig

    d = TuningConfig()
    parser = sub.add_parser("tune", help="gradient-based tuning of Q, R, F through iLQR and the closed loop")
    parser.add_argument("--out", default="tuning", help="output directory (default %(default)s)")
    parser.add_argument("--controller", choices=CONTROLLERS, default="ilqr",
                        help="the weights tuned: ilqr, the offline design flown with its law (default); "
                             "mpc, the receding horizon, the gradient through its whole closed loop "
                             "(default settings: hover, 10 s, 10 steps; docs/tuning.md)")
    for flag, kind, what in (("--steps", count, "optimiser steps"),
                             ("--learning-rate", positive, "Adam step, log-weight units"),
                             ("--duration", positive, "horizon of every scenario, s"),
                             ("--ts", positive, "sampling time, s"),
                             ("--scenarios", _scenarios, "training scenarios, comma-separated"),
                             ("--max-iterations", count, "iteration cap of each design's solve"),
                             ("--tolerance", positive, "each design's stopping tolerance")):
        parser.add_argument(flag, type=kind, default=None, help=f"{what} ({_defaults(flag)})")
    parser.add_argument("--gradient", choices=GRADIENTS, default=None,
                        help=f"gradient path ({_defaults('--gradient')})")
    parser.add_argument("--unverified", choices=UNVERIFIED, default=None,
                        help="gradient of a design that is not a verified optimum, such as the 50 s "
                             "tracking designs: gauss_newton (approximate) or nan (none: the step "
                             f"is retried, then skipped); {_defaults('--unverified')}; docs/tuning.md")
    parser.add_argument("--steady-tracking", type=non_negative, default=None, metavar="COEF",
                        help="objective coefficient per m of Eq. (44) e_ss, "
                             f"t >= {d.coefficients.settle_time:g} s "
                             f"(default {d.coefficients.steady_tracking:g}, 0: off)")
    parser.add_argument("--smooth-limits", type=_sharpnesses, default=None, metavar="B[,B...]",
                        help="design with the control limits as a smooth squashing of this sharpness "
                             "(corners 1/B of each range wide): a differentiable design map; "
                             "increasing values, e.g. 10,30: a continuation, each solved from the one "
                             "before (default: box limits; docs/solver.md)")
    parser.add_argument("--quick", action="store_true", help="tiny settings for a smoke run")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a tuning of other settings in --out (default: refuse)")
    parser.add_argument("--recompute-corrupt", action="store_true",
                        help="start afresh when the checkpoint in --out cannot be read (else refused)")
    parser.set_defaults(func=run)


def _defaults(flag: str) -> str:
    """"default X" of `flag`'s `TuningConfig` field, with `QUICK`'s value where --quick changes it."""
    from ..studies.tuning import QUICK, TuningConfig

    def shown(value):
        if isinstance(value, tuple):
            return ",".join(value)
        return f"{value:g}" if isinstance(value, float) else value

    field = flag.removeprefix("--").replace("-", "_")
    default, quick = getattr(TuningConfig(), field), getattr(QUICK, field)
    return f"default {shown(default)}" + ("" if quick == default else f", --quick {shown(quick)}")


def _sharpnesses(text: str) -> float | tuple[float, ...]:
    """--smooth-limits: one sharpness, or increasing ones (a continuation), each a finite number > 0."""
    values = tuple(positive(part) for part in text.split(","))
    if any(a >= b for a, b in zip(values, values[1:])):
        raise argparse.ArgumentTypeError(f"{text!r}: the sharpnesses of a continuation must increase")
    return values[0] if len(values) == 1 else values


def _scenarios(text: str) -> tuple[str, ...]:
    from ..studies.scenarios import SCENARIOS

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"{', '.join(unknown) or repr(text)}: use some of "
                                         f"{', '.join(SCENARIOS)}")
    try:
        return no_repeats("--scenarios", names)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error).removeprefix("--scenarios: ")) from None


def run(args, progress) -> int:
    """Run `run_tuning` with the options; print the held-out totals."""
    import dataclasses

    from ..studies.tuning import MPC_TUNING, QUICK, TuningConfig, run_tuning

    if args.quick:
        config = dataclasses.replace(QUICK, controller=args.controller)
    else:
        config = MPC_TUNING if args.controller == "mpc" else TuningConfig()
    changes = {"steps": args.steps, "learning_rate": args.learning_rate, "duration": args.duration,
               "ts": args.ts, "gradient": args.gradient, "scenarios": args.scenarios,
               "unverified": args.unverified, "smooth_limits": args.smooth_limits,
               "max_iterations": args.max_iterations, "tolerance": args.tolerance}
    config = dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})
    if args.steady_tracking is not None:
        config = dataclasses.replace(config, coefficients=config.coefficients._replace(
            steady_tracking=args.steady_tracking))
    result = run_tuning(config, args.out, progress=progress, overwrite=args.overwrite,
                        recompute_corrupt=args.recompute_corrupt, memory_limit_gb=args.memory_limit_gb)
    total = result["heldout"]["total"]
    say(f"tune: held-out total objective: paper {total['paper']:.6g}, tuned {total['tuned']:.6g}; "
        f"wrote {args.out}/tuning.json, objective.png, summary.md")
    return OK
