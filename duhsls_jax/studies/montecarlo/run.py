"""The Monte Carlo payload-mass sweep of Section 4.1 (Table 6, Figure 12), batched and sharded.

A sweep is data (`sweep_config.SweepConfig`: payload masses, runs per mass,
the distribution of the initial disturbances, the horizon, the mode and the
stability rule); its runs are evaluated chunk by chunk, batched and sharded
over every device (`sweep_batch`), each chunk saved as it finishes; the
report (verdicts, statistics, Table 6, Figure 12) is `sweep_report`'s. The
sweep's public names from those modules are importable from here too.

Running on a cluster. Start one process per host, each seeing its local
accelerators, call `jax.distributed.initialize()` (coordinator address,
process count and id from the environment or arguments) before anything else,
then call `run_sweep` with the same config and output directory in every
process: the mesh spans every host's devices, each process builds the same
inputs (the draws are deterministic), each chunk is split across all
devices (`jax.shard_map`: each device runs its share, its iLQR loops
included, independently) and the per-run metrics are gathered to every
process, and only process 0
writes files. The output directory must be on a shared file system so that
a restarted job resumes from the chunks already written. On one machine with
several GPUs nothing changes; on CPU, expose cores as devices with
`jax.config.update("jax_num_cpu_devices", N)` before JAX computes anything
(`duhsls montecarlo --devices N` does this).

Outputs in the output directory: `chunks/chunk_NNNN.npz` (per-run metrics,
written as each chunk finishes, with a settings hash; a rerun skips the
chunks that match and recomputes the rest), `design.npz` (robust mode),
`montecarlo.json` (see `run_sweep`), `montecarlo_runs.csv`, `figure12.png`
and `table6.md` (`sweep_report`: verdicts, statistics, Table 6, Figure 12).
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from ...control import ilqr
from ..progress import ProgressCallback, notify
from .batch import RunMetrics, evaluate_chunk
from .config import SweepConfig, design_nominal, disturbance_half_widths, initial_states, run_masses
from .report import json_safe, summarise, write_outputs

_VERDICT_ONLY = ("unstable_position_error_m", "unstable_angle_deg", "marginal_angle_deg",
                 "marginal_position_error_m", "marginal_saturation_fraction")


def settings_hash(config: SweepConfig, dtype) -> str:
    """Hash of everything that shapes the per-run results.

    Left out: the device count (results agree to rounding) and the verdict
    thresholds (verdicts are made from the stored metrics, so changing a
    threshold re-classifies a finished sweep without rerunning it).
    """
    from ... import __version__

    settings = {k: v for k, v in config.to_dict().items() if k not in _VERDICT_ONLY}
    text = json.dumps({"config": settings, "dtype": str(np.dtype(dtype)), "version": __version__},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _load_chunk(path: Path, digest: str, indices: np.ndarray):
    try:
        with np.load(path) as data:
            if str(data["settings_hash"]) != digest or not np.array_equal(data["run_index"], indices):
                return None
            return {name: data[name] for name in RunMetrics._fields}
    except (OSError, KeyError, ValueError):
        return None


def _save_npz(path: Path, **arrays) -> None:
    """Write atomically: an interrupted write leaves no half file that could pass as done."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    partial = path.with_name(path.name + ".partial")
    partial.write_bytes(buffer.getvalue())
    os.replace(partial, path)


def _design(config, out: Path, digest, dtype, writer, progress):
    """The robust design, loaded from out/design.npz when it matches, else solved (and saved)."""
    path = out / "design.npz"
    if path.exists():
        with np.load(path) as data:
            # A design saved by an older version may lack a field: solve again.
            if str(data["settings_hash"]) == digest and set(ilqr.ILQRSolution._fields) <= set(data.files):
                fields = {name: jnp.asarray(data[name]) for name in ilqr.ILQRSolution._fields}
                return ilqr.ILQRSolution(**fields), 0.0
    notify(progress, "montecarlo", 0, 1, "design",
           f"designing the iLQR for {config.nominal_mass:g} kg ({config.steps} steps)")
    start = time.perf_counter()
    solution = jax.block_until_ready(design_nominal(config, dtype))
    elapsed = time.perf_counter() - start
    if writer:
        _save_npz(path, settings_hash=digest, **{k: np.asarray(v) for k, v in solution._asdict().items()})
    return solution, elapsed


