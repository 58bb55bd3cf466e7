"""`duhsls reproduce`: every scenario of the paper; report.md, figures/*.png and results.json in --out."""

from __future__ import annotations

from .common import FAILED, OK, count, positive, say


def add_parser(sub) -> None:
    from ..studies.montecarlo import SweepConfig
    from ..studies.reproduce import QUICK, ReproduceConfig

    d = ReproduceConfig()
    rep = sub.add_parser("reproduce", help="every scenario of the paper, with a report")
    rep.add_argument("--out", required=True)
    rep.add_argument("--quick", action="store_true",
                     help=f"short horizons ({QUICK.duration:g} s at Ts = {QUICK.ts:g} s): a smoke run")
    rep.add_argument("--duration", type=positive, default=None,
                     help=f"override the horizon, s (default {d.duration:g})")
    rep.add_argument("--ts", type=positive, default=None,
                     help=f"override the sampling time, s (default {d.ts:g})")
    rep.add_argument("--skip-montecarlo", action="store_true", help="leave out the Monte Carlo sweep")
    rep.add_argument("--montecarlo-runs-per-mass", type=count, default=SweepConfig().runs_per_mass,
                     help="runs per payload (default %(default)s)")
    rep.add_argument("--devices", type=count, default=2, help="CPU cores exposed as XLA devices")
    rep.add_argument("--weights", default=None, metavar="TUNING_JSON",
                     help="design with the weights of a `duhsls tune` result (its tuning.json) instead of "
                          "the paper's; the Monte Carlo keeps the paper's")
    rep.add_argument("--overwrite", action="store_true",
                     help="replace Monte Carlo results of other settings in --out (else refused)")
    rep.set_defaults(func=run)


def run(args, progress) -> int:
    import dataclasses
    from pathlib import Path

    import numpy as np

    from .. import provenance
    from ..studies import montecarlo, reproduce

    config = reproduce.QUICK if args.quick else reproduce.ReproduceConfig()
    overrides = {k: v for k, v in (("duration", args.duration), ("ts", args.ts)) if v is not None}
    if args.weights is not None:
        from ..studies.files import load_json

        tuned = load_json(Path(args.weights), "the weights file")
        if "weights" not in tuned:
            say(f"duhsls reproduce: {args.weights} holds no 'weights' (a tuning.json of `duhsls tune` does)")
            return FAILED
        overrides |= {"weights": tuned["weights"], "weights_source": f"tuned, from {args.weights}"}
    config = dataclasses.replace(config, montecarlo=not args.skip_montecarlo,
                                 memory_limit_gb=args.memory_limit_gb, **overrides)
    # Checked before any stage runs: a bad sweep setting fails in the first second.
    sweeps = {mode: montecarlo.SweepConfig(mode=mode, duration=config.duration, ts=config.ts,
                                           runs_per_mass=args.montecarlo_runs_per_mass)
              for mode in ("per-mass", "robust")}

    folders = {mode: Path(args.out) / "montecarlo" / mode.replace("-", "_") for mode in sweeps}
    if config.montecarlo:  # a folder of other sweeps is refused now, not after the other stages
        for mode, sweep in sweeps.items():
            montecarlo.claim_folder(folders[mode], sweep, montecarlo.settings_hash(sweep, np.float64),
                                    args.overwrite)

    started = provenance.start()  # the checkout as this command found it, before it writes anything

    def run_montecarlo(out_dir):
        return reproduce.montecarlo_results({
            mode: montecarlo.run_sweep(sweep, out_dir / mode.replace("-", "_"), progress=progress,
                                       overwrite=args.overwrite, memory_limit_gb=args.memory_limit_gb,
                                       started=provenance.start(git=started.git))
            for mode, sweep in sweeps.items()})

    try:
        results = reproduce.run_reproduce(args.out, config, montecarlo_runner=run_montecarlo,
                                          progress=progress, started=started)
    except RuntimeError as error:
        say(f"duhsls reproduce: {error}")
        return FAILED
    say(f"wrote {args.out}/report.md, results.json and figures/ in {results['timing_s']['total']:.0f} s")
    return OK
