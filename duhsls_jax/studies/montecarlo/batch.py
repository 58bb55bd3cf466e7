"""The batched, sharded evaluation of a sweep's runs: per-run metrics of (initial state, payload mass) pairs.

One code path runs on any set of devices: the batch axis is sharded over a
1-D `Mesh` ("batch") of all devices (`jax.devices()`, every host's under
`jax.distributed`), each batch padded to a multiple of the device count (the
padding repeats the batch's last run and is dropped), the runs dealt
round-robin (`device_order`). Each device runs its share with
`jax.shard_map`, its iLQR loops included, and keeps its results: the program
has no collective; the host gathers them (`_to_host`). Runs are vmapped
(robust and per-mass modes) or mapped one after another (redesign mode),
hence independent: a run that diverges yields NaN in its own
metrics only; it is counted (`diverged`), never dropped.

In redesign mode each run solves its own problem (`redesign`), by default
from its mass's per-mass design; a run whose payload is above the hover
limit is not solved: it flies the nearest feasible design and records
INFEASIBLE with 0 iterations.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ...control import ilqr
from ...model.geometry import POSITION
from ...model.params import max_payload
from ...model.simulation import simulate_unchecked
from ...model.uncertainty import PlantUncertainty, Spread, Turbulence, run_key, sample_plant
from .config import SweepConfig, design_controllers, design_nominal, run_problem
from .controllers import CONTROLLERS
from .permass import MassDesigns, continuation_guess, design_index, select_design, solve_designs
from .tables import FlownRun, RunMetrics, run_metrics


def window_steps(config: SweepConfig) -> int:
    """Samples in the stability rule's last window (at least 1, at most the horizon)."""
    return max(1, min(config.steps, int(round(config.marginal_window_s / config.ts))))


def redesign(config: SweepConfig, solver: ilqr.ILQRConfig, problem: ilqr.ILQRProblem,
             designs: MassDesigns) -> ilqr.ILQRSolution:
    """A redesign run's law: its own problem solved, or the nearest design where the payload cannot hover.

    The solve starts from `config.redesign_init`: "design", the law of the
    design nearest the run's payload (its own mass's in a sweep: that
    design's controls, states and gains, `ilqr.InitialGuess`, with the
    thrusts shifted by the hover change when the masses differ,
    `permass.continuation_guess`), rolled out from the run's own initial
    state; "lqr" or "hover", a cold start (`ilqr.initial_guess`).

    A payload above the hover limit (`max_payload`) is not solved (a
    `lax.cond`): the run flies the nearest feasible design, with status
    INFEASIBLE and 0 iterations. Where runs are vmapped together
    (`redesign_batch_size` > 1) the cond computes both branches; the solve of
    such a run then starts from a NaN state, so its loop ends before its
    first iteration and its result is discarded.
    """
    index = design_index(designs.masses, problem.params.m3)
    flown = jax.tree.map(lambda field: field[index], designs.solutions)
    feasible = problem.params.m3 <= max_payload(problem.params)

    def solve(_):
        start = jnp.where(feasible, problem.initial_state, jnp.nan)
        own = problem._replace(initial_state=start)
        if config.redesign_init == "design":
            designed = problem.params.replace(m3=designs.masses[index])
            guess = continuation_guess(flown, designed, problem.params)
        else:
            guess = ilqr.initial_guess(own, config.redesign_init, solver)
        solution = ilqr.solve_unchecked(own, guess, solver)
        return jax.tree.map(lambda a, b: a.astype(b.dtype), solution, flown)

    def not_solved(_):
        return flown._replace(status=jnp.full_like(flown.status, ilqr.SolverStatus.INFEASIBLE),
                              iterations=jnp.zeros_like(flown.iterations),
                              rollouts=jnp.zeros_like(flown.rollouts))

    return jax.lax.cond(feasible, solve, not_solved, None)


class Drawn(NamedTuple):
    """What a sweep's uncertainty draws, decided on the host from its values (it shapes the trace)."""

    anything: bool  # False: the `none` model, each run flies its exact plant
    wind: bool  # a mean wind or turbulence
    noise: bool  # sensor noise
    lag: bool  # a thrust lag


def drawn(uncertainty: PlantUncertainty) -> Drawn:
    """`Drawn` of a concrete `PlantUncertainty`."""
    noise = bool(np.any(np.asarray(uncertainty.sensor_noise, dtype=float) != 0.0))
    lag = float(uncertainty.thrust_lag) != 0.0
    anything = bool(uncertainty.parameters) or uncertainty.has_wind or noise or lag or uncertainty.delay != 0
    return Drawn(anything, uncertainty.has_wind, noise, lag)


