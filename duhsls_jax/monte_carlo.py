"""The Monte Carlo payload-mass sweep of Section 4.1 (Table 6, Figure 12), batched and sharded.

A sweep is data (`SweepConfig`): payload masses, runs per mass, the
distribution of the initial disturbances, the horizon, the mode and the
stability rule. Run j of mass m starts from the scenario's initial state
(Table 4 for "hover") plus independent uniform offsets drawn from a NumPy
generator seeded with (seed, m in g, j), so a run's disturbance depends on
nothing else (not on the mass grid, the chunking or the device count).

Modes:
- "robust" (default, the paper's robustness test): one iLQR design for the
  nominal payload (300 kg) from the nominal initial state; every run drives a
  plant with its own payload mass and initial disturbance with that design's
  feedback law u = u* + K (x - x*).
- "redesign": every run re-solves the iLQR for its own mass and initial state,
  then flies its own law.

One code path runs on any set of devices: the batch axis is sharded over a
1-D `Mesh` ("batch") of all devices (`jax.devices()`, every host's under
`jax.distributed`), chunk by chunk, each chunk padded to a multiple of the
device count (the padding repeats the chunk's last run and is dropped).
Runs are vmapped, hence independent: a run that diverges yields NaN in its
own metrics only; it is counted (`diverged`), never dropped.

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

import dataclasses
import hashlib
import io
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import ilqr, metrics, scenarios
from ._checks import check_count
from .params import DEG, Params
from .simulation import _simulate
from .sweep_report import json_safe, run_masses, summarise, table6_markdown, write_outputs

MODES = ("robust", "redesign")
PAPER_MASSES = tuple(float(m) for m in range(200, 541, 10))  # 35 conditions, kg
_ANGLES = slice(2, 7)  # eps, theta1, theta2, eta1, eta2 in the state
_THETA1 = 3


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A Monte Carlo sweep as data. Units: kg, m, deg, s.

    Disturbances (the paper gives no distribution): independent uniform
    offsets on the scenario's initial state, +-`position_disturbance_m` on
    x_s, y_s, +-`angle_disturbance_deg` on eps, theta1, theta2, eta1, eta2,
    +-`velocity_disturbance_m_s` on the load velocity and
    +-`angular_rate_disturbance_deg_s` on the five angle rates.

    Stability rule, per run (thresholds are fields; the verdict is about
    stability, the error statistics report accuracy):
    - unstable: a non-finite state (`diverged`), or |eps|, |theta_i| or
      |eta_i| above `unstable_angle_deg` (90: tumbled) at any time, or a
      terminal position error above `unstable_position_error_m` (20 m: the
      load is lost; the Table 4 start is 11.2 m from the command);
    - marginally stable: not unstable, and a thrust at P_max for more than
      `marginal_saturation_fraction` (5 %) of the samples of the last
      `marginal_window_s` (10 s), or an angle above `marginal_angle_deg`
      (60) at some time, or a terminal position error above
      `marginal_position_error_m` (default inf: off; set e.g. 1 m to count a
      steady offset as marginal);
    - stable otherwise.
    A mass's verdict is its worst run's.

    Attributes (others): `mode` "robust" or "redesign"; `nominal_mass` the
    robust design's payload; `design_init` the robust design's initial guess
    ("lqr", "hover", "zero"); `redesign_init` the per-run guess ("lqr", the
    paper's strategy, or "hover": cheaper, but from Table 4 the constant
    hover thrust tumbles within 4 s and some solves then stall);
    `max_iterations`, `tolerance` the iLQR's; `chunk_size` runs per chunk
    (one compiled batch, one file); `redesign_batch_size` the redesign
    solves vmapped together on each device (`lax.map` with that batch size:
    1, the default, solves one after another, fastest on CPU, where a
    vmapped batch of solves runs every member to the slowest one's
    iterations and measured 1.58 solves/s at batch 700 against 2.42 one by
    one; raise it on a GPU); `params` the plant apart from m3.
    """

    masses: tuple[float, ...] = PAPER_MASSES
    runs_per_mass: int = 20
    seed: int = 0
    scenario: str = "hover"
    duration: float = scenarios.DEFAULT_DURATION
    ts: float = scenarios.DEFAULT_TS
    integrator: str = "rk4"
    mode: str = "robust"
    nominal_mass: float = 300.0
    design_init: str = "lqr"
    redesign_init: str = "lqr"
    redesign_batch_size: int = 1
    max_iterations: int = 100
    tolerance: float = 1e-6
    gauss_newton: bool = False  # designs by the paper's Gauss-Newton iLQR and Step 5 stop (see ILQRConfig)
    chunk_size: int = 100
    position_disturbance_m: float = 0.5
    angle_disturbance_deg: float = 2.0
    velocity_disturbance_m_s: float = 0.0
    angular_rate_disturbance_deg_s: float = 0.0
    unstable_position_error_m: float = 20.0
    unstable_angle_deg: float = 90.0
    marginal_angle_deg: float = 60.0
    marginal_position_error_m: float = math.inf
    marginal_window_s: float = 10.0
    marginal_saturation_fraction: float = 0.05
    params: Params = Params()

    def __post_init__(self):
        object.__setattr__(self, "masses", tuple(float(m) for m in self.masses))
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} is unknown: use one of {MODES}")
        if self.scenario not in scenarios.SCENARIOS:
            raise ValueError(f"scenario {self.scenario!r} is unknown: use one of {scenarios.SCENARIOS}")
        if self.redesign_init not in ("hover", "lqr"):
            raise ValueError(f"redesign_init {self.redesign_init!r} is unknown: use 'hover' or 'lqr'")
        if not self.masses or any(not m > 0 for m in self.masses):
            raise ValueError(f"masses = {self.masses!r} must be a non-empty list of positive kg")
        for name in ("runs_per_mass", "chunk_size", "max_iterations", "redesign_batch_size"):
            check_count(name, getattr(self, name))
        if not self.ts > 0 or self.steps < 1:
            raise ValueError(f"duration = {self.duration} s and ts = {self.ts} s give no whole step")
        for name in ("unstable_position_error_m", "unstable_angle_deg", "marginal_angle_deg",
                     "marginal_position_error_m", "marginal_window_s", "nominal_mass"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)!r} must be > 0")
        for name in ("position_disturbance_m", "angle_disturbance_deg", "velocity_disturbance_m_s",
                     "angular_rate_disturbance_deg_s", "marginal_saturation_fraction"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} = {getattr(self, name)!r} must be >= 0")

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.ts))

    @property
    def num_runs(self) -> int:
        return len(self.masses) * self.runs_per_mass

    def to_dict(self) -> dict:
        return dataclasses.asdict(self) | {"masses": list(self.masses), "steps": self.steps}


