"""The laws a Monte Carlo sweep can fly, by name: each designed once per sweep, each flying every run's plant.

A `Controller` is an entry of `CONTROLLERS`: `design` builds its law's
data (a pytree) once, before the runs, from the sweep's problem at the
nominal payload; `policy` turns that data and the run's iLQR design into the
run's `simulate` policy, inside the batch. Every controller of
`SweepConfig.controllers` flies the same draws (plant, wind, noise and
start), so their differences are paired (common random numbers). A new law
is one entry here; the CLI's `--controllers` choices come from this table.

- "ilqr": the law u = u* + K (x - x*) of the run's iLQR design (the mode's:
  the nominal design, its mass's design, or its own solve);
- "lqr": the paper's tracking LQR (Eq. 26-28) on the model linearised at
  hover, designed for the nominal payload, as `duhsls reproduce` designs it;
- "lmc": the paper's Lyapunov controller (Eq. 31-32) with its default gains
  (`LMCGains()`), its gravity compensation for the nominal payload;
- "mpc": the receding-horizon iLQR (`control.mpc`) on the nominal design
  model with its offset-free estimate, re-planning as it flies each run's
  plant; `mpc_flight.default_config`: `MPCConfig()`'s horizon and re-plan
  interval, cut to the flight's length for flights shorter than the horizon.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from ...control import ilqr, mpc
from ...control.lqr import design_lqr, lqr_policy
from ...control.lyapunov import LMCGains, lmc_policy
from ...model.dynamics import hover_control, hover_state
from ..mpc_flight import default_config


class Controller(NamedTuple):
    """A law of the sweep: designed once (`design`), flown on every run (`policy`)."""

    name: str
    description: str
    design: Callable[[ilqr.ILQRProblem, ilqr.ILQRConfig], Any]  # (nominal problem, solver) -> data
    policy: Callable[[Any, ilqr.ILQRSolution], Any]  # (data, the run's iLQR design) -> simulate policy


def _no_design(problem, solver):
    return ()


def _ilqr_policy(data, solution):
    return ilqr.ilqr_policy(solution)


def _lqr_design(problem, solver):
    dtype = problem.initial_state.dtype
    return design_lqr(solver.step, problem.reference, problem.control_ref, problem.weights, problem.params,
                      hover_state(dtype=dtype), hover_control(problem.params, dtype))


def _lqr_policy(data, solution):
    return lqr_policy(data)


def _lmc_design(problem, solver):
    return LMCGains(), problem.reference, problem.params


def _lmc_policy(data, solution):
    gains, reference, params = data
    return lmc_policy(gains, reference, params)


def _mpc_design(problem, solver):
    return mpc.receding_horizon(problem, default_config("hover", solver, problem.control_ref.shape[0]))


def _mpc_policy(data, solution):
    return data


CONTROLLERS = {
    "ilqr": Controller("ilqr", "the run's iLQR design's law u* + K (x - x*)", _no_design, _ilqr_policy),
    "lqr": Controller("lqr", "tracking LQR at the nominal payload's hover (Eq. 26-28)", _lqr_design,
                      _lqr_policy),
    "lmc": Controller("lmc", "Lyapunov controller, default gains, nominal payload (Eq. 31-32)", _lmc_design,
                      _lmc_policy),
    "mpc": Controller("mpc", "receding-horizon iLQR, offset-free estimate, nominal design model", _mpc_design,
                      _mpc_policy),
}


def check_controllers(names, what: str | None = None) -> tuple[str, ...]:
    """`names` as a tuple, refused when empty, unknown or repeated (ValueError naming `what`, default
    "controllers [names]")."""
    names = tuple(names)
    what = f"controllers {list(names)}" if what is None else what
    unknown = [name for name in names if name not in CONTROLLERS]
    if not names or unknown:
        raise ValueError(f"{what}: use one or more of {list(CONTROLLERS)}"
                         + (f" ({unknown} unknown)" if unknown else ""))
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ValueError(f"{what}: {repeated} given more than once")
    return names


def design_laws(names, problem: ilqr.ILQRProblem, solver: ilqr.ILQRConfig) -> tuple:
    """Each named controller's law data (`Controller.design`), designed on `problem` (the nominal one)."""
    return tuple(CONTROLLERS[name].design(problem, solver) for name in names)
