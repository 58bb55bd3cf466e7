"""The Monte Carlo sweeps end to end: the per-mass sweep and the redesign sweep, warm-started against cold.

`python -m benchmarks.bench_sweeps [--paper] [--masses ...] [--runs-per-mass ...] [--duration ...]`

Each sweep is one `montecarlo.run_sweep` into a fresh folder, in this
process, on every device (`--devices`, default 2 CPU devices):

- per-mass: the designs by continuation in two chains from the middle mass
  (the default, one chain per device), in one chain from the lightest (the
  order before chains), and cold: every design from its LQR guess
  (`solve_designs` per mass, no continuation), its iterations and seconds
  beside the warm-started ones;
- redesign: every run solved from its mass's per-mass design (the default)
  and cold, from its own LQR guess (`redesign_init="lqr"`).

Per sweep: the wall clock of the call, `timing_s` (design, compile apart,
simulate, total), the designs' iterations (mean, median, max, at the cap)
and, in redesign mode, the per-run solves' (`montecarlo.solve_summary`).
The first sweep of each kind compiles its programs: their compile seconds
are in `timing_s.compile`; later sweeps of the same shapes reuse them. The
defaults are small (6 masses including an infeasible one, 4 runs each, 10 s
at Ts = 0.01 s); `--paper` is the paper's size (35 masses x 20 runs, 50 s;
the cold redesign sweep then takes about 17 minutes on 2 cores, `--no-cold`
leaves it out). Writes benchmarks/results/sweeps.json (`--output`).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

from .common import RESULTS_DIR, run_study  # noqa: E402

PAPER = dict(masses="200:540:10", runs_per_mass=20, duration=50.0, ts=0.01)
SMALL = dict(masses="200,300,400,500,510,540", runs_per_mass=4, duration=10.0, ts=0.01)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_sweeps",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--paper", action="store_true",
                        help="the paper's sweep: masses 200:540:10, 20 runs each, 50 s at Ts = 0.01 s")
    parser.add_argument("--masses", help=f"start:stop:step or a comma list, kg (default {SMALL['masses']})")
    parser.add_argument("--runs-per-mass", type=int)
    parser.add_argument("--duration", type=float, help="horizon, s")
    parser.add_argument("--ts", type=float, help="sampling time, s")
    parser.add_argument("--modes", default="per-mass,redesign", help="per-mass,redesign (default both)")
    parser.add_argument("--no-cold", action="store_true", help="leave out the cold-start sweeps")
    parser.add_argument("--redesign-tolerance", type=float, help="default: SweepConfig's")
    parser.add_argument("--devices", type=int, default=2, help="CPU devices (jax_num_cpu_devices)")
    parser.add_argument("--cache", help="persistent compilation cache folder (default: none)")
    parser.add_argument("--output", type=Path, default=RESULTS_DIR / "sweeps.json")
    args = parser.parse_args(argv)
    for key, value in (PAPER if args.paper else SMALL).items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if set(args.modes) - {"per-mass", "redesign"}:
        parser.error(f"--modes {args.modes}: use per-mass and/or redesign")
    return args


def _iterations(values) -> dict:
    import numpy as np

    values = np.asarray(values, dtype=float)
    return {"mean": float(values.mean()), "median": float(np.median(values)), "max": int(values.max()),
            "total": int(values.sum())}


def _sweep(config, root: Path, name: str, log) -> dict:
    from duhsls_jax.studies import montecarlo

    load = os.getloadavg()
    start = time.perf_counter()
    report = montecarlo.run_sweep(config, root / name)
    wall = time.perf_counter() - start
    record = {"name": name, "mode": config.mode, "wall_s": wall, "timing_s": report["timing_s"],
              "load_average_before": load, "load_average_after": os.getloadavg(),
              "designs": report["design"], "solves": report.get("solves")}
    solves = record["solves"]
    log(f"{name}: {wall:.1f} s (design {report['timing_s']['design']:.1f}, compile "
        f"{report['timing_s']['compile']:.1f}, simulate {report['timing_s']['simulate']:.1f}); designs "
        f"{report['design']['iterations']}" + (f"; solves {solves['iterations']}" if solves else ""))
    return record


def _cold_designs(config, log) -> dict:
    """Every feasible design solved alone from `design_init` (no continuation): iterations and seconds."""
    from duhsls_jax.studies import montecarlo

    records = []
    start = time.perf_counter()
    for mass in sorted(set(config.masses)):
        if montecarlo.infeasibility(config.params.replace(m3=mass)) is None:
            records += montecarlo.solve_designs(dataclasses.replace(config, masses=(mass,)))[1]
    wall = time.perf_counter() - start
    summary = montecarlo.design_summary(records)
    log(f"per-mass cold designs: {summary['iterations']} in {summary['solve_s']:.1f} s of solving")
    return {"name": "per_mass_cold_designs", "wall_s": wall, "designs": summary,
            "iterations": _iterations([r["iterations"] for r in records])}


def run(args, log=print) -> dict:
    from duhsls_jax.cli.montecarlo import parse_masses
    from duhsls_jax.studies import montecarlo

    base = dict(masses=parse_masses(args.masses), runs_per_mass=args.runs_per_mass, duration=args.duration,
                ts=args.ts)
    if args.redesign_tolerance:
        base["redesign_tolerance"] = args.redesign_tolerance
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench_sweeps_") as tmp:
        root = Path(tmp)
        if "per-mass" in args.modes:
            config = montecarlo.SweepConfig(mode="per-mass", **base)
            results["per_mass"] = {
                "two_chains": _sweep(config, root, "per_mass_two_chains", log),
                "one_chain": _sweep(dataclasses.replace(config, design_chains=1), root, "per_mass_one_chain",
                                    log),
            }
            if not args.no_cold:
                results["per_mass"]["cold"] = _cold_designs(config, log)
        if "redesign" in args.modes:
            config = montecarlo.SweepConfig(mode="redesign", **base)
            results["redesign"] = {"warm": _sweep(config, root, "redesign_warm", log)}
            if not args.no_cold:
                results["redesign"]["cold"] = _sweep(dataclasses.replace(config, redesign_init="lqr"), root,
                                                     "redesign_cold", log)
    return {"settings": {k: list(v) if isinstance(v, tuple) else v for k, v in base.items()}
            | {"num_runs": len(base["masses"]) * base["runs_per_mass"]}, **results}


def main(argv=None) -> dict:
    args = parse_args(argv)
    jax.config.update("jax_num_cpu_devices", args.devices)
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return run_study("sweeps", "bench_sweeps", argv, args,
                     "wall_s: one run_sweep call into a fresh folder; timing_s as in montecarlo.json "
                     "(compile apart); iterations over the solved designs and runs; the machine is shared: "
                     "compare figures of one run only.", run)


if __name__ == "__main__":
    main()