def disturbance_half_widths(config: SweepConfig) -> np.ndarray:
    """Half-widths (14,) of the uniform initial-state offsets, SI units (m, rad, m/s, rad/s)."""
    p, a = config.position_disturbance_m, config.angle_disturbance_deg * DEG
    v, w = config.velocity_disturbance_m_s, config.angular_rate_disturbance_deg_s * DEG
    return np.array([p, p, a, a, a, a, a, v, v, w, w, w, w, w])


def initial_states(config: SweepConfig) -> np.ndarray:
    """Initial state of every run (num_runs, 14): the scenario's plus a uniform offset."""
    nominal = np.asarray(_problem(config, config.params).initial_state, dtype=float)
    widths = disturbance_half_widths(config)
    rows = []
    for i, mass in enumerate(run_masses(config)):
        rng = np.random.default_rng([config.seed, int(round(mass * 1000)), i % config.runs_per_mass])
        rows.append(nominal + widths * rng.uniform(-1.0, 1.0, nominal.size))
    return np.stack(rows)


def _problem(config: SweepConfig, params: Params, initial_state=None, dtype=None):
    return scenarios.scenario_problem(config.scenario, duration=config.duration, ts=config.ts, params=params,
                                      initial_state=initial_state, dtype=dtype)


def _solver_config(config: SweepConfig, devices=()) -> ilqr.ILQRConfig:
    """The iLQR settings of the sweep's designs; `devices`: the mesh a redesign solve runs on, one per device.

    On several CPU devices each solve has one core, where 256-step chunks
    linearise fastest (`ILQRConfig.linearize_chunk`; measured, session 9:
    four redesign runs at N = 5000 on two devices took 3.6-4.2 s with 256
    against 4.0-4.7 s with the default 1024).
    """
    one_core_each = len(devices) > 1 and all(d.platform == "cpu" for d in devices)
    return ilqr.ILQRConfig(ts=config.ts, integrator=config.integrator, max_iterations=config.max_iterations,
                           tolerance=config.tolerance, control_curvature=not config.gauss_newton,
                           stationarity_check=not config.gauss_newton,
                           linearize_chunk=256 if one_core_each else ilqr.ILQRConfig.linearize_chunk)


