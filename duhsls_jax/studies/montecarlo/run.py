"""The Monte Carlo payload-mass sweep of Section 4.1 (Table 6, Figure 12), batched and sharded.

A sweep is data (`config.SweepConfig`: payload masses, runs per mass, the
distribution of the initial disturbances, the horizon, the mode and the
verdict rule); its designs (robust: one; per-mass and redesign: one per mass,
`permass`, the redesign runs' warm starts)
are solved first and saved, then its runs are evaluated chunk by chunk,
batched and sharded over every device (`batch`), each chunk saved as it
finishes; the report (verdicts, statistics, Table 6, Figure 12) is
`report`'s.

Running on a cluster (docs/montecarlo.md, "Running on a cluster"). Start
one process per host, each seeing its local devices, call
`jax.distributed.initialize()` (coordinator address, process count and id)
before anything else (`duhsls montecarlo --coordinator ... --num-processes
... --process-id ...` does), then call `run_sweep` with the same config and
output directory in every process: the mesh spans every process's devices,
each process builds the same inputs (the draws are deterministic), solves or
loads the per-mass designs and takes process 0's, each chunk is split across
all devices (`jax.shard_map`: each device runs its share, its iLQR loops
included, independently), the per-run metrics are gathered to every process,
and only process 0 writes files. The output directory must be on a shared
file system so that a restarted job resumes from the chunks already
written. On one machine with several GPUs nothing changes; on CPU, expose
cores as devices with `jax.config.update("jax_num_cpu_devices", N)` before
JAX computes anything (`duhsls montecarlo --devices N` does this).

Outputs in the output directory: `chunks/chunk_NNNN.npz` (per-run metrics,
written as each chunk finishes, with a settings hash; a rerun skips the
chunks that match and recomputes the rest), `design.npz` (robust mode) or
`designs.npz` (per-mass and redesign modes), with the settings hash and the
design hash (`design_hash`: another sweep with the same designs may fly
them, `run_sweep`'s `design_source`), `montecarlo.json` (see
`run_sweep`), `montecarlo_runs.csv`, `figure12.png` and `table6.md`
(`report`: verdicts, statistics, Table 6, Figure 12), and `.lock`, held by
the sweep that writes into the folder (`run_folder`).
"""
from __future__ import annotations

import contextlib
import json
import time
import zipfile
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from ... import provenance
from ...control import ilqr
from ...model.geometry import NUM_STATES
from ...model.uncertainty import PlantUncertainty, uncertainty_to_dict
from ...validation import check_memory, check_solve_memory, solve_memory_bytes
from .. import run_folder
from ..files import strict_json
from ..progress import ProgressCallback, notify
from .batch import RunMetrics, evaluate_chunk
from .config import (
    SweepConfig,
    design_controllers,
    design_nominal,
    disturbance_half_widths,
    initial_states,
    run_masses,
)
from .permass import MassDesigns, design_summary, solve_designs
from .report import paired_differences, row_controllers, rule_descriptions, summarise, write_outputs

# Settings that sweeps did not have when their folders were first written: hashed only when they differ
# from these defaults, so such a folder (an exact plant, the iLQR law alone) keeps its hash.
_HASHED_WHEN_SET = {"uncertainty": uncertainty_to_dict(PlantUncertainty()), "controllers": ["ilqr"]}


def settings_hash(config: SweepConfig, dtype) -> str:
    """Hash of everything that shapes the per-run results.

    Left out: the device count (results agree to rounding) and the verdict
    thresholds (verdicts are made from the stored metrics, so changing a
    threshold re-classifies a finished sweep without rerunning it).
    """
    settings = {key: value for key, value in config.hashed_settings().items()
                if key not in _HASHED_WHEN_SET or value != _HASHED_WHEN_SET[key]}
    return run_folder.settings_hash({"config": settings, "dtype": str(np.dtype(dtype))})


def design_hash(config: SweepConfig, dtype) -> str:
    """Hash of what shapes the sweep's designs (`SweepConfig.design_settings`), stored in its design file.

    Two sweeps with the same design hash fly the same designs, whatever
    their plants' uncertainty, runs or controllers: one may take the
    other's design file (`run_sweep`'s `design_source`) instead of solving.
    """
    return run_folder.settings_hash({"design": config.design_settings(), "dtype": str(np.dtype(dtype))})


