"""`duhsls reproduce`: every scenario of the paper; report.md, figures/*.png and results.json in --out."""

from __future__ import annotations

from .common import FAILED, OK, count, positive, say, tuned_weights


def add_parser(sub) -> None:
    from ..model.uncertainty import PRESETS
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
    rep.add_argument("--skip-montecarlo", action="store_true", help="leave out the Monte Carlo stages")
    rep.add_argument("--montecarlo-runs-per-mass", type=count, default=d.montecarlo_runs_per_mass,
                     help="runs per payload of every Monte Carlo sweep (default %(default)s)")
    rep.add_argument("--montecarlo-uncertainty", type=_uncertainty, default=d.montecarlo_uncertainty,
                     metavar="NAME|FILE",
                     help="the sampled plants of the Monte Carlo experiments 2 and 3: a preset "
                          f"({', '.join(PRESETS)}) or a model file (default %(default)s)")
    rep.add_argument("--devices", type=count, default=2, help="CPU cores exposed as XLA devices")
    rep.add_argument("--weights", default=None, metavar="TUNING_JSON",
                     help="design with the weights of a `duhsls tune` result (its tuning.json) instead of "
                          "the paper's; the Monte Carlo keeps the paper's")
    rep.add_argument("--overwrite", action="store_true",
                     help="replace Monte Carlo results of other settings in --out (else refused)")
    rep.add_argument("--recompute-corrupt", action="store_true",
                     help="compute a Monte Carlo chunk or design file that cannot be read (else refused)")
    rep.set_defaults(func=run)


def run(args, progress) -> int:
    import dataclasses
    from pathlib import Path

    import numpy as np

    from .. import provenance
    from ..studies import montecarlo, reproduce
    from ..validation import check_solve_memory

    config = reproduce.QUICK if args.quick else reproduce.ReproduceConfig()
    overrides = {k: v for k, v in (("duration", args.duration), ("ts", args.ts)) if v is not None}
    if args.weights is not None:
        overrides |= {"weights": tuned_weights(Path(args.weights)),
                      "weights_source": f"tuned, from {args.weights}"}
    try:
        config = dataclasses.replace(config, montecarlo=not args.skip_montecarlo,
                                     memory_limit_gb=args.memory_limit_gb,
                                     montecarlo_runs_per_mass=args.montecarlo_runs_per_mass,
                                     montecarlo_uncertainty=args.montecarlo_uncertainty, **overrides)
    except ValueError as error:
        raise ValueError(f"--duration {config.duration:g} s, --ts {config.ts:g} s: {error}") from None
    # Checked before any stage runs, from the settings alone: a bad setting fails in the first second.
    horizon = f"--duration {config.duration:g} s at --ts {config.ts:g} s: "
    check_solve_memory(config.steps, np.float64, args.memory_limit_gb, what=horizon)
    sweeps = config.montecarlo_sweeps() if config.montecarlo else {}
    for sweep in sweeps.values():
        montecarlo.check_sweep_memory(sweep.config, np.float64, args.devices, args.memory_limit_gb)
    for sweep in sweeps.values():  # a folder of other sweeps is refused now, not after the other stages
        montecarlo.claim_folder(Path(args.out) / sweep.folder, sweep.config,
                                montecarlo.settings_hash(sweep.config, np.float64), args.overwrite)

    started = provenance.start()  # the checkout as this command found it, before it writes anything

    def run_montecarlo(sweep, folder, design_source):
        return montecarlo.run_sweep(sweep, folder, progress=progress, overwrite=args.overwrite,
                                    recompute_corrupt=args.recompute_corrupt,
                                    memory_limit_gb=args.memory_limit_gb,
                                    started=provenance.start(git=started.git), design_source=design_source)

    try:
        results = reproduce.run_reproduce(args.out, config, montecarlo_runner=run_montecarlo,
                                          progress=progress, started=started)
    except RuntimeError as error:
        say(f"duhsls reproduce: {error}")
        return FAILED
    say(f"wrote {args.out}/report.md, results.json and figures/ in {results['timing_s']['total']:.0f} s")
    return OK


def _uncertainty(text: str) -> str:
    """argparse type of --montecarlo-uncertainty: a preset name or a model file, checked (no JAX work)."""
    import argparse

    from ..model.uncertainty import load_uncertainty

    try:
        load_uncertainty(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text