def design_nominal(config: SweepConfig, dtype=None) -> ilqr.ILQRSolution:
    """The robust mode's single iLQR design: nominal payload, nominal initial state."""
    problem = _problem(config, config.params.replace(m3=config.nominal_mass), dtype=dtype)
    solver = _solver_config(config)
    return ilqr.solve(problem, ilqr.initial_guess(problem, config.design_init, solver), solver)


class RunMetrics(NamedTuple):
    """Per-run results (leading axis: runs), computed inside the batch."""

    position_error_m: jnp.ndarray  # e_p = |(x_s, y_s)_N - command| (Eq. 36), m
    theta1_error_deg: jnp.ndarray  # |theta1_N|, deg
    max_thrust_N: jnp.ndarray  # (.., 2) largest applied P1, P2, N
    max_angle_deg: jnp.ndarray  # largest |eps|, |theta_i|, |eta_i| over the run, deg
    saturation_fraction: jnp.ndarray  # share of the last window's samples with a thrust at P_max
    saturated: jnp.ndarray  # bool: a thrust at P_min or P_max at some sample
    diverged: jnp.ndarray  # bool: a non-finite state
    converged: jnp.ndarray  # bool: the iLQR behind the run's law converged
    solver_status: jnp.ndarray  # ilqr status code of that design
    solver_iterations: jnp.ndarray  # its accepted iterations


def _run_metrics(run, params, command_xy, window, solution) -> RunMetrics:
    thrusts = run.controls[:, :2]
    at_max = jnp.any(thrusts >= params.thrust_max, axis=1)
    in_window = jnp.arange(thrusts.shape[0]) >= thrusts.shape[0] - window
    late_at_max = (at_max & in_window).astype(thrusts.dtype)
    at_limit = at_max | jnp.any(thrusts <= params.thrust_min, axis=1)
    return RunMetrics(
        position_error_m=metrics.terminal_position_error(run.states, command_xy),
        theta1_error_deg=jnp.degrees(metrics.terminal_angle_error(run.states, _THETA1)),
        max_thrust_N=jnp.max(thrusts, axis=0),
        max_angle_deg=jnp.degrees(jnp.max(jnp.abs(run.states[:, _ANGLES]))),
        saturation_fraction=jnp.sum(late_at_max) / jnp.asarray(window, thrusts.dtype),
        saturated=jnp.any(at_limit),
        diverged=~jnp.all(jnp.isfinite(run.states)),
        converged=solution.status == ilqr.CONVERGED,
        solver_status=solution.status,
        solver_iterations=solution.iterations,
    )


def window_steps(config: SweepConfig) -> int:
    """Samples in the stability rule's last window (at least 1, at most the horizon)."""
    return max(1, min(config.steps, int(round(config.marginal_window_s / config.ts))))


def _batch(config: SweepConfig, solver: ilqr.ILQRConfig, design, initial_state, payload_mass, base_params,
           window):
    """Metrics of a batch of runs: mapped over initial_state (B, 14) and payload_mass (B,).

    `solver`: the redesign solves' settings (`_solver_config`).

    Robust mode vmaps the runs; redesign mode maps them in batches of
    `config.redesign_batch_size` (`SweepConfig`).

    `window` (traced, so a new threshold does not recompile) is `window_steps(config)`.
    """
    def one(x0, m3):
        p = base_params.replace(m3=m3)
        problem = _problem(config, p, x0, x0.dtype)
        if config.mode == "robust":
            solution = design
        else:
            solution = ilqr._solve(problem, ilqr.initial_guess(problem, config.redesign_init, solver), solver)
        run = _simulate(ilqr.ilqr_policy(solution), x0, p, steps=config.steps, dt=config.ts, wind=None,
                        substeps=1, method=config.integrator)
        return _run_metrics(run, p, problem.reference[-1, :2], window, solution)

    if config.mode == "robust":
        return jax.vmap(one)(initial_state, payload_mass)
    return jax.lax.map(lambda run: one(*run), (initial_state, payload_mass),
                       batch_size=config.redesign_batch_size)


_COMPILED: dict = {}


