"""The receding-horizon iLQR controller (MPC): a `simulation.Controller` that re-plans as it flies.

Every `replan_interval` samples the controller solves the tracking problem
of the next `horizon` samples from the measured state with a fixed budget
of iLQR iterations (`MPCConfig`). Between re-plans it flies the current
plan's time-varying law u = u_j + K_j (x - x_j), clipped to the control
limits. The open-loop hover is unstable (+0.81 1/s), so a plan's shifted
controls are never replayed: each re-plan starts from the previous plan's
law, shifted by the interval and rolled out from the measured state
(`ilqr.InitialGuess`: its controls, states and gains; the solver's first
rollout flies that law); beyond the previous plan's end the stationary LQR
law around the reference takes over (`shift_plan`), the law the terminal
cost stands for. The first plan is solved before the first sample from that
LQR law alone (`warmup_iterations`).

Every re-plan's status is kept (`MPCRecord`). A re-plan that ends
non-finite (`SolverStatus.DIVERGED`) is discarded: the previous plan's
shifted law flies on, and the sample records a fallback.

The prediction model is the design model with the estimator's payload mass
and wind speed (`estimator`), which makes the loop offset-free against a
wrong payload and a steady wind. Re-plans are a
`lax.cond` on the sample index alone, so a batch of flights (vmap) runs
them as re-plans, not as both branches of a batched select.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...model.dynamics import hover_control
from ...model.geometry import POSITION
from ...model.params import Params
from ...model.wind import WindyParams
from ...validation import check_finite, is_concrete
from ..cost import CostWeights
from ..ilqr import ILQRProblem, InitialGuess, SolverStatus, solve_unchecked, validate_problem
from .config import MPCConfig
from .estimator import (
    Estimate,
    EstimatorSettings,
    estimator_settings,
    initial_estimate,
    prediction_model,
    update_estimate,
)
from .terminal import hover_lqr, tail_targets


class Plan(NamedTuple):
    """A plan's law, indexed from the sample it was made at."""

    states: jnp.ndarray  # (H + 1, 14) nominal states
    controls: jnp.ndarray  # (H, 4) nominal controls, N and rad
    gains: jnp.ndarray  # (H, 4, 14) feedback gains


class MPCRecord(NamedTuple):
    """What each sample keeps of the controller (`SimulationResult.controller_outputs`)."""

    replanned: jnp.ndarray  # a plan was made at this sample (the first plan at sample 0)
    status: jnp.ndarray  # the last plan's `SolverStatus` code
    fallback: jnp.ndarray  # this sample's re-plan failed: the previous plan's law flies on
    iterations: jnp.ndarray  # the last plan's accepted iterations
    cost: jnp.ndarray  # the last plan's J
    payload_mass: jnp.ndarray  # the estimated m3, kg
    wind_speed: jnp.ndarray  # the estimated V_air, m/s (0 unless `MPCConfig.estimate_wind`)
    position_bias: jnp.ndarray  # (2,) the command's shift, m


class MPCState(NamedTuple):
    """The controller's state between samples."""

    plan: Plan
    estimate: Estimate
    record: MPCRecord


def shift_plan(plan: Plan, shift, tail: Plan) -> Plan:
    """The plan seen `shift` samples later, `tail`'s law beyond its end.

    `tail` is a plan of the same length indexed like the shifted one (the
    receding horizon's: the stationary LQR law around the new window's
    reference, the law its terminal cost stands for): sample j of the result
    is sample j + shift of `plan` while that exists, else sample j of `tail`.
    """
    H = plan.controls.shape[0]
    j = jnp.arange(H)

    def pick(old, new, last):
        inside = j[:, None] + shift <= last if old.ndim == 2 else (j + shift <= last)[:, None, None]
        return jnp.where(inside, old[jnp.minimum(j + shift, last)], new[:H])

    states = pick(plan.states, tail.states, H)
    last_state = jnp.where(shift == 0, plan.states[H], tail.states[H])
    return Plan(jnp.concatenate([states, last_state[None]]), pick(plan.controls, tail.controls, H - 1),
                pick(plan.gains, tail.gains, H - 1))


