"""`duhsls montecarlo`: the payload sweep of Table 6 / Figure 12, batched over devices and resumable."""

from __future__ import annotations

import argparse
import dataclasses
import math

from .common import OK, check_solve_memory, count, index, no_repeats, non_negative, positive, say

MAX_MASSES = 10_000  # a mass grid beyond this is a typo in --masses, not a sweep


def parse_masses(text: str) -> tuple[float, ...]:
    """"200:540:10" (start:stop:step, stop included) or "200,300,510", kg; distinct, finite, > 0.

    A range's length is checked (at most `MAX_MASSES`) before it is built.
    """
    try:
        values = [float(v) for v in (text.split(":") if ":" in text else text.split(",")) if v.strip()]
    except ValueError:
        raise ValueError(f"--masses {text!r}: use start:stop:step or a comma list of numbers, kg") from None
    if ":" in text:
        if len(values) != 3 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"--masses {text!r}: use start:stop:step, three finite numbers, kg")
        start, stop, step = values
        if not (start > 0 and step > 0 and stop >= start):
            raise ValueError(f"--masses {text!r}: use start:stop:step with start > 0, step > 0 and "
                             "stop >= start")
        span = (stop - start) / step
        if not span < MAX_MASSES:
            raise ValueError(f"--masses {text!r}: the range holds {span + 1:.3g} masses, more than "
                             f"{MAX_MASSES}: use a larger step")
        values = [round(start + i * step, 9) for i in range(int(math.floor(span + 1e-9)) + 1)]
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"--masses {text!r}: every mass must be a finite number > 0 kg")
    return tuple(no_repeats("--masses", values))


def _mass_range(masses) -> str:
    """"start:stop:step" of an evenly spaced grid of masses (what `parse_masses` reads back), kg."""
    return f"{masses[0]:g}:{masses[-1]:g}:{masses[1] - masses[0]:g}"