def _global(array, sharding):
    """A global array from a host array that every process holds in full (works across hosts)."""
    array = np.asarray(array)
    return jax.make_array_from_callback(array.shape, sharding, lambda index: array[index])


def _compiled_batch(config, mesh, args):
    """The jitted, sharded `_batch` for these shapes, compiled once per process (seconds spent)."""
    devices = tuple(d.id for d in mesh.devices.flat)
    shapes = jax.tree.map(lambda x: (x.shape, str(x.dtype)), args)
    # The fields `_batch` reads; the others leave the compiled code alone.
    traced = ("mode", "scenario", "duration", "ts", "integrator", "redesign_init", "redesign_batch_size",
              "max_iterations", "tolerance")
    key = (tuple(getattr(config, name) for name in traced), devices, str(shapes))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    start = time.perf_counter()
    batch, replicated = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    # shard_map: every device runs its own runs' loops (a redesign's iLQR
    # while loop included) with no collective until the final gather.
    solver = _solver_config(config, list(mesh.devices.flat))
    per_device = jax.shard_map(lambda *a: _batch(config, solver, *a), mesh=mesh, check_vma=False,
                               in_specs=(PartitionSpec(), PartitionSpec("batch"), PartitionSpec("batch"),
                                         PartitionSpec(), PartitionSpec()),
                               out_specs=PartitionSpec("batch"))
    fn = jax.jit(per_device, out_shardings=replicated,
                 in_shardings=(replicated, batch, batch, replicated, replicated))
    _COMPILED[key] = fn.lower(*args).compile()
    return _COMPILED[key], time.perf_counter() - start


def _evaluate(config, initial_state, payload_mass, design, mesh, padded):
    """Per-run metrics of these runs on `mesh`, padded to `padded` runs: (values, compile_s, run_s)."""
    n = payload_mass.shape[0]
    take = np.concatenate([np.arange(n), np.full(padded - n, n - 1)])
    dtype = initial_state.dtype
    batch, replicated = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    args = (jax.tree.map(lambda x: _global(x, replicated), design),
            _global(initial_state[take], batch), _global(payload_mass[take], batch),
            jax.tree.map(lambda x: _global(np.asarray(x, dtype), replicated), config.params),
            _global(np.asarray(window_steps(config)), replicated))
    compiled, compile_s = _compiled_batch(config, mesh, args)
    start = time.perf_counter()
    values = {k: np.asarray(v)[:n] for k, v in compiled(*args)._asdict().items()}
    return values, compile_s, time.perf_counter() - start