@functools.partial(jax.tree_util.register_dataclass,
                   data_fields=["reference", "control_ref", "weights", "params", "control_lower",
                                "control_upper", "terminal_gain", "terminal_targets", "estimator"],
                   meta_fields=["config"])
@dataclasses.dataclass(frozen=True)
class RecedingHorizon:
    """The receding-horizon iLQR controller: data (traced) and its `MPCConfig` (static). Build with
    `receding_horizon`."""

    reference: jnp.ndarray  # (N + 1, 14) the flight's command Xc_k; held beyond its end
    control_ref: jnp.ndarray  # (N, 4) u_ref_k at the design payload
    weights: CostWeights  # Q, R and the terminal F of every plan
    params: Params  # the design model (its m3 is the estimator's prior)
    control_lower: jnp.ndarray  # (4,)
    control_upper: jnp.ndarray  # (4,)
    terminal_gain: jnp.ndarray  # (4, 14) stationary LQR gain at hover: the first plan's guess
    terminal_targets: jnp.ndarray  # (N + 1, 14) the terminal cost's target of a plan ending at each sample
    estimator: EstimatorSettings
    config: MPCConfig

    def _window(self, k):
        """The reference (H + 1, 14) and control reference (H, 4) of a plan made at sample k."""
        H = self.config.horizon
        n = self.control_ref.shape[0]
        return (self.reference[jnp.minimum(k + jnp.arange(H + 1), n)],
                self.control_ref[jnp.minimum(k + jnp.arange(H), n - 1)])

    def problem(self, k, measurement, estimate: Estimate) -> ILQRProblem:
        """The tracking problem of the plan made at sample k from `measurement`, as the estimate sees it.

        Its last reference row is the terminal cost's target (`terminal_targets`).
        """
        reference, control_ref = self._window(k)
        n = self.control_ref.shape[0]
        reference = reference.at[-1].set(self.terminal_targets[jnp.minimum(k + self.config.horizon, n)])
        reference = reference.at[:, POSITION].add(estimate.position_bias)
        dtype = measurement.dtype
        hover = hover_control(self.params.replace(m3=estimate.parameters[0]), dtype)
        control_ref = control_ref + (hover - hover_control(self.params, dtype))[None]
        params = prediction_model(self.params, estimate.parameters, self.config.estimate_wind)
        return ILQRProblem(measurement, reference, control_ref, self.weights, params, self.control_lower,
                           self.control_upper)

    def lqr_plan(self, problem: ILQRProblem) -> Plan:
        """The stationary LQR law around `problem`'s reference: the first plan's guess, every shift's tail."""
        H = self.config.horizon
        gains = jnp.broadcast_to(self.terminal_gain, (H,) + self.terminal_gain.shape)
        return Plan(problem.reference, problem.control_ref, gains.astype(problem.reference.dtype))

    def _solve(self, problem: ILQRProblem, guess: Plan, solver):
        solution = solve_unchecked(problem, InitialGuess(guess.controls, guess.states, guess.gains), solver)
        failed = solution.status == SolverStatus.DIVERGED
        plan = jax.tree.map(lambda new, old: jnp.where(failed, old, new),
                            Plan(solution.states, solution.controls, solution.gains), guess)
        return plan, failed, solution

    def init(self, measurement) -> MPCState:
        """The first plan, solved from the first measurement with `warmup_iterations` (an LQR law's guess)."""
        dtype = measurement.dtype
        estimate = initial_estimate(self.estimator, self.params, measurement,
                                    hover_control(self.params, dtype))
        problem = self.problem(0, measurement, estimate)
        plan, failed, solution = self._solve(problem, self.lqr_plan(problem), self.config.warmup_solver)
        record = MPCRecord(jnp.array(True), solution.status, failed, solution.iterations, solution.cost,
                           *estimate.parameters, estimate.position_bias)
        return MPCState(plan, estimate, record)

    def step(self, state: MPCState, k, t, measurement):
        """(control (4,), next state) at sample k: estimate, re-plan when r divides k, fly the plan."""
        r = self.config.replan_interval
        reference, _ = self._window(k)
        estimate = update_estimate(self.estimator, self.config.solver.step, self.params, state.estimate,
                                   measurement, reference[0], k == 0, self.config.estimate_wind)

        def replan(plan):
            problem = self.problem(k, measurement, estimate)
            guess = shift_plan(plan, r, self.lqr_plan(problem))
            plan, failed, solution = self._solve(problem, guess, self.config.replan_solver)
            return plan, MPCRecord(jnp.array(True), solution.status, failed, solution.iterations,
                                   solution.cost, *estimate.parameters, estimate.position_bias)

        def keep(plan):
            return plan, state.record._replace(replanned=k == 0, fallback=jnp.array(False),
                                               payload_mass=estimate.parameters[0],
                                               wind_speed=estimate.parameters[1],
                                               position_bias=estimate.position_bias)

        # Reverse mode recomputes a re-plan rather than keeping its intermediates: a cond's residuals are
        # kept at every sample, for the re-plans and the samples between them alike.
        plan, record = jax.lax.cond((k > 0) & (k % r == 0), jax.checkpoint(replan), keep, state.plan)
        j = k % r
        control = plan.controls[j] + plan.gains[j] @ (measurement - plan.states[j])
        control = jnp.clip(control, self.control_lower, self.control_upper)
        return control, MPCState(plan, estimate._replace(control=control), record)

    def record(self, state: MPCState) -> MPCRecord:
        """The sample's `MPCRecord`."""
        return state.record


