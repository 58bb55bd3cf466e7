"""The per-mass designs of a sweep: one iLQR design per payload mass, solved in mass order by continuation.

Each design solves the sweep's problem from the scenario's nominal start
(Table 4 for "hover") with its payload mass in the design model. One mass,
the seed, is solved from the sweep's `design_init` guess (default the LQR
guess), every other one from its converged neighbour's law
(`continuation_guess`), along continuation chains (`chain_plan`): with
`design_chains` 1 the seed is the lightest mass and one chain climbs from
it; with 2 (the default) the seed is the middle feasible mass and two chains
leave it, one down and one up, solved at the same time on two devices (one
thread each) when the process has two, one after the other otherwise. The
designs do not depend on the device count. A mass above the hover
limit of the thrust limit (`params.max_payload`, 526.5 kg for Table 3) is not
solved: its record says INFEASIBLE at once, with the reason, and its runs fly
the nearest feasible design (`design_index`: the heaviest feasible one).

The designs travel as a `MassDesigns` pytree (the feasible designs stacked),
which the sharded batch indexes per run (`select_design`).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...control import ilqr
from ...model.dynamics import hover_control
from ...model.params import Params, max_payload
from ..progress import ProgressCallback, notify
from .config import SweepConfig, run_problem


class MassDesigns(NamedTuple):
    """The feasible per-mass designs, stacked (a pytree: D designs, masses ascending)."""

    masses: jnp.ndarray  # (D,) the design masses, kg
    solutions: ilqr.ILQRSolution  # every field with a leading axis D


def infeasibility(params: Params) -> str | None:
    """Why a design model with this payload cannot be solved, or None when it can hover.

    A payload above `max_payload(params)` (kg) needs more than P_max to hover
    level: no trajectory can hold the command, so no solve is tried.
    """
    limit = float(max_payload(params))
    if float(params.m3) <= limit:
        return None
    return (f"payload {float(params.m3):g} kg is above the hover limit of {limit:.1f} kg: a level hover "
            f"needs more than P_max = {float(params.thrust_max):g} N from the heavier helicopter")


def design_index(design_masses, payload_mass):
    """Index of the design that flies a payload (kg): the design mass nearest to it.

    An exact match for a designed mass; for a mass above every feasible
    design, the heaviest design. Works on NumPy and (traced) JAX scalars;
    `design_masses` is (D,).
    """
    design_masses = jnp.asarray(design_masses)
    return jnp.argmin(jnp.abs(design_masses - jnp.asarray(payload_mass, design_masses.dtype)[None]))


def select_design(designs: MassDesigns, payload_mass) -> ilqr.ILQRSolution:
    """The design that flies this payload (kg, a traced scalar inside a batch): see `design_index`."""
    index = design_index(designs.masses, payload_mass)
    return jax.tree.map(lambda field: field[index], designs.solutions)


def continuation_guess(previous: ilqr.ILQRSolution, previous_params: Params,
                       params: Params) -> ilqr.InitialGuess:
    """The next mass's initial guess: the previous design's law, its thrusts raised by the hover change.

    The previous solution's controls (N, 4), states (N + 1, 14) and gains
    (N, 4, 14), with the hover thrust difference (m3 - m3_prev) g / 2 (N)
    added to each thrust, so the law's feedforward carries the new weight
    (without it the rolled-out law sinks by the height its gains need to
    make up the missing thrust). The solver rolls the law out from the new
    problem's initial state on the new design model.
    """
    dtype = previous.controls.dtype
    shift = hover_control(params, dtype) - hover_control(previous_params, dtype)
    return ilqr.InitialGuess(previous.controls + shift[None], previous.states, previous.gains)


class ChainPlan(NamedTuple):
    """The order of the per-mass solves: a seed, then chains that each leave the seed one mass at a time."""

    seed: float  # kg, solved from `design_init`
    chains: tuple[tuple[float, ...], ...]  # masses in solve order; each chain's first is the seed's neighbour


def chain_plan(feasible, chains: int = 2) -> ChainPlan:
    """The continuation chains over the feasible masses (ascending, kg).

    chains = 1: seed the lightest, one chain up through the others (the
    order of a plain continuation). chains = 2: seed the middle mass
    (index len // 2), one chain down to the lightest and one up to the
    heaviest; each design is still warm-started from its converged
    neighbour, and the two chains can run at the same time.
    """
    feasible = tuple(float(m) for m in feasible)
    if chains == 1 or len(feasible) < 3:
        return ChainPlan(feasible[0], (feasible[1:],) if len(feasible) > 1 else ())
    mid = len(feasible) // 2
    return ChainPlan(feasible[mid], (feasible[:mid][::-1], feasible[mid + 1:]))


_COMPILED: dict = {}


def _compiled(problem, solver, method, device):
    """The jitted first guess and solve for these shapes on `device`, compiled once per process (seconds).

    Called inside `jax.default_device(device)`: the executables run there.
    """
    key = (solver, method, device.id,
           str(jax.tree.map(lambda x: (np.shape(x), str(jnp.result_type(x))), problem)))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    start = time.perf_counter()
    guess = jax.jit(ilqr.initial_guess, static_argnames=("method", "config")).lower(problem, method, solver)
    guess = guess.compile()
    _COMPILED[key] = guess, ilqr.solve_unchecked.lower(problem, guess.out_info, solver).compile()
    return _COMPILED[key], time.perf_counter() - start


def _record(mass, design_mass, status, iterations=0, cost=None, solve_s=0.0, warm=False, reason=None):
    return {"payload_mass_kg": mass, "design_mass_kg": design_mass, **status.to_dict(), "reason": reason,
            "iterations": iterations, "cost": cost, "solve_s": solve_s, "warm_started": warm}


class _Chain:
    """Solves masses one after another on one device, each from the previous converged design."""

    def __init__(self, config, solver, dtype, device, report, memory_limit_gb=None):
        self.config, self.solver, self.dtype, self.device, self.report = config, solver, dtype, device, report
        self.memory_limit_gb = memory_limit_gb

    def prepare(self, mass) -> float:
        """Compile (or fetch) this device's first guess and solve (the same for every mass): seconds."""
        with jax.default_device(self.device):
            problem = run_problem(self.config, self.config.params.replace(m3=mass), dtype=self.dtype)
            return _compiled(problem, self.solver, self.config.design_init, self.device)[1]

    def run(self, masses, previous=None) -> list:
        """[(mass, record, solution on the host)] in solve order; `previous`: (params, solution) or None."""
        done = []
        with jax.default_device(self.device):
            for mass in masses:
                params = self.config.params.replace(m3=mass)
                problem = run_problem(self.config, params, dtype=self.dtype)
                method = self.config.design_init
                (first_guess, solve), _ = _compiled(problem, self.solver, method, self.device)
                start = time.perf_counter()
                warm = previous is not None and int(previous[1].status) == ilqr.SolverStatus.CONVERGED
                guess = continuation_guess(previous[1], previous[0], params) if warm else first_guess(problem)
                ilqr.validate_problem(problem, guess, memory_limit_gb=self.memory_limit_gb)
                solution = jax.tree.map(np.asarray, jax.block_until_ready(solve(problem, guess)))
                solve_s = time.perf_counter() - start
                status = ilqr.SolverStatus(int(solution.status))
                record = _record(mass, mass, status, int(solution.iterations), float(solution.cost), solve_s,
                                 warm)
                done.append((mass, record, solution))
                previous = params, solution
                self.report(f"{mass:g} kg: {status.label} after {int(solution.iterations)} iterations in "
                            f"{solve_s:.2f} s" + (" (warm start)" if warm else ""))
        return done


def solve_designs(config: SweepConfig, dtype=None, progress: ProgressCallback | None = None,
                  devices=None, memory_limit_gb=None) -> tuple[MassDesigns, list[dict], float]:
    """Solve the sweep's per-mass designs by continuation along `chain_plan(feasible, config.design_chains)`.

    Args:
        config: the sweep (its masses, scenario, horizon, solver settings,
            `design_init` for the seed, `design_chains`).
        dtype: float dtype of the problems; default JAX's default float.
        progress: called with a `ProgressEvent` per design (from the
            chains' threads when they run at the same time).
        devices: the devices the chains run on, one chain per device
            (default this process's `jax.local_devices()`); with one, the
            chains run one after the other. The designs are the same.
        memory_limit_gb: the most memory one design's solve may take, GB
            (`ilqr.solve`'s; None: its default).

    Returns:
        (designs, records, compile_s): the feasible designs stacked
        (`MassDesigns`), one record per distinct mass in increasing order
        ({payload_mass_kg, design_mass_kg (the design its runs fly), status,
        status_code, status_message, reason (None unless infeasible),
        iterations, cost (None when not solved), solve_s (s, compile apart),
        warm_started}) and the seconds spent compiling (each device its
        own executables).

    Only a converged design seeds the next one: after a design that did not
    converge, the next starts from `design_init` again, so one bad solve
    does not propagate along the chain.

    Raises:
        ValueError: no mass is feasible (nothing to fly), or a problem the
            solver refuses (`ilqr.validate_problem`).
    """
    solver = config.solver()
    masses = sorted(set(config.masses))
    feasible = [m for m in masses if infeasibility(config.params.replace(m3=m)) is None]
    if not feasible:
        raise ValueError(f"every payload mass {masses} kg is above the hover limit of "
                         f"{float(max_payload(config.params)):.1f} kg: there is no design to fly")
    devices = list(jax.local_devices() if devices is None else devices)
    count, lock = [0], threading.Lock()

    def report(message):
        with lock:
            count[0] += 1
            notify(progress, "montecarlo", count[0], len(masses), "design", message)

    records = {}
    for mass in masses:
        reason = infeasibility(config.params.replace(m3=mass))
        if reason is not None:
            records[mass] = _record(mass, feasible[-1], ilqr.SolverStatus.INFEASIBLE, reason=reason)
            report(f"{mass:g} kg: infeasible, not solved")
    plan = chain_plan(feasible, config.design_chains)
    workers = [_Chain(config, solver, dtype, device, report, memory_limit_gb)
               for device in devices[:max(1, len(plan.chains))]]
    start = time.perf_counter()
    compiled = _each(lambda worker: worker.prepare(plan.seed), workers)  # each device its own, together
    compile_s = time.perf_counter() - start if any(compiled) else 0.0
    ((seed_mass, seed_record, seed),) = workers[0].run([plan.seed])
    seeded = config.params.replace(m3=seed_mass), seed
    chains = _each(lambda item: workers[item[0] % len(workers)].run(item[1], seeded),
                   list(enumerate(plan.chains)), parallel=len(workers) > 1)
    solved = {seed_mass: (seed_record, seed)}
    solved.update({mass: (record, solution) for chain in chains for mass, record, solution in chain})
    records.update({mass: record for mass, (record, _) in solved.items()})
    stacked = jax.tree.map(lambda *fields: jnp.asarray(np.stack(fields)), *(solved[m][1] for m in feasible))
    return MassDesigns(jnp.asarray(feasible, stacked.cost.dtype), stacked), [records[m] for m in masses], \
        compile_s


def _each(fn, items, parallel=None) -> list:
    """[fn(item) for item in items], in one thread per item when `parallel` (default: more than one item)."""
    if not (len(items) > 1 if parallel is None else parallel):
        return [fn(item) for item in items]
    with ThreadPoolExecutor(len(items)) as pool:
        return list(pool.map(fn, items))


def design_summary(records: list[dict]) -> dict:
    """The designs at a glance: counts by status, the solved ones' iterations, the infeasible masses.

    `records` as returned by `solve_designs`. Iterations: mean, median, max
    and at_cap (solves that stopped at the iteration cap); solve_s: their
    seconds summed.
    """
    solved = [r for r in records if r["status_code"] != ilqr.SolverStatus.INFEASIBLE]
    iterations = np.array([r["iterations"] for r in solved], dtype=float)
    statuses = {}
    for r in records:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {
        "designs": len(records), "solved": len(solved), "statuses": statuses,
        "warm_started": sum(r["warm_started"] for r in solved),
        "infeasible_masses_kg": [r["payload_mass_kg"] for r in records if r not in solved],
        "iterations": {"mean": float(iterations.mean()), "median": float(np.median(iterations)),
                       "max": int(iterations.max()),
                       "at_cap": statuses.get(ilqr.SolverStatus.ITERATION_LIMIT.label, 0)},
        "solve_s": sum(r["solve_s"] for r in records),
    }
