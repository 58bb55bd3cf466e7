"""`duhsls montecarlo`: the payload sweep of Table 6 / Figure 12, batched over devices and resumable."""

from __future__ import annotations

import math

from .common import OK, say


def parse_masses(text: str) -> tuple[float, ...]:
    """"200:540:10" (start:stop:step, stop included) or "200,300,510", kg."""
    if ":" in text:
        start, stop, step = (float(v) for v in text.split(":"))
        if not step > 0 or stop < start:
            raise ValueError(f"--masses {text!r}: use start:stop:step with step > 0 and stop >= start")
        count = int(math.floor((stop - start) / step + 1e-9)) + 1
        return tuple(round(start + i * step, 9) for i in range(count))
    return tuple(float(v) for v in text.split(",") if v.strip())


def add_parser(sub) -> None:
    from ..control import ilqr
    from ..studies.montecarlo import MODES, SweepConfig

    parser = sub.add_parser("montecarlo",
                            help="the payload sweep of Table 6 / Figure 12 (batched, resumable)")
    d = SweepConfig()
    parser.add_argument("--mode", choices=MODES, default=d.mode,
                        help="robust: one nominal design flies every plant; redesign: re-solve per run; "
                             "per-mass: one design per payload mass (continuation in mass order; a mass "
                             "above the hover limit flies the heaviest feasible design)")
    parser.add_argument("--runs-per-mass", type=int, default=d.runs_per_mass)
    parser.add_argument("--masses", default="200:540:10",
                        help="start:stop:step (stop included) or a comma list, kg")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--duration", type=float, default=d.duration, help="horizon, s")
    parser.add_argument("--ts", type=float, default=d.ts, help="sampling time, s")
    parser.add_argument("--chunk-size", type=int, default=d.chunk_size, help="runs per batch and per file")
    parser.add_argument("--devices", type=int, default=2, help="CPU cores exposed as devices (CPU only)")
    parser.add_argument("--position-disturbance", type=float, default=d.position_disturbance_m,
                        help="half-width of the uniform x_s, y_s offsets, m")
    parser.add_argument("--angle-disturbance", type=float, default=d.angle_disturbance_deg,
                        help="half-width of the uniform eps, theta, eta offsets, deg")
    parser.add_argument("--design-init", choices=ilqr.INITIALISATIONS, default=d.design_init,
                        help="initial guess of the robust mode's nominal design and of the per-mass "
                             "mode's first (lightest) design")
    parser.add_argument("--redesign-init", choices=("hover", "lqr"), default=d.redesign_init,
                        help="initial guess of each run's design in redesign mode")
    parser.add_argument("--redesign-batch-size", type=int, default=d.redesign_batch_size,
                        help="redesign solves vmapped together per device (1: one by one, best on CPU)")
    parser.add_argument("--max-iterations", type=int, default=d.max_iterations)
    parser.add_argument("--gauss-newton", action="store_true",
                        help="designs by the paper's Gauss-Newton iLQR and Step 5 stop (see ILQRConfig)")
    parser.add_argument("--out", required=True)
    parser.set_defaults(func=run)


def run(args, progress) -> int:
    """Run or resume the sweep, print Table 6."""
    from ..studies.montecarlo import SweepConfig, run_sweep, table6_markdown

    config = SweepConfig(
        masses=parse_masses(args.masses), runs_per_mass=args.runs_per_mass, seed=args.seed,
        duration=args.duration, ts=args.ts, mode=args.mode, chunk_size=args.chunk_size,
        position_disturbance_m=args.position_disturbance, angle_disturbance_deg=args.angle_disturbance,
        design_init=args.design_init, redesign_init=args.redesign_init,
        redesign_batch_size=args.redesign_batch_size, max_iterations=args.max_iterations,
        gauss_newton=args.gauss_newton,
    )
    report = run_sweep(config, args.out, progress=progress)
    t = report["timing_s"]
    say(f"montecarlo: {config.num_runs} runs in {t['total']:.1f} s (design {t['design']:.1f}, compile "
         f"{t['compile']:.1f}, simulate {t['simulate']:.1f}) -> {args.out}/montecarlo.json")
    print(table6_markdown(report))
    return OK