# The sweep's result files; montecarlo.json's settings say what differs from another sweep.
_RESULT_FILES = ("montecarlo.json", "design.npz", "designs.npz", "chunks/chunk_*.npz")


def _folder(out: Path, config: SweepConfig, digest: str) -> run_folder.RunFolder:
    return run_folder.RunFolder(Path(out), digest, config.hashed_settings(), "sweep")


def claim_folder(out: Path, config: SweepConfig, digest: str, overwrite: bool = False) -> None:
    """Refuse a folder that holds another sweep's results unless `overwrite` (the message says what differs).

    Another sweep: montecarlo.json or a design or chunk file with another
    settings hash. With `overwrite` its files are replaced as the new sweep
    reaches them (never mixed in: every file carries its hash).
    """
    _folder(out, config, digest).claim(_RESULT_FILES, overwrite)


def _load_chunk(folder: run_folder.RunFolder, path: Path, indices: np.ndarray, recompute_corrupt=False):
    loaded = folder.read_npz(path, RunMetrics._fields + ("run_index",), recompute_corrupt)
    if loaded is None or not np.array_equal(loaded.pop("run_index"), indices):
        return None
    return loaded


class _Designs(NamedTuple):
    """What a sweep flies and what its report says about it."""

    design: object  # robust: an ILQRSolution; per-mass and redesign: a MassDesigns
    summary: dict | None  # montecarlo.json's "design"
    records: dict  # per-mass and redesign: {"<kg>": that mass's design record}
    solve_s: float  # solving in this call, wall clock (robust: compile included), s
    compile_s: float  # compiling the per-mass designs in this call, s


def _solution(arrays: dict, prefix: str = "") -> ilqr.ILQRSolution:
    fields = ilqr.ILQRSolution._fields
    return ilqr.ILQRSolution(**{name: jnp.asarray(arrays[prefix + name]) for name in fields})


def _borrowed(path: Path, names, digest: str) -> dict | None:
    """The arrays `names` of another sweep's design file whose `design_hash` is `digest`, else None.

    A missing, unreadable or other file is no error: the sweep solves its own designs.
    """
    try:
        with np.load(path) as data:
            if "design_hash" not in data.files or str(data["design_hash"]) != digest:
                return None
            return {name: data[name] for name in names}
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):  # absent or unreadable
        return None


def _stored_designs(config, folder, name, names, dtype, writer, source, recompute_corrupt) -> dict | None:
    """A design file's arrays: this sweep's own (`name` in `folder`), else a copy of `source`'s one with
    the same design hash (written into `folder`, so a resume needs no source), else None (solve)."""
    stored = folder.read_npz(folder.path / name, names, recompute_corrupt)
    if stored is not None or source is None:
        return stored
    digest = design_hash(config, dtype)
    stored = _borrowed(Path(source) / name, names, digest)
    if stored is not None and writer:
        folder.save_npz(folder.path / name, design_hash=digest, **stored)
    return stored


def _robust_design(config, folder, dtype, writer, progress, recompute_corrupt=False,
                   memory_limit_gb=None, source=None) -> _Designs:
    """The robust design, loaded from design.npz in `folder` (or `source`, `_stored_designs`) when it
    matches, else solved (and saved)."""
    stored = _stored_designs(config, folder, "design.npz", ilqr.ILQRSolution._fields, dtype, writer, source,
                             recompute_corrupt)
    elapsed = 0.0
    if stored is not None:
        solution = _solution(stored)
    else:
        notify(progress, "montecarlo", 0, 1, "design",
               f"designing the iLQR for {config.nominal_mass:g} kg ({config.steps} steps)")
        start = time.perf_counter()
        solution = jax.block_until_ready(design_nominal(config, dtype, memory_limit_gb))
        elapsed = time.perf_counter() - start
        if writer:
            folder.save_npz(folder.path / "design.npz", design_hash=design_hash(config, dtype),
                            **{k: np.asarray(v) for k, v in solution._asdict().items()})
    summary = {"status": ilqr.status_name(solution.status), "iterations": int(solution.iterations),
               "cost": float(solution.cost), "payload_mass_kg": config.nominal_mass}
    return _Designs(solution, summary, {}, elapsed, 0.0)


