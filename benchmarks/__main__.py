"""Run the benchmark suite: `python -m benchmarks [--quick] [--sections iteration,solve] [--repeats 5] ...`.

Writes one file per section, `<output-dir>/<section>.json` (every figure
with its dtype, horizon and batch size, and the run's `provenance`: commit,
versions, machine, load average at the run's start and the section's end,
date, command), each as soon as its section finishes, and `iteration.png` (iteration
time against horizon). The default output folder is `benchmarks/results`
(the committed, current figures); `--quick` writes to
`benchmarks/results/quick` (not committed). Enables float64 itself; float32
figures come from problems built with dtype float32. benchmarks/README.md
says which section backs which figure of the README and docs.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

from duhsls_jax import provenance  # noqa: E402
from duhsls_jax.studies import scenarios  # noqa: E402

from . import bench_batch, bench_ilqr, bench_limits, bench_peers, bench_sweeps, bench_uncertain  # noqa: E402
from .common import RESULTS_DIR, machine_info, plot_iteration_times, write_json  # noqa: E402

SECTIONS = ("iteration", "solve", "throughput", "baselines", "batch_solve", "monte_carlo", "tuning", "peers",
            "limits", "sweeps", "uncertain", "mpc")
# Run only when named in --sections: minutes of compilation ("tuning"), an extra package ("peers":
# diffilqrax, `pip install -e ".[peers]"`, and about half an hour at full size), whole Monte Carlo sweeps
# ("sweeps": `bench_sweeps` at its small size, or `--sweeps-paper` at the paper's: about 20 minutes), the
# Monte Carlo on sampled plants ("uncertain": `bench_uncertain`; `--uncertain-paper`: 700 x 3, 20 000 runs),
# the receding-horizon iLQR ("mpc": `bench_mpc` in its own process, pinned to one core: about 15 minutes).
OPT_IN = ("tuning", "peers", "sweeps", "uncertain", "mpc")


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def _names(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="CI-sized smoke run: tiny horizons, 2 repeats, small batches, no Ipopt")
    parser.add_argument("--horizons", type=_ints, help="iteration horizons (default 500,1000,2500,5000)")
    parser.add_argument("--repeats", type=int, help="timed calls per figure after warm-up (default 5)")
    parser.add_argument("--dtypes", type=_names, help="float64,float32 (default both)")
    parser.add_argument("--integrators", type=_names, help="rk4,euler (default both)")
    parser.add_argument("--solve-horizons", type=_ints, help="whole-solve horizons (default 500,1000,5000)")
    parser.add_argument("--solve-repeats", type=int, help="timed solves per horizon (default 5)")
    parser.add_argument("--solve-scenarios", type=lambda s: s.split(","), default=["hover"],
                        help="whole-solve scenarios: hover,tracking1,tracking2 (default hover)")
    parser.add_argument("--sim-horizon", type=int, help="closed-loop simulation horizon (default 1000)")
    parser.add_argument("--batch-sizes", type=_ints, help="simulation batch sizes (default 1,70,700)")
    parser.add_argument("--baseline-horizon", type=int, help="NumPy/Ipopt baseline horizon (default 500)")
    parser.add_argument("--baseline-solve", action="store_true", help="also time a whole NumPy iLQR solve")
    parser.add_argument("--no-casadi", action="store_true", help="skip the CasADi/Ipopt baseline")
    parser.add_argument("--devices", type=int, default=None,
                        help="number of CPU devices (sets jax_num_cpu_devices before any JAX computation)")
    parser.add_argument("--batch-solve-horizon", type=int, help="batched full-solve horizon (default 200)")
    parser.add_argument("--batch-solve-ts", type=float, help="batched full-solve step, s (default 0.05)")
    parser.add_argument("--batch-solve-sizes", type=_ints, help="batched solve batch sizes (default 1,70)")
    parser.add_argument("--batch-solve-map", type=int, default=1,
                        help="solves vmapped together per device, the groups mapped in sequence "
                             "(default 1, the Monte Carlo redesign mode's; 0 vmaps the whole batch)")
    parser.add_argument("--mc-steps", type=int, help="Monte Carlo steps of 0.01 s (default 5000)")
    parser.add_argument("--mc-robust-batches", type=_ints, help="robust batch sizes (default 70,350,700)")
    parser.add_argument("--mc-redesign-batches", type=_ints, help="redesign-mode batch sizes (default 4)")
    parser.add_argument("--tuning-duration", type=float, help="tuning problem duration, s (default 1)")
    parser.add_argument("--tuning-ts", type=float, help="tuning hover problem step, s (default 0.1)")
    parser.add_argument("--peer-horizons", type=_ints, help="peers: horizons (default 1000,5000)")
    parser.add_argument("--peer-scenarios", type=_names, help="peers: scenarios (default hover,tracking1)")
    parser.add_argument("--peer-rounds", type=int, help="peers: alternating timing rounds (default 3)")
    parser.add_argument("--peer-repeats", type=int, help="peers: iteration calls per round (default 3)")
    parser.add_argument("--peer-max-iter", type=int, help="peers: diffilqrax's iteration cap (default 200)")
    parser.add_argument("--peer-gn-iterations", type=int,
                        help="peers: our Gauss-Newton variant's iteration cap (default 1000)")
    parser.add_argument("--peer-gradient-horizons", type=_ints,
                        help="peers: gradient horizons (default 200,5000; an empty list skips them)")
    parser.add_argument("--limits-horizons", type=_ints,
                        help="limits: iteration horizons (default 1000,5000)")
    parser.add_argument("--limits-matmul-n", type=int, help="limits: matmul probe size n (default 2048)")
    parser.add_argument("--limits-copy-mb", type=float,
                        help="limits: bandwidth probe array, MB (default 256)")
    parser.add_argument("--sweeps-paper", action="store_true",
                        help="sweeps: the paper's size (35 masses x 20 runs, 50 s) instead of the small one")
    parser.add_argument("--uncertain-paper", action="store_true",
                        help="uncertain: 700 runs x 3 controllers and 20 000 runs at one mass, 50 s")
    parser.add_argument("--sections", type=_names, default=[s for s in SECTIONS if s not in OPT_IN],
                        help=f"comma-separated subset of {','.join(SECTIONS)} (default all but "
                             f"{','.join(OPT_IN)})")
    parser.add_argument("--output-dir", type=Path, default=None,
                        help="where <section>.json go (default benchmarks/results, --quick: .../quick)")
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args(argv)
    quick = args.quick
    defaults = dict(
        horizons=[10, 20] if quick else [500, 1000, 2500, 5000],
        repeats=2 if quick else 5,
        dtypes=["float64", "float32"],
        integrators=["rk4", "euler"],
        solve_horizons=[20] if quick else [500, 1000, 5000],
        solve_repeats=2 if quick else 5,
        sim_horizon=20 if quick else 1000,
        batch_sizes=[1, 4] if quick else [1, 70, 700],
        baseline_horizon=10 if quick else 500,
        batch_solve_horizon=10 if quick else 200,
        batch_solve_ts=0.05,
        batch_solve_sizes=[1, 2] if quick else [1, 70],
        mc_steps=20 if quick else 5000,
        mc_robust_batches=[2, 4] if quick else [70, 350, 700],
        mc_redesign_batches=[2] if quick else [4],
        tuning_duration=1.0,
        tuning_ts=0.1,
        peer_horizons=[20] if quick else [1000, 5000],
        peer_scenarios=["hover", "tracking1"],
        peer_rounds=1 if quick else 3,
        peer_repeats=1 if quick else 3,
        peer_max_iter=200,
        peer_gn_iterations=50 if quick else 1000,
        peer_gradient_horizons=[10] if quick else [200, 5000],
        limits_horizons=[20] if quick else [1000, 5000],
        limits_matmul_n=256 if quick else 2048,
        limits_copy_mb=8.0 if quick else 256.0,
        output_dir=RESULTS_DIR / "quick" if quick else RESULTS_DIR,
    )
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if quick:
        args.no_casadi = True
    if set(args.solve_scenarios) - set(scenarios.SCENARIOS):
        parser.error(f"--solve-scenarios {','.join(args.solve_scenarios)}: use names from "
                     f"{','.join(scenarios.SCENARIOS)}")
    if set(args.peer_scenarios) - set(scenarios.SCENARIOS):
        parser.error(f"--peer-scenarios {','.join(args.peer_scenarios)}: use names from "
                     f"{','.join(scenarios.SCENARIOS)}")
    unknown = set(args.sections) - set(SECTIONS)
    if unknown:
        parser.error(f"unknown sections {sorted(unknown)}: use {','.join(SECTIONS)}")
    if args.batch_solve_map < 0:
        parser.error(f"--batch-solve-map {args.batch_solve_map} must be >= 0 (0 vmaps the whole batch)")
    for d in args.dtypes:
        if d not in bench_ilqr.DTYPES:
            parser.error(f"dtype {d!r} is unknown: use float64 or float32")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.devices:
        # Before anything builds an array: the CPU backend reads it once, when it starts.
        jax.config.update("jax_num_cpu_devices", args.devices)
    log = lambda text: print(text, flush=True)  # noqa: E731
    run_started = provenance.start()
    command = (provenance.command_line(output_dir=args.output_dir) if argv is None
               else shlex.join(["python", "-m", "benchmarks", *argv]))
    header = {
        "suite": "duhsls_jax benchmarks",
        "command": command,
        "date_utc": run_started.date_utc,
        "machine": {**machine_info(), "jax_num_cpu_devices_requested": args.devices},
        "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "notes": "times in s: median/min/max over `repeats` calls after one warm-up call, "
                 "block_until_ready; compile_s is lowering + XLA compilation, apart.",
    }
    log(f"machine: {header['machine']['cpu_model']}, {header['machine']['cpu_count']} cores, "
        f"{header['machine']['device_kind']}; jax {header['machine']['jax_version']}")
    results, solutions = {}, {}

    def finish(section: str, data, started: provenance.Started, **extra) -> None:
        """Keep a section's figures and write its file at once: an interrupted run keeps what it measured."""
        results[section] = data
        out = args.output_dir / f"{section}.json"
        write_json(out, header | {"section": section, "wall_s": time.perf_counter() - started.clock,
                                  section: data, **extra}, started, command=command)
        log(f"wrote {out}")

    def start() -> provenance.Started:
        # The checkout's state at the run's start: later sections must not see the files earlier ones wrote.
        return provenance.start(git=run_started.git)

    if "iteration" in args.sections:
        t = start()
        finish("iteration", bench_ilqr.bench_iteration(args.horizons, args.dtypes, args.integrators,
                                                       args.repeats, log=log), t)
    if "solve" in args.sections:
        t = start()
        data, solutions = bench_ilqr.bench_solve(args.solve_horizons, args.dtypes, args.solve_repeats,
                                                 scenario_names=args.solve_scenarios, log=log)
        finish("solve", data, t)
    if "throughput" in args.sections:
        t = start()
        finish("throughput", bench_ilqr.bench_throughput(args.sim_horizon, args.batch_sizes, args.dtypes,
                                                         args.repeats, solutions, log=log), t)
    if "baselines" in args.sections:
        t = start()
        data = bench_ilqr.bench_baselines(args.baseline_horizon, max(args.repeats, 2), args.baseline_solve,
                                          not args.no_casadi, log=log)
        ratios = _ratios(results | {"baselines": data})
        for line in ratios:
            log(f"ratio: {line}")
        finish("baselines", data, t, baseline_ratios=ratios)
    if "batch_solve" in args.sections:
        t = start()
        finish("batch_solve", bench_batch.bench_batch_solve(
            args.batch_solve_horizon, args.batch_solve_ts, args.batch_solve_sizes, args.solve_repeats,
            map_batch=args.batch_solve_map or None, log=log), t)
    if "monte_carlo" in args.sections:
        t = start()
        finish("monte_carlo", bench_batch.bench_monte_carlo(
            args.mc_steps, bench_ilqr.TS, args.mc_robust_batches, args.mc_redesign_batches,
            args.solve_repeats, log=log), t)
    if "tuning" in args.sections:
        t = start()
        data = bench_batch.bench_tuning(args.tuning_duration, args.tuning_ts, args.repeats, log=log)
        finish("tuning", data, t)
    if "peers" in args.sections:
        t = start()
        data = {"comparison": bench_peers.bench_peers(
                    args.peer_horizons, args.peer_scenarios, args.peer_rounds, args.peer_repeats,
                    args.peer_max_iter, args.peer_gn_iterations, log=log),
                "gradients": bench_peers.bench_peer_gradients(args.peer_gradient_horizons,
                                                              max_iter=args.peer_max_iter, log=log)}
        finish("peers", data, t)
    if "limits" in args.sections:
        t = start()
        finish("limits", bench_limits.bench_limits(args.limits_horizons, args.repeats, args.limits_matmul_n,
                                                   args.limits_copy_mb, log=log), t)
    if "sweeps" in args.sections:
        t = start()
        finish("sweeps", bench_sweeps.run(bench_sweeps.parse_args(["--paper"] if args.sweeps_paper else []),
                                          log=log), t)
    if "uncertain" in args.sections:
        t = start()
        finish("uncertain", bench_uncertain.run(
            bench_uncertain.parse_args(["--paper"] if args.uncertain_paper else []), log=log), t)
    if "mpc" in args.sections:
        out = args.output_dir / "mpc.json"
        # Its own process: it pins itself to one core before JAX starts, and writes its own file.
        subprocess.run([sys.executable, "-m", "benchmarks.bench_mpc", "--output", str(out)], check=True)
        results["mpc"] = json.loads(out.read_text())["mpc"]
        log(f"wrote {out}")
    if not args.no_plot and results.get("iteration"):
        png = args.output_dir / "iteration.png"
        plot_iteration_times(png, results["iteration"],
                             [b for b in results.get("baselines", []) if b.get("benchmark") == "baseline"])
        log(f"wrote {png}")
    return results


def _ratios(payload) -> list[dict]:
    """Baseline time / JAX time at the same horizon (float64, RK4), both from this run."""
    ratios = []
    jax_iterations = {r["horizon"]: r for r in payload.get("iteration", [])
                      if r["dtype"] == "float64" and r["integrator"] == "rk4"}
    jax_solves = {r["horizon"]: r for r in payload.get("solve", []) if r["dtype"] == "float64"}
    for b in payload.get("baselines", []):
        if "skipped" in b:
            continue
        n = b["horizon"]
        if b["benchmark"] == "baseline" and n in jax_iterations:
            ratios.append({"what": "iteration", "baseline": b["name"], "horizon": n,
                           "baseline_over_jax": float(b["iteration"]["median_s"]
                                                      / jax_iterations[n]["iteration"]["median_s"])})
        if b["benchmark"] == "baseline_solve" and n in jax_solves:
            ratios.append({"what": "solve", "baseline": b["name"], "horizon": n,
                           "baseline_over_jax": float(b["solve_s"] / jax_solves[n]["solve"]["median_s"]),
                           "baseline_cost": b["cost"], "jax_cost": jax_solves[n]["cost"]})
    return ratios


if __name__ == "__main__":
    main()