def run_sweep(config: SweepConfig, out_dir, *, progress: ProgressCallback | None = None, devices=None,
              dtype=None, after_chunk=None) -> dict:
    """Run (or resume) the sweep, write its files to `out_dir` and return the montecarlo.json content.

    Args:
        config: the sweep.
        out_dir: output directory (created).
        progress: called with a `ProgressEvent` per chunk (and for the design).
        devices: devices of the mesh; default every device (`jax.devices()`).
        dtype: float dtype; default JAX's default float (float64 under x64).
        after_chunk: optional hook called with the chunk index after each
            chunk file is written (tests use it to interrupt a sweep).

    Returns:
        {"settings", "design", "masses": {"<kg>": {"position_error_m" and
        "theta1_error_deg": {mean, std, ci95_low, ci95_high, count, excluded},
        "max_thrust_N": {P1, P2}, "status", "counts": {stable, marginal,
        unstable, diverged}, "runs", "converged", "saturated"}}, "timing_s":
        {design, compile, simulate, total}}. NaN is written as null.
    """
    total_start = time.perf_counter()
    dtype = np.dtype(dtype or jnp.result_type(float))
    devices = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), ("batch",))
    writer = jax.process_index() == 0
    out = Path(out_dir)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    digest = settings_hash(config, dtype)
    states0, masses = initial_states(config).astype(dtype), run_masses(config).astype(dtype)
    chunk = min(config.chunk_size, config.num_runs)
    padded = -(-chunk // len(devices)) * len(devices)
    n_chunks = -(-config.num_runs // chunk)
    timing = {"design": 0.0, "compile": 0.0, "simulate": 0.0}
    design, results = None, []
    for c in range(n_chunks):
        indices = np.arange(c * chunk, min((c + 1) * chunk, config.num_runs))
        path = out / "chunks" / f"chunk_{c:04d}.npz"
        loaded = _load_chunk(path, digest, indices) if path.exists() else None
        if loaded is not None:
            results.append(loaded)
            notify(progress, "montecarlo", c + 1, n_chunks, "chunk",
                   f"runs {indices[0]}-{indices[-1]}: already done")
            continue
        if config.mode == "robust" and design is None:
            design, timing["design"] = _design(config, out, digest, dtype, writer, progress)
        values, compile_s, elapsed = evaluate_chunk(config, states0[indices], masses[indices], design, mesh,
                                               padded)
        timing["compile"] += compile_s
        timing["simulate"] += elapsed
        if writer:
            _save_npz(path, settings_hash=digest, run_index=indices, devices=len(devices), **values)
        results.append(values)
        notify(progress, "montecarlo", c + 1, n_chunks, "chunk",
               f"runs {indices[0]}-{indices[-1]} ({masses[indices[0]]:g}-{masses[indices[-1]]:g} kg) on "
               f"{len(devices)} device(s): {elapsed:.1f} s, {int(values['diverged'].sum())} diverged")
        if after_chunk is not None:
            after_chunk(c)
    runs = {k: np.concatenate([r[k] for r in results]) for k in RunMetrics._fields}
    if config.mode == "robust" and design is None:
        design, _ = _design(config, out, digest, dtype, writer, progress)
    timing["total"] = time.perf_counter() - total_start
    report = _report(config, runs, design, digest, dtype, devices, timing)
    if writer:
        write_outputs(out, config, runs, states0, masses, report)
    return report


def _report(config, runs, design, digest, dtype, devices, timing) -> dict:
    per_mass = summarise(config, runs)
    settings = config.to_dict() | {
        "settings_hash": digest, "dtype": str(dtype), "devices": len(devices),
        "device_kind": devices[0].device_kind, "platform": devices[0].platform,
        "processes": jax.process_count(), "num_runs": config.num_runs,
        "disturbance": "independent uniform offsets on the initial state, half-widths (SI) "
                       + str(disturbance_half_widths(config).round(6).tolist()),
    }
    design_info = None
    if design is not None:
        design_info = {"status": ilqr.status_name(design.status), "iterations": int(design.iterations),
                       "cost": float(design.cost), "payload_mass_kg": config.nominal_mass}
    return json_safe({"settings": settings, "design": design_info, "masses": per_mass, "timing_s": timing})