def receding_horizon(problem: ILQRProblem, config: MPCConfig = MPCConfig(),
                     estimator: EstimatorSettings | None = None) -> RecedingHorizon:
    """The receding-horizon controller of a flight: `problem`'s reference, weights, design model and limits.

    Args:
        problem: the whole flight's tracking problem on the design model
            (`scenarios.scenario_problem`); its initial state is not used
            (the flight's first measurement starts the first plan), its F is
            replaced by the terminal cost of `config.terminal`.
        config: horizon, re-plan interval, budgets, terminal cost, solver.
        estimator: the estimator's numbers; default `estimator_settings()`.

    Returns:
        RecedingHorizon, a `simulation.Controller` (fly it with `simulate`).

    Raises:
        ValueError: the problem refused by `ilqr.validate_problem`, a design
            model with a wind (`WindyParams`: each plan starts its own clock
            at 0), a problem whose ts differs from the solver's, or
            estimator settings that are not finite.
    """
    if isinstance(problem.params, WindyParams):
        raise ValueError("the receding horizon's design model must have no wind (WindyParams): every plan "
                         "starts its clock at 0, so a wind of time would be read at the wrong times; "
                         "the estimator estimates a steady wind (MPCConfig.estimate_wind)")
    validate_problem(problem, problem.control_ref, config.solver)
    dtype = problem.initial_state.dtype
    estimator = estimator_settings(dtype=dtype) if estimator is None else estimator
    if is_concrete(estimator.variance):
        for name, value in estimator._asdict().items():
            check_finite(f"estimator setting {name}", value)
    lqr = hover_lqr(config.solver.step, problem.weights, problem.params)
    weights = problem.weights if config.terminal == "stage" else problem.weights._replace(F=lqr.P)
    targets = (tail_targets(config.solver.step, problem.weights, problem.params, lqr, problem.reference)
               if config.terminal == "lqr" else problem.reference)
    return RecedingHorizon(problem.reference, problem.control_ref, weights, problem.params,
                           problem.control_lower, problem.control_upper, lqr.K.astype(dtype), targets,
                           estimator, config)
