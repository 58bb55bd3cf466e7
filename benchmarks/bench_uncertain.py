"""The Monte Carlo on sampled plants: several controllers on the same draws, and many runs at one mass.

`python -m benchmarks.bench_uncertain [--paper] [--uncertainty standard] [--many-runs 20000] ...`

Two sweeps (`montecarlo.run_sweep`, robust mode, each into a fresh folder,
on every device: `--devices`, default 2 CPU devices), and the baseline
measured in the same run:

- controllers: masses x runs per mass flown by ilqr, lqr and lmc on plants
  drawn from `--uncertainty` (default the `standard` preset: parameters,
  mean wind, turbulence, sensor noise, thrust lag), cable tensions checked;
- baseline: the same runs on the exact model, the iLQR law alone (the sweep
  without uncertainty);
- many: `--many-runs` runs at 300 kg on sampled plants, the iLQR law alone,
  in chunks of `--chunk-size` (memory bounded by the chunk), for a failure
  bound near 3 / runs.

Per sweep: the wall clock of the call and `timing_s` (design, compile,
simulate, total: the simulate figure is the runs' time after the designs,
compile apart), runs and flights per second of simulate, the peak resident
memory of this process after it, and the load average. The defaults are
small (6 masses x 4 runs, 10 s at Ts = 0.01 s, 2000 runs); `--paper` is the
issue's size: 35 masses x 20 runs and 20 000 runs, 50 s at Ts = 0.01 s.
Writes benchmarks/results/uncertain.json (`--output`).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

from .common import RESULTS_DIR, run_study  # noqa: E402

PAPER = dict(masses="200:540:10", runs_per_mass=20, duration=50.0, ts=0.01, many_runs=20000)
SMALL = dict(masses="200,300,400,500,510,540", runs_per_mass=4, duration=10.0, ts=0.01, many_runs=2000)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_uncertain",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--paper", action="store_true",
                        help="the paper's size: 35 masses x 20 runs x 3 controllers, 20 000 runs, 50 s")
    parser.add_argument("--masses", help=f"start:stop:step or a comma list, kg (default {SMALL['masses']})")
    parser.add_argument("--runs-per-mass", type=int)
    parser.add_argument("--duration", type=float, help="horizon, s")
    parser.add_argument("--ts", type=float, help="sampling time, s")
    parser.add_argument("--many-runs", type=int, help="runs of the one-mass sweep (0: leave it out)")
    parser.add_argument("--chunk-size", type=int, default=1000, help="runs per chunk")
    parser.add_argument("--uncertainty", default="standard", help="a preset or a JSON file")
    parser.add_argument("--controllers", default="ilqr,lqr,lmc")
    parser.add_argument("--devices", type=int, default=2, help="CPU devices (jax_num_cpu_devices)")
    parser.add_argument("--output", type=Path, default=RESULTS_DIR / "uncertain.json")
    args = parser.parse_args(argv)
    for key, value in (PAPER if args.paper else SMALL).items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    return args


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def _sweep(config, root: Path, name: str, log) -> dict:
    from duhsls_jax.studies import montecarlo

    load = os.getloadavg()
    start = time.perf_counter()
    report = montecarlo.run_sweep(config, root / name)
    wall = time.perf_counter() - start
    timing = report["timing_s"]
    flights = config.num_runs * len(config.controllers)
    record = {"name": name, "wall_s": wall, "timing_s": timing, "runs": config.num_runs,
              "controllers": list(config.controllers), "flights": flights, "steps": config.steps,
              "chunk_size": config.chunk_size, "runs_per_s": config.num_runs / timing["simulate"],
              "flights_per_s": flights / timing["simulate"], "peak_rss_mb": _peak_rss_mb(),
              "load_average_before": load, "load_average_after": os.getloadavg(),
              "not_stable": {mass: row["failures"]["not_stable"] for mass, row in report["masses"].items()},
              "rules": {rule: sum(row["rules"].get(rule, 0) for row in report["masses"].values())
                        for rule in sorted({r for row in report["masses"].values() for r in row["rules"]})},
              "replan_fallbacks": sum(row.get("replan_fallbacks", 0) for row in report["masses"].values())}
    log(f"{name}: {config.num_runs} runs x {len(config.controllers)} controllers of {config.steps} steps: "
        f"{wall:.1f} s (design {timing['design']:.1f}, compile {timing['compile']:.1f}, simulate "
        f"{timing['simulate']:.1f}); peak RSS {record['peak_rss_mb']:.0f} MB")
    return record


def run(args, log=print) -> dict:
    from duhsls_jax.cli.montecarlo import parse_controllers, parse_masses
    from duhsls_jax.model.uncertainty import load_uncertainty, uncertainty_to_dict
    from duhsls_jax.studies import montecarlo

    uncertainty = load_uncertainty(args.uncertainty)
    base = dict(masses=parse_masses(args.masses), runs_per_mass=args.runs_per_mass, duration=args.duration,
                ts=args.ts, chunk_size=args.chunk_size)
    exact = montecarlo.SweepConfig(**base)
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench_uncertain_") as tmp:
        root = Path(tmp)
        results["baseline"] = _sweep(exact, root, "exact_ilqr", log)
        sampled = dataclasses.replace(exact, uncertainty=uncertainty,
                                      controllers=parse_controllers(args.controllers))
        results["controllers"] = _sweep(sampled, root, "sampled_controllers", log)
        results["controllers"]["simulate_over_baseline"] = (results["controllers"]["timing_s"]["simulate"]
                                                           / results["baseline"]["timing_s"]["simulate"])
        if args.many_runs:
            many = dataclasses.replace(exact, masses=(300.0,), runs_per_mass=args.many_runs,
                                       uncertainty=uncertainty)
            results["many"] = _sweep(many, root, "sampled_one_mass", log)
    return {"settings": {k: list(v) if isinstance(v, tuple) else v for k, v in base.items()}
            | {"uncertainty": args.uncertainty, "uncertainty_model": uncertainty_to_dict(uncertainty),
               "mode": exact.mode}, **results}


def main(argv=None) -> dict:
    args = parse_args(argv)
    jax.config.update("jax_num_cpu_devices", args.devices)
    return run_study("uncertain", "bench_uncertain", argv, args,
                     "wall_s: one run_sweep call into a fresh folder; timing_s as in montecarlo.json "
                     "(compile apart); simulate_over_baseline: the sampled sweep's simulate seconds over the "
                     "exact-model iLQR sweep's, same runs, same process; the machine is shared: compare "
                     "figures of one run only.", run)


if __name__ == "__main__":
    main()
