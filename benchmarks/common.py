"""Shared benchmark machinery: timing with compile time apart, JSON with provenance, plot output.

Every timed function is jitted, lowered and compiled explicitly (the compile
time is one figure), called once to warm up, then called `repeats` times with
`block_until_ready`; a figure is the median, min and max of those calls
(brax `test_utils.benchmark`). The machine is shared and noisy: compare
figures only within one run, against the baseline measured in that run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from duhsls_jax import provenance
from duhsls_jax.studies.files import strict_json, write_text

RESULTS_DIR = Path(__file__).parent / "results"
# The baselines' versions go into every benchmark file's provenance (None where not installed).
BASELINE_PACKAGES = ("diffilqrax", "casadi")


def summary(samples: list[float]) -> dict[str, Any]:
    """Median, min and max (s) of timing samples, with their count."""
    return {
        "median_s": statistics.median(samples),
        "min_s": min(samples),
        "max_s": max(samples),
        "repeats": len(samples),
    }


def time_calls(call: Callable[[], Any], repeats: int, warmup: int = 1) -> dict[str, Any]:
    """Time `call()` (which must block until its result is ready) after `warmup` calls."""
    for _ in range(warmup):
        call()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        samples.append(time.perf_counter() - start)
    return summary(samples)


def time_jitted(fn: Callable, args: tuple, repeats: int, *, static_argnums=()) -> tuple[dict[str, Any], Any]:
    """Compile `jax.jit(fn)` for `args`, then time it; returns (figures, one output).

    The figures hold `compile_s` (lowering and XLA compilation) apart from
    the run times of the compiled executable.
    """
    start = time.perf_counter()
    compiled = jax.jit(fn, static_argnums=static_argnums).lower(*args).compile()
    compile_s = time.perf_counter() - start
    dynamic = [a for i, a in enumerate(args) if i not in static_argnums]
    out = jax.block_until_ready(compiled(*dynamic))
    figures = time_calls(lambda: jax.block_until_ready(compiled(*dynamic)), repeats, warmup=0)
    figures["compile_s"] = compile_s
    return figures, out


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (or the platform's processor string)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict[str, Any]:
    """What the figures were measured on: CPU, cores, devices, library versions.

    The flat form older files and the quick-run test read; `write_json(...,
    started)` adds the full `provenance` block beside it.
    """
    import jaxlib

    devices = jax.devices()
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average_at_start": load,
        "platform": devices[0].platform,
        "device_kind": devices[0].device_kind,
        "num_devices": len(devices),
        "jax_version": jax.__version__,
        "jaxlib_version": jaxlib.__version__,
        "numpy_version": np.__version__,
        "python_version": platform.python_version(),
        "x64_enabled": bool(jax.config.jax_enable_x64),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def write_json(path: Path, payload: dict[str, Any], started: provenance.Started | None = None, *,
               command: str | None = None) -> None:
    """Write whole (a temporary file beside `path`, then renamed over it), strict, without absolute paths.

    With `started` (`provenance.start()`), the payload gets its `provenance`
    block (`duhsls_jax.provenance.finish`), `command` in it if given, else
    this process's. Non-finite numbers are written as null; every string
    that is an absolute path is made relative to `path`'s folder or the
    repository root.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if started is not None:
        payload = payload | {"provenance": provenance.finish(started, command=command, output_dir=path.parent,
                                                             packages=BASELINE_PACKAGES)}
    data = provenance.relative_paths(strict_json(_plain(payload)), path.parent)
    write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def run_study(section: str, module: str, argv, args, notes: str, body: Callable[..., dict]) -> dict:
    """A study run on its own (`python -m benchmarks.<module>`): `body(args, log)`'s figures under
    `section`, with the header (command, date, machine, notes) and provenance, written to `args.output`."""
    log = lambda text: print(text, flush=True)  # noqa: E731
    started = provenance.start()
    command = (provenance.command_line(output_dir=args.output.parent) if argv is None
               else shlex.join(["python", "-m", f"benchmarks.{module}", *argv]))
    header = {
        "suite": "duhsls_jax benchmarks", "section": section,
        "command": command,
        "date_utc": started.date_utc,
        "machine": {**machine_info(), "jax_num_cpu_devices_requested": args.devices},
        "notes": notes,
    }
    start = time.perf_counter()
    payload = header | {section: body(args, log)}
    payload["wall_s"] = time.perf_counter() - start
    write_json(args.output, payload, started, command=command)
    log(f"wrote {args.output}")
    return payload


def _plain(value):
    """Paths and other objects JSON has no type for, as strings; containers walked."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, bool | int | float | str | np.generic | np.ndarray):
        return value
    return value if hasattr(value, "__array__") else str(value)


def plot_iteration_times(path: Path, records: list[dict[str, Any]], baseline: list[dict[str, Any]]) -> None:
    """Median time of one iLQR iteration against horizon (log-log), one line per dtype and integrator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    series: dict[tuple[str, str], list[tuple[int, float, float, float]]] = {}
    for r in records:
        fig_ = r["iteration"]
        series.setdefault((r["dtype"], r["integrator"]), []).append(
            (r["horizon"], fig_["median_s"], fig_["min_s"], fig_["max_s"])
        )
    for (dtype, integrator), points in sorted(series.items()):
        points.sort()
        n, med, lo, hi = (np.array(v) for v in zip(*points))
        ax.errorbar(n, med * 1e3, yerr=[(med - lo) * 1e3, (hi - med) * 1e3], marker="o", capsize=3,
                    label=f"JAX iLQR iteration, {dtype}, {integrator}")
    for b in baseline:
        if "iteration" in b:
            ax.plot([b["horizon"]], [b["iteration"]["median_s"] * 1e3], "k^",
                    label=f"{b['name']} iteration (float64, rk4)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("horizon N (steps, Ts = 0.01 s)")
    ax.set_ylabel("median time per iteration (ms)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("iLQR iteration time, hover problem")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def base_comparison_args(argv, description: str, rounds: int, name: str, base_help: str):
    """Arguments of a comparison against a base checkout: base, --horizons, --rounds, --name, --output-dir."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("base", type=Path, help=base_help)
    parser.add_argument("--horizons", default="1000,5000")
    parser.add_argument("--rounds", type=int, default=rounds)
    parser.add_argument("--name", default=name)
    parser.add_argument("--output-dir", type=Path, default=RESULTS_DIR, help="where <name>.json goes")
    return parser.parse_args(argv)