_SOLUTION_KEYS = tuple("solution_" + name for name in ilqr.ILQRSolution._fields)


def _mass_designs(config, folder, dtype, writer, progress, recompute_corrupt=False,
                  memory_limit_gb=None, source=None) -> _Designs:
    """The per-mass designs, loaded from designs.npz in `folder` (or `source`, `_stored_designs`) when it
    matches, else solved (and saved).

    Under `jax.distributed` every process solves them (or loads them) on its
    own devices and then takes process 0's, so every device flies the
    designs that process 0 writes.
    """
    path = folder.path / "designs.npz"
    stored = _stored_designs(config, folder, "designs.npz", ("masses", "records") + _SOLUTION_KEYS, dtype,
                             writer, source, recompute_corrupt)
    if stored is not None:
        designs = MassDesigns(jnp.asarray(stored["masses"]), _solution(stored, "solution_"))
        records, compile_s = json.loads(str(stored["records"])), 0.0
        solve_s = 0.0
    else:
        start = time.perf_counter()
        designs, records, compile_s = solve_designs(config, dtype, progress, memory_limit_gb=memory_limit_gb)
        solve_s = time.perf_counter() - start - compile_s
        if writer:
            folder.save_npz(path, design_hash=design_hash(config, dtype), masses=np.asarray(designs.masses),
                            records=json.dumps(records),
                            **{key: np.asarray(v) for key, v in zip(_SOLUTION_KEYS, designs.solutions)})
    if jax.process_count() > 1:  # process 0's designs, bit for bit (an all-gather copies, a psum would not)
        from jax.experimental import multihost_utils

        gathered = multihost_utils.process_allgather(jax.tree.map(np.asarray, designs), tiled=False)
        designs = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[0]), gathered)
    by_mass = {f"{r['payload_mass_kg']:g}": r for r in records}
    return _Designs(designs, design_summary(records), by_mass, solve_s, compile_s)


def solve_summary(runs: dict) -> dict:
    """The redesign mode's per-run solves at a glance (runs: the `RunMetrics` fields, NumPy).

    {"runs", "solved" (runs whose own problem was solved), "not_solved"
    (infeasible payloads: no solve), "statuses" {label: runs}, "iterations":
    {mean, median, max, total, at_cap} over the solved runs}.
    """
    status = np.asarray(runs["solver_status"]).astype(int)
    solved = status != ilqr.SolverStatus.INFEASIBLE
    iterations = np.asarray(runs["solver_iterations"])[solved].astype(float)
    statuses = {ilqr.status_name(code): int(np.sum(status == code)) for code in np.unique(status)}
    stats = ({"mean": float(iterations.mean()), "median": float(np.median(iterations)),
              "max": int(iterations.max()), "total": int(iterations.sum())} if iterations.size else
             {"mean": None, "median": None, "max": None, "total": 0})
    return {"runs": int(status.size), "solved": int(solved.sum()), "not_solved": int((~solved).sum()),
            "statuses": statuses,
            "iterations": stats | {"at_cap": int(np.sum(status == ilqr.SolverStatus.ITERATION_LIMIT))}}