def run_batch(config: SweepConfig, solver: ilqr.ILQRConfig, design, laws, initial_state, payload_mass, run,
              base_params, uncertainty, window, seed) -> RunMetrics:
    """Metrics (`tables.METRICS`) of a batch of runs, each flown by every controller: (B, controllers, ...).

    Mapped over initial_state (B, 14), payload_mass (B,) and run (B,), each
    run's index among the runs of its mass (its draw's `run_key`).

    `solver`: the redesign solves' settings (`SweepConfig.solver` with
    `config.redesign_tolerance`).
    `design`: the robust mode's `ILQRSolution`, the per-mass and redesign
    modes' `permass.MassDesigns` (per-mass: each run flies the design of its
    mass, `permass.select_design`; redesign: its warm start, and the law of
    a run that cannot hover, `redesign`).
    `laws`: each of `config.controllers`' law data (`config.design_controllers`).
    `uncertainty`: the leaves of `config.uncertainty` (traced: a new spread
    does not recompile; passed as leaves because JAX's placeholders for a
    lowering would fail its checks), drawn per run with `run_key(seed, mass, run)`
    (`sample_plant`) unless it draws nothing (`drawn`): then each run flies
    its exact plant, as a sweep without uncertainty does. Every controller
    flies the same draw.

    Robust and per-mass modes vmap the runs; redesign mode maps them one
    after another, or vmapped `config.redesign_batch_size` at a time
    (`SweepConfig`).

    `window` (traced, so a new threshold does not recompile) is `window_steps(config)`; `seed` is
    `config.seed` (traced).
    """
    what = drawn(config.uncertainty)
    uncertainty = jax.tree.unflatten(jax.tree.structure(config.uncertainty), uncertainty)
    if not what.wind:  # no wind table to draw and interpolate
        uncertainty = dataclasses.replace(uncertainty, mean_wind=Spread(), turbulence=Turbulence())

    def one(x0, m3, j):
        p = base_params.replace(m3=m3)
        problem = run_problem(config, p, x0, x0.dtype)
        if config.mode == "robust":
            solution = design
        elif config.mode == "per-mass":
            solution = select_design(design, m3)
        else:
            solution = redesign(config, solver, problem, design)
        plant, flight = p, dict(wind=None)
        if what.anything:
            draw = sample_plant(uncertainty, run_key(seed, m3, j), p, steps=config.steps, dt=config.ts)
            plant = draw.params
            flight = dict(wind=draw.wind, noise=draw.noise if what.noise else None,
                          thrust_lag=draw.thrust_lag if what.lag else None, delay=uncertainty.delay)
        flown, command = [], problem.reference[-1, POSITION]
        for name, law in zip(config.controllers, laws):
            policy = CONTROLLERS[name].policy(law, solution)
            run = simulate_unchecked(policy, x0, plant, steps=config.steps, dt=config.ts, substeps=1,
                                     method=config.integrator, tensions=True, **flight)
            flown.append(run_metrics(FlownRun(run.states, run.controls, plant, command, window, solution,
                                              flight["wind"], config.ts, run.tensions,
                                              run.controller_outputs)))
        return jax.tree.map(lambda *values: jnp.stack(values), *flown)

    if config.mode != "redesign":
        return jax.vmap(one)(initial_state, payload_mass, run)
    # Batch size 1: a plain scan, so `redesign`'s cond really skips the infeasible runs' solves.
    size = config.redesign_batch_size
    return jax.lax.map(lambda args: one(*args), (initial_state, payload_mass, run),
                       batch_size=size if size > 1 else None)


COMPILED_BATCHES: dict = {}


def _global(array, sharding):
    """A global array from a host array that every process holds in full (works across hosts)."""
    array = np.asarray(array)
    return jax.make_array_from_callback(array.shape, sharding, lambda index: array[index])


def _compiled_batch(config, mesh, args):
    """The jitted, sharded `run_batch` for these shapes, compiled once per process (seconds spent)."""
    devices = tuple(d.id for d in mesh.devices.flat)
    shapes = [(x.shape, str(x.dtype)) for x in jax.tree.leaves(args)]
    # The fields `run_batch` reads; the others leave the compiled code alone.
    traced = ("mode", "scenario", "duration", "ts", "integrator", "redesign_init", "redesign_batch_size",
              "max_iterations", "tolerance", "redesign_tolerance", "gauss_newton", "controllers")
    # The uncertainty's structure (which parameters, each distribution, the delay) and what it draws shape
    # the trace; its numbers are arguments.
    key = (tuple(getattr(config, name) for name in traced), drawn(config.uncertainty),
           str(jax.tree.structure(config.uncertainty)), devices, str(jax.tree.structure(args)), str(shapes))
    if key in COMPILED_BATCHES:
        return COMPILED_BATCHES[key], 0.0
    start = time.perf_counter()
    batch, replicated = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    # shard_map: every device runs its own runs' loops (a redesign's iLQR
    # while loop included) and keeps its results: no collective at all. An
    # all-gather in the program made the devices that finish first wait for
    # the others inside XLA, and XLA's CPU runtime aborts the process after
    # 40 s of such waiting (`_to_host`).
    solver = config.solver(list(mesh.devices.flat), tolerance=config.redesign_tolerance)
    # The arguments of `run_batch` after `solver`: which are split over the devices (the runs').
    split = (False, False, True, True, True, False, False, False, False)
    specs = tuple(PartitionSpec("batch") if s else PartitionSpec() for s in split)
    per_device = jax.shard_map(lambda *a: run_batch(config, solver, *a), mesh=mesh, check_vma=False,
                               in_specs=specs,
                               out_specs=PartitionSpec("batch"))
    fn = jax.jit(per_device, out_shardings=batch,
                 in_shardings=tuple(batch if s else replicated for s in split))
    COMPILED_BATCHES[key] = fn.lower(*args).compile()
    return COMPILED_BATCHES[key], time.perf_counter() - start