def evaluate_runs(config: SweepConfig, initial_state, payload_mass, *, design=None, devices=None) -> dict:
    """Per-run metrics (`RunMetrics` fields, NumPy) of arbitrary runs, batched and sharded like `run_sweep`.

    Args:
        config: the sweep settings (mode, horizon, solver, stability window).
        initial_state: (B, 14) initial states.
        payload_mass: (B,) plant payload masses, kg.
        design: the robust mode's `ILQRSolution`; default `design_nominal(config)`.
        devices: devices of the mesh; default every device.
    """
    initial_state = np.asarray(initial_state)
    if not jnp.issubdtype(initial_state.dtype, jnp.floating):
        initial_state = initial_state.astype(jnp.result_type(float))
    payload_mass = np.asarray(payload_mass, initial_state.dtype)
    if np.shape(initial_state)[1:] != (14,) or payload_mass.shape != initial_state.shape[:1]:
        raise ValueError(f"initial_state {initial_state.shape} must be (B, 14) and payload_mass (B,), "
                         f"got {payload_mass.shape}")
    if config.mode == "robust" and design is None:
        design = design_nominal(config, initial_state.dtype)
    devices = list(jax.devices() if devices is None else devices)
    padded = -(-payload_mass.shape[0] // len(devices)) * len(devices)
    mesh = Mesh(np.array(devices), ("batch",))
    return _evaluate(config, initial_state, payload_mass, design, mesh, padded)[0]


_VERDICT_ONLY = ("unstable_position_error_m", "unstable_angle_deg", "marginal_angle_deg",
                 "marginal_position_error_m", "marginal_saturation_fraction")


def settings_hash(config: SweepConfig, dtype) -> str:
    """Hash of everything that shapes the per-run results.

    Left out: the device count (results agree to rounding) and the verdict
    thresholds (verdicts are made from the stored metrics, so changing a
    threshold re-classifies a finished sweep without rerunning it).
    """
    from . import __version__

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
    if progress:
        _say(f"montecarlo: designing the iLQR for {config.nominal_mass:g} kg ({config.steps} steps)")
    start = time.perf_counter()
    solution = jax.block_until_ready(design_nominal(config, dtype))
    elapsed = time.perf_counter() - start
    if writer:
        _save_npz(path, settings_hash=digest, **{k: np.asarray(v) for k, v in solution._asdict().items()})
    return solution, elapsed


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def run_sweep(config: SweepConfig, out_dir, *, progress: bool = True, devices=None, dtype=None,
              after_chunk=None) -> dict:
    """Run (or resume) the sweep, write its files to `out_dir` and return the montecarlo.json content.

    Args:
        config: the sweep.
        out_dir: output directory (created).
        progress: print a line per chunk on stderr.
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
            if progress:
                _say(f"montecarlo: chunk {c + 1}/{n_chunks} runs {indices[0]}-{indices[-1]}: already done")
            continue
        if config.mode == "robust" and design is None:
            design, timing["design"] = _design(config, out, digest, dtype, writer, progress)
        values, compile_s, elapsed = _evaluate(config, states0[indices], masses[indices], design, mesh,
                                               padded)
        timing["compile"] += compile_s
        timing["simulate"] += elapsed
        if writer:
            _save_npz(path, settings_hash=digest, run_index=indices, devices=len(devices), **values)
        results.append(values)
        if progress:
            _say(f"montecarlo: chunk {c + 1}/{n_chunks} runs {indices[0]}-{indices[-1]} "
                 f"({masses[indices[0]]:g}-{masses[indices[-1]]:g} kg) on {len(devices)} device(s): "
                 f"{elapsed:.1f} s, {indices.size / elapsed:.1f} runs/s, "
                 f"{int(values['diverged'].sum())} diverged")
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


def parse_masses(text: str) -> tuple[float, ...]:
    """"200:540:10" (start:stop:step, stop included) or "200,300,510", kg."""
    if ":" in text:
        start, stop, step = (float(v) for v in text.split(":"))
        if not step > 0 or stop < start:
            raise ValueError(f"--masses {text!r}: use start:stop:step with step > 0 and stop >= start")
        count = int(math.floor((stop - start) / step + 1e-9)) + 1
        return tuple(round(start + i * step, 9) for i in range(count))
    return tuple(float(v) for v in text.split(",") if v.strip())


def add_arguments(parser) -> None:
    """Options of `duhsls montecarlo`."""
    d = SweepConfig()
    parser.add_argument("--mode", choices=MODES, default=d.mode,
                        help="robust: one nominal design flies every plant; redesign: re-solve per run")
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
                        help="initial guess of the robust mode's nominal design")
    parser.add_argument("--redesign-init", choices=("hover", "lqr"), default=d.redesign_init,
                        help="initial guess of each run's design in redesign mode")
    parser.add_argument("--redesign-batch-size", type=int, default=d.redesign_batch_size,
                        help="redesign solves vmapped together per device (1: one by one, best on CPU)")
    parser.add_argument("--max-iterations", type=int, default=d.max_iterations)
    parser.add_argument("--gauss-newton", action="store_true",
                        help="designs by the paper's Gauss-Newton iLQR and Step 5 stop (see ILQRConfig)")
    parser.add_argument("--out", required=True)


def run(args) -> int:
    """`duhsls montecarlo`: run or resume the sweep, print Table 6."""
    config = SweepConfig(
        masses=parse_masses(args.masses), runs_per_mass=args.runs_per_mass, seed=args.seed,
        duration=args.duration, ts=args.ts, mode=args.mode, chunk_size=args.chunk_size,
        position_disturbance_m=args.position_disturbance, angle_disturbance_deg=args.angle_disturbance,
        design_init=args.design_init, redesign_init=args.redesign_init,
        redesign_batch_size=args.redesign_batch_size, max_iterations=args.max_iterations,
        gauss_newton=args.gauss_newton,
    )
    report = run_sweep(config, args.out)
    t = report["timing_s"]
    _say(f"montecarlo: {config.num_runs} runs in {t['total']:.1f} s (design {t['design']:.1f}, compile "
         f"{t['compile']:.1f}, simulate {t['simulate']:.1f}) -> {args.out}/montecarlo.json")
    print(table6_markdown(report))
    return 0