def parse_controllers(text: str) -> tuple[str, ...]:
    """argparse type of --controllers: a comma list of `montecarlo.CONTROLLERS` names, each once."""
    from ..studies.montecarlo.controllers import check_controllers

    try:
        return check_controllers([name.strip() for name in text.split(",") if name.strip()], repr(text))
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def parse_uncertainty(text: str):
    """argparse type of --uncertainty: a preset name or a JSON file, loaded and checked (no JAX work)."""
    from ..model.uncertainty import load_uncertainty

    try:
        return load_uncertainty(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_parser(sub) -> None:
    from ..control import ilqr
    from ..model.discretisation import INTEGRATORS
    from ..model.uncertainty import PRESETS
    from ..studies.montecarlo import CONTROLLERS, MODES, REDESIGN_INITS, SweepConfig

    parser = sub.add_parser("montecarlo",
                            help="the payload sweep of Table 6 / Figure 12 (batched, resumable)")
    d = SweepConfig()
    parser.add_argument("--mode", choices=MODES, default=d.mode,
                        help="robust: one nominal design flies every plant; redesign: re-solve per run "
                             "(from its mass's per-mass design); per-mass: one design per payload mass "
                             "(continuation in mass order; a mass above the hover limit flies the heaviest "
                             "feasible design, and in redesign mode is not solved)")
    parser.add_argument("--runs-per-mass", type=count, default=d.runs_per_mass)
    parser.add_argument("--masses", default=_mass_range(d.masses),
                        help="start:stop:step (stop included) or a comma list, kg (default %(default)s)")
    parser.add_argument("--seed", type=index, default=d.seed)
    parser.add_argument("--duration", type=positive, default=d.duration, help="horizon, s")
    parser.add_argument("--ts", type=positive, default=d.ts, help="sampling time, s")
    parser.add_argument("--chunk-size", type=count, default=d.chunk_size, help="runs per batch and per file")
    parser.add_argument("--devices", type=count, default=2, help="CPU cores exposed as devices (CPU only)")
    parser.add_argument("--position-disturbance", type=non_negative, default=d.position_disturbance_m,
                        help="half-width of the uniform x_s, y_s offsets, m")
    parser.add_argument("--angle-disturbance", type=non_negative, default=d.angle_disturbance_deg,
                        help="half-width of the uniform eps, theta, eta offsets, deg")
    parser.add_argument("--design-init", choices=ilqr.INITIALISATIONS, default=d.design_init,
                        help="initial guess of the robust mode's nominal design and of the seed of the "
                             "per-mass designs")
    parser.add_argument("--design-chains", type=count, choices=(1, 2), default=d.design_chains,
                        help="per-mass designs (per-mass and redesign modes) as 1 continuation chain from "
                             "the lightest mass, or 2 from the middle mass, down and up, one per device")
    parser.add_argument("--redesign-init", choices=REDESIGN_INITS, default=d.redesign_init,
                        help="initial guess of each run's solve in redesign mode: design (its mass's "
                             "per-mass design's law, rolled out from the run's start), lqr or hover (cold)")
    parser.add_argument("--tolerance", type=positive, default=d.tolerance,
                        help="stopping tolerance of the designs (robust, per-mass, redesign warm starts)")
    parser.add_argument("--redesign-tolerance", type=positive, default=d.redesign_tolerance,
                        help="stopping tolerance of the redesign mode's per-run solves "
                             "(docs/montecarlo.md, 'Stopping tolerance')")
    parser.add_argument("--redesign-batch-size", type=count, default=d.redesign_batch_size,
                        help="redesign solves vmapped together per device (1: one by one, best on CPU)")
    parser.add_argument("--max-iterations", type=count, default=d.max_iterations)
    parser.add_argument("--gauss-newton", action="store_true",
                        help="designs by the paper's Gauss-Newton iLQR and Step 5 stop (see ILQRConfig)")
    parser.add_argument("--integrator", choices=INTEGRATORS, default=d.integrator,
                        help="discretisation of the designs, the solves and the flights")
    parser.add_argument("--uncertainty", type=parse_uncertainty, default=None, metavar="NAME|FILE",
                        help=f"the plants' distributions: a preset ({', '.join(PRESETS)}; default none: the "
                             "exact model) or a JSON file (docs/montecarlo.md, 'The uncertainty model')")
    parser.add_argument("--param-spread", type=non_negative, default=None, metavar="REL",
                        help="uniform +-REL (a fraction, 0.02 = 2 %%) on every physical parameter of the "
                             "plant (replaces the parameter spreads of --uncertainty)")
    parser.add_argument("--controllers", type=parse_controllers, default=d.controllers,
                        metavar=",".join(CONTROLLERS),
                        help="the laws flown on the same plants, a comma list of "
                             f"{', '.join(CONTROLLERS)} (default {','.join(d.controllers)})")
    cluster = parser.add_argument_group(
        "cluster", "one process per host (jax.distributed), all three flags together; every process runs "
                   "the same command with the same --out on a shared file system, and process 0 writes")
    cluster.add_argument("--coordinator", metavar="HOST:PORT",
                         help="address of process 0's coordination service")
    cluster.add_argument("--num-processes", type=count, help="processes in the job")
    cluster.add_argument("--process-id", type=index, help="this process's index, 0 to --num-processes - 1")
    parser.add_argument("--out", required=True)
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the results of a sweep with other settings in --out (else refused)")
    parser.add_argument("--recompute-corrupt", action="store_true",
                        help="compute a chunk or design file that cannot be read again (else refused)")
    parser.set_defaults(func=run)


def run(args, progress) -> int:
    """Run or resume the sweep, print Table 6 (process 0 only, under jax.distributed)."""
    import jax

    from ..model.uncertainty import PlantUncertainty, parameter_spread
    from ..studies.montecarlo import SweepConfig, run_sweep, table6_markdown
    from ..studies.montecarlo.report import controllers_markdown

    cluster = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in cluster):
        if any(v is None for v in cluster):
            raise ValueError("--coordinator, --num-processes and --process-id go together")
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)

    check_solve_memory(args)  # from the flags alone, before anything is built
    uncertainty = args.uncertainty or PlantUncertainty()
    if args.param_spread is not None:
        spread = parameter_spread(args.param_spread)
        uncertainty = dataclasses.replace(uncertainty, parameters=spread.parameters)
    config = SweepConfig(
        masses=parse_masses(args.masses), runs_per_mass=args.runs_per_mass, seed=args.seed,
        duration=args.duration, ts=args.ts, mode=args.mode, chunk_size=args.chunk_size,
        position_disturbance_m=args.position_disturbance, angle_disturbance_deg=args.angle_disturbance,
        design_init=args.design_init, redesign_init=args.redesign_init,
        redesign_batch_size=args.redesign_batch_size, max_iterations=args.max_iterations,
        gauss_newton=args.gauss_newton, tolerance=args.tolerance, redesign_tolerance=args.redesign_tolerance,
        design_chains=args.design_chains, integrator=args.integrator, uncertainty=uncertainty,
        controllers=args.controllers,
    )
    report = run_sweep(config, args.out, progress=progress, overwrite=args.overwrite,
                       recompute_corrupt=args.recompute_corrupt, memory_limit_gb=args.memory_limit_gb)
    if jax.process_index() != 0:
        return OK
    t = report["timing_s"]
    say(f"montecarlo: {config.num_runs} runs in {t['total']:.1f} s (design {t['design']:.1f}, compile "
         f"{t['compile']:.1f}, simulate {t['simulate']:.1f}) -> {args.out}/montecarlo.json")
    if report.get("solves"):
        s = report["solves"]
        say(f"montecarlo: {s['solved']} solves ({s['not_solved']} infeasible runs not solved), iterations "
            f"mean {s['iterations']['mean'] or 0:.1f}, max {s['iterations']['max'] or 0}, "
            f"{s['iterations']['at_cap']} at the cap")
    print(table6_markdown(report))
    if "controllers" in report:
        print("\n" + controllers_markdown(report))
    return OK