def device_order(padded: int, devices: int) -> np.ndarray:
    """The run at each position of a sharded batch (padded,): device d gets runs d, d + devices, ...

    The runs of a sweep come in mass order, and solves near the thrust limit
    take many more iterations: in contiguous blocks one device got all of a
    chunk's heaviest runs (in the last chunk of the 700-run redesign sweep,
    500-540 kg, one device finished more than 40 s before the other). Dealt
    round-robin, every device gets a share of every mass.
    """
    return np.arange(padded).reshape(-1, devices).T.ravel()


def _to_host(array) -> np.ndarray:
    """A sharded result as one NumPy array, gathered on the host (every process's shards, multi-host).

    Each shard is copied as its device finishes, so no device waits for
    another inside XLA. Across processes (`jax.distributed`) the gather is a
    collective that runs once every local device is done; how long it may
    wait for the other processes is the distributed runtime's setting (not
    exercised on this one-host project's machines).
    """
    if array.is_fully_addressable:
        return np.asarray(array)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(jax.block_until_ready(array), tiled=True))


def runs_within_mass(payload_mass) -> np.ndarray:
    """Each run's index among the runs of its mass before it (num,): j of run j of its mass, as drawn."""
    payload_mass = np.asarray(payload_mass)
    return np.array([int(np.sum(payload_mass[:i] == m)) for i, m in enumerate(payload_mass)], dtype=int)


def _in_dtype(x, dtype):
    x = np.asarray(x)
    return x.astype(dtype) if x.dtype.kind == "f" else x


def evaluate_chunk(config, initial_state, payload_mass, design, mesh, padded, run=None, laws=None):
    """Per-row metrics of these runs on `mesh`, padded to `padded` runs: (values, compile_s, run_s).

    A row is a (run, controller) pair, run-major: row r * C + c is run r
    flown by `config.controllers[c]`. `run` (num,): each run's index within
    its mass (default `runs_within_mass`); `laws` default
    `config.design_controllers`.
    """
    n = payload_mass.shape[0]
    dtype = initial_state.dtype
    run = runs_within_mass(payload_mass) if run is None else np.asarray(run)
    laws = design_controllers(config, dtype) if laws is None else laws
    order = device_order(padded, mesh.devices.size)
    take = np.concatenate([np.arange(n), np.full(padded - n, n - 1)])[order]
    back = np.argsort(order)  # position of each padded run in the batch
    batch, replicated = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())

    def everywhere(tree):
        return jax.tree.map(lambda x: _global(_in_dtype(x, dtype), replicated), tree)

    args = (jax.tree.map(lambda x: _global(x, replicated), design), everywhere(laws),
            *(_global(x[take], batch) for x in (initial_state, payload_mass, run)),
            everywhere(config.params), everywhere(jax.tree.leaves(config.uncertainty)),
            everywhere(np.asarray(window_steps(config))), everywhere(np.asarray(config.seed)))
    compiled, compile_s = _compiled_batch(config, mesh, args)
    start = time.perf_counter()
    values = {}
    for k, v in compiled(*args)._asdict().items():
        v = _to_host(v)[back][:n]
        values[k] = v.reshape((n * v.shape[1],) + v.shape[2:])
    return values, compile_s, time.perf_counter() - start


def evaluate_runs(config: SweepConfig, initial_state, payload_mass, *, design=None, devices=None,
                  run=None) -> dict:
    """Per-row metrics (`RunMetrics` fields, NumPy) of arbitrary runs, batched and sharded like `run_sweep`.

    Args:
        config: the sweep settings (mode, horizon, solver, stability window, uncertainty, controllers).
        initial_state: (B, 14) initial states.
        payload_mass: (B,) plant payload masses, kg.
        design: the robust mode's `ILQRSolution` (default `design_nominal(config)`) or the per-mass
            and redesign modes' `permass.MassDesigns` (default `permass.solve_designs(config)`'s).
        devices: devices of the mesh; default every device.
        run: (B,) each run's index within its mass, which picks its plant draw (default
            `runs_within_mass`).

    Returns:
        {metric: (B * C, ...)}: row r * C + c is run r flown by `config.controllers[c]`.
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
    if config.mode in ("per-mass", "redesign") and design is None:
        design = solve_designs(config, initial_state.dtype)[0]
    devices = list(jax.devices() if devices is None else devices)
    padded = -(-payload_mass.shape[0] // len(devices)) * len(devices)
    mesh = Mesh(np.array(devices), ("batch",))
    return evaluate_chunk(config, initial_state, payload_mass, design, mesh, padded, run)[0]