def run_sweep(config: SweepConfig, out_dir, *, progress: ProgressCallback | None = None, devices=None,
              dtype=None, after_chunk=None, overwrite: bool = False, recompute_corrupt: bool = False,
              started: provenance.Started | None = None, memory_limit_gb: float | None = None,
              design_source=None) -> dict:
    """Run (or resume) the sweep, write its files to `out_dir` and return the montecarlo.json content.

    Args:
        config: the sweep.
        out_dir: output directory (created).
        progress: called with a `ProgressEvent` per chunk (and for the design).
        devices: devices of the mesh; default every device (`jax.devices()`).
        dtype: float dtype; default JAX's default float (float64 under x64).
        after_chunk: optional hook called with the chunk index after each
            chunk file is written (tests use it to interrupt a sweep).
        overwrite: replace the results of a sweep with other settings in
            `out_dir` (without it such a folder is refused: `claim_folder`).
        recompute_corrupt: compute a chunk or design file that cannot be
            read again (without it a corrupt file raises ValueError naming it).
        memory_limit_gb: the most memory one design's solve, and one chunk's
            flights (with the redesign mode's solves running at once), may
            take, GB (`ilqr.solve`'s; None: its default); checked from the
            settings before anything is built.
        started: `provenance.start()` of the command this sweep is part of
            (its git state is recorded); default: now.
        design_source: the folder of another sweep whose design file
            (design.npz, designs.npz) this one may fly instead of solving
            its own: taken when its `design_hash` is this sweep's (the same
            designs: only the plants' uncertainty, the runs or the
            controllers differ), and copied into `out_dir`; else ignored.

    The output folder is locked while the sweep runs (by the writing
    process, `run_folder.lock`): a second sweep into it raises ValueError.

    Returns:
        {"settings", "verdict_rules" ({rule: meaning}), "design" (robust:
        the design's status, iterations, cost, payload; per-mass and
        redesign: `permass.design_summary` of the per-mass designs),
        "solves" (redesign mode only: `solve_summary` of the runs' solves),
        "masses": {"<kg>":
        {"position_error_m" and "theta1_error_deg": {mean, std, ci95_low,
        ci95_high, count, excluded}, "max_thrust_N": {P1, P2}, "status",
        "verdict_rule", "rules", "counts": {stable, offset, marginal,
        unstable, diverged}, "runs", "converged", "saturated",
        "design_mass_kg" (the mass the flown law was designed for: in
        redesign mode the run's own, or for an infeasible payload the
        design it flies) and, in per-mass and redesign modes, "design" (the
        mass's `permass.solve_designs` record: status, reason, iterations,
        cost, solve_s, warm_started); redesign mode also "solves"
        (`solve_summary` of the mass's runs)}}, "timing_s": {design (the
        designs' wall clock, compile apart), compile, simulate, total (s);
        per-mass and redesign modes also design_compile, included in
        compile}}, "provenance" (`provenance.finish`: commit, versions,
        machine, load average, date, command). NaN is written as null.
    """
    total_start = time.perf_counter()
    started = started or provenance.start()
    dtype = np.dtype(dtype or jnp.result_type(float))
    devices = list(jax.devices() if devices is None else devices)
    check_sweep_memory(config, dtype, len(devices), memory_limit_gb)  # from the settings, before any work
    mesh = Mesh(np.array(devices), ("batch",))
    writer = jax.process_index() == 0
    out = Path(out_dir)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    folder = _folder(out, config, settings_hash(config, dtype))
    with folder.lock() if writer else contextlib.nullcontext():  # under jax.distributed, process 0 writes
        folder.claim(_RESULT_FILES, overwrite)
        states0, masses = initial_states(config).astype(dtype), run_masses(config).astype(dtype)
        chunk = min(config.chunk_size, config.num_runs)
        padded = -(-chunk // len(devices)) * len(devices)
        n_chunks = -(-config.num_runs // chunk)
        solve = _robust_design if config.mode == "robust" else _mass_designs
        designs = solve(config, folder, dtype, writer, progress, recompute_corrupt, memory_limit_gb,
                        design_source)
        laws = design_controllers(config, dtype)
        names = np.asarray(config.controllers)
        run_in_mass = np.arange(config.num_runs) % config.runs_per_mass
        timing = {"design": designs.solve_s, "compile": designs.compile_s, "simulate": 0.0}
        if config.mode != "robust":
            timing["design_compile"] = designs.compile_s
        results = []
        for c in range(n_chunks):
            indices = np.arange(c * chunk, min((c + 1) * chunk, config.num_runs))
            rows = np.repeat(indices, len(names))  # the run of each (run, controller) row
            path = out / "chunks" / f"chunk_{c:04d}.npz"
            loaded = _load_chunk(folder, path, rows, recompute_corrupt)
            if loaded is not None:
                results.append(loaded)
                notify(progress, "montecarlo", c + 1, n_chunks, "chunk",
                       f"runs {indices[0]}-{indices[-1]}: already done")
                continue
            values, compile_s, elapsed = evaluate_chunk(config, states0[indices], masses[indices],
                                                        designs.design, mesh, padded, run_in_mass[indices],
                                                        laws)
            timing["compile"] += compile_s
            timing["simulate"] += elapsed
            if writer:
                folder.save_npz(path, run_index=rows, controller=np.tile(names, indices.size),
                                devices=len(devices), **values)
            results.append(values)
            notify(progress, "montecarlo", c + 1, n_chunks, "chunk",
                   f"runs {indices[0]}-{indices[-1]} ({masses[indices[0]]:g}-{masses[indices[-1]]:g} kg) on "
                   f"{len(devices)} device(s): {elapsed:.1f} s, {int(values['diverged'].sum())} diverged")
            if after_chunk is not None:
                after_chunk(c)
        runs = {k: np.concatenate([r[k] for r in results]) for k in RunMetrics._fields}
        timing["total"] = time.perf_counter() - total_start
        report = _report(config, runs, designs, folder.digest, dtype, devices, timing)
        report["provenance"] = provenance.finish(started, output_dir=out)
        if writer:
            write_outputs(out, config, runs, states0, masses, report)
    return report


def _report(config, runs, designs: _Designs, digest, dtype, devices, timing) -> dict:
    by_controller = {}
    masses = run_masses(config)
    first = row_controllers(config) == 0  # the solver's metrics are the same in every controller's rows
    for c, name in enumerate(config.controllers):
        by_controller[name] = per_mass = summarise(config, runs, c)
        for key, row in per_mass.items():
            if name != "ilqr" or config.mode == "robust":
                row["design_mass_kg"] = config.nominal_mass
                continue
            row["design"] = designs.records[key]
            row["design_mass_kg"] = designs.records[key]["design_mass_kg"]
            if config.mode == "redesign":  # a feasible run's law is its own solve, for its own mass
                row["solves"] = solve_summary({k: np.asarray(runs[k])[first][masses == float(key)]
                                               for k in ("solver_status", "solver_iterations")})
    settings = config.to_dict() | {
        "settings_hash": digest, "dtype": str(dtype), "devices": len(devices),
        "device_kind": devices[0].device_kind, "platform": devices[0].platform,
        "processes": jax.process_count(), "num_runs": config.num_runs,
        "disturbance": "independent uniform offsets on the initial state, half-widths (SI) "
                       + str(disturbance_half_widths(config).round(6).tolist()),
    }
    report = {"settings": settings, "verdict_rules": rule_descriptions(config), "design": designs.summary,
              "masses": by_controller[config.controllers[0]], "timing_s": timing}
    if len(config.controllers) > 1:
        report["controllers"] = by_controller
        report["paired"] = paired_differences(config, runs)
    if config.mode == "redesign":
        report["solves"] = solve_summary({k: np.asarray(runs[k])[first]
                                          for k in ("solver_status", "solver_iterations")})
    return strict_json(report)


def check_sweep_memory(config: SweepConfig, dtype=np.float64, devices: int = 1,
                       memory_limit_gb: float | None = None) -> None:
    """Refuse a sweep whose design solve or whose chunk of flights on `devices` devices needs more memory.

    From the settings alone (`validation.check_memory`, limit in GB; None:
    its default), so a caller checks before it builds anything.

    Raises:
        ValueError: naming the estimate and the limit.
    """
    check_solve_memory(config.steps, dtype, memory_limit_gb, what="the sweep's design: ")
    runs = -(-min(config.chunk_size, config.num_runs) // devices) * devices
    solves = devices * config.redesign_batch_size if config.mode == "redesign" else 0
    flights = 2.0 * runs * (config.steps + 1) * (NUM_STATES + 6) * np.dtype(dtype).itemsize  # as `simulate`'s
    what = f"a chunk of {runs} runs of {config.steps} steps"
    if solves:
        what += f", {solves} solves at once"
    check_memory(what, flights + solves * solve_memory_bytes(config.steps, dtype), memory_limit_gb)
