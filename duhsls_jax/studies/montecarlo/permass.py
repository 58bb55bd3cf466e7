"""The per-mass designs of a sweep: one iLQR design per payload mass, solved in mass order by continuation.

Each design solves the sweep's problem from the scenario's nominal start
(Table 4 for "hover") with its payload mass in the design model. The masses
are taken in increasing order; the lightest is solved from the sweep's
`design_init` guess (default the LQR guess), each next one from the previous
(converged) design's law (`continuation_guess`). A mass above the hover
limit of the thrust limit (`params.max_payload`, 526.5 kg for Table 3) is not
solved: its record says INFEASIBLE at once, with the reason, and its runs fly
the nearest feasible design (`design_index`: the heaviest feasible one).

The designs travel as a `MassDesigns` pytree (the feasible designs stacked),
which the sharded batch indexes per run (`select_design`).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...control import ilqr
from ...model.dynamics import hover_control
from ...model.params import Params, max_payload
from ..progress import ProgressCallback, notify
from .config import SweepConfig, run_problem, solver_config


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


_COMPILED: dict = {}


def _compiled(problem, solver, method):
    """The jitted first guess and solve for these shapes, compiled once per process (seconds spent)."""
    key = (solver, method, str(jax.tree.map(lambda x: (np.shape(x), str(jnp.result_type(x))), problem)))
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


def solve_designs(config: SweepConfig, dtype=None,
                  progress: ProgressCallback | None = None) -> tuple[MassDesigns, list[dict], float]:
    """Solve the sweep's per-mass designs in mass order by continuation.

    Args:
        config: the sweep (its masses, scenario, horizon, solver settings,
            `design_init` for the first design).
        dtype: float dtype of the problems; default JAX's default float.
        progress: called with a `ProgressEvent` per design.

    Returns:
        (designs, records, compile_s): the feasible designs stacked
        (`MassDesigns`), one record per distinct mass in increasing order
        ({payload_mass_kg, design_mass_kg (the design its runs fly), status,
        status_code, status_message, reason (None unless infeasible),
        iterations, cost (None when not solved), solve_s (s, compile apart),
        warm_started}) and the seconds spent compiling.

    Only a converged design seeds the next one: after a design that did not
    converge, the next starts from `design_init` again, so one bad solve
    does not propagate along the chain.

    Raises:
        ValueError: no mass is feasible (nothing to fly), or a problem the
            solver refuses (`ilqr.validate_problem`).
    """
    solver = solver_config(config)
    masses = sorted(set(config.masses))
    feasible = [m for m in masses if infeasibility(config.params.replace(m3=m)) is None]
    if not feasible:
        raise ValueError(f"every payload mass {masses} kg is above the hover limit of "
                         f"{float(max_payload(config.params)):.1f} kg: there is no design to fly")
    solutions, records, previous, compile_s = [], [], None, 0.0
    for i, mass in enumerate(masses):
        params = config.params.replace(m3=mass)
        reason = infeasibility(params)
        if reason is not None:
            records.append(_record(mass, feasible[-1], ilqr.SolverStatus.INFEASIBLE, reason=reason))
            notify(progress, "montecarlo", i + 1, len(masses), "design",
                   f"{mass:g} kg: infeasible, not solved")
            continue
        problem = run_problem(config, params, dtype=dtype)
        (first_guess, solve), seconds = _compiled(problem, solver, config.design_init)
        compile_s += seconds
        start = time.perf_counter()
        warm = previous is not None and previous[1].solver_status == ilqr.SolverStatus.CONVERGED
        guess = continuation_guess(previous[1], previous[0], params) if warm else first_guess(problem)
        ilqr.validate_problem(problem, guess)
        solution = jax.block_until_ready(solve(problem, guess))
        solve_s = time.perf_counter() - start
        status = solution.solver_status
        records.append(_record(mass, mass, status, int(solution.iterations), float(solution.cost), solve_s,
                               warm))
        solutions.append(solution)
        previous = params, solution
        notify(progress, "montecarlo", i + 1, len(masses), "design",
               f"{mass:g} kg: {status.label} after {int(solution.iterations)} iterations in {solve_s:.2f} s"
               + (" (warm start)" if warm else ""))
    stacked = jax.tree.map(lambda *fields: jnp.stack(fields), *solutions)
    return MassDesigns(jnp.asarray(feasible, stacked.cost.dtype), stacked), records, compile_s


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
