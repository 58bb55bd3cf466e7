"""The tuning objective: closed-loop scores of iLQR designs, differentiable in the weights; its optimiser.

A design for a scenario is the iLQR solution of that scenario's problem with
candidate weights; the design is scored by closed-loop runs of its online law
(`ilqr.ilqr_policy`) on one or more plants (`closed_loop_terms`,
`ObjectiveCoefficients`). The weights are positive diagonals, optimised in
log coordinates (`LogWeights`) by optax (`optimise`).

Gradients of the score w.r.t. the weights (and the initial state and the
design model's parameters, e.g. the payload mass m3) go through the solve
by the implicit function theorem or by unrolled iterations
(`ilqr.design(..., gradient=...)`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...control import ilqr
from ...control.cost import CostWeights, paper_weights
from ...control.ilqr.gradient import design
from ...model.dynamics import hover_control
from ...model.geometry import POSITION, THRUST_ANGLES, THRUSTS, State
from ...model.params import DEG, Params, control_limits
from ...model.simulation import simulate
from ..progress import notify

_SWING = slice(State.THETA1.value, State.THETA2 + 1)  # theta1, theta2 in the state


class LogWeights(NamedTuple):
    """Log-diagonals of the cost weights: Q = diag(exp(log_q)), and so on (positive by construction)."""

    log_q: jnp.ndarray  # (14,), log of diag Q
    log_r: jnp.ndarray  # (4,), log of diag R
    log_f: jnp.ndarray  # (14,), log of diag F

    @classmethod
    def from_weights(cls, weights: CostWeights) -> LogWeights:
        """The log-diagonals of `weights` (off-diagonal entries are dropped)."""
        return cls(*(jnp.log(jnp.diag(m)) for m in weights))

    def to_weights(self) -> CostWeights:
        return CostWeights(*(jnp.diag(jnp.exp(v)) for v in self))

    def to_dict(self) -> dict[str, list[float]]:
        """The diagonals of Q, R, F as plain floats (for JSON)."""
        return {name: np.exp(np.asarray(v)).tolist() for name, v in zip(("Q", "R", "F"), self)}

    @classmethod
    def from_dict(cls, data: dict) -> LogWeights:
        return cls(*(jnp.log(jnp.asarray(data[name], dtype=float)) for name in ("Q", "R", "F")))


def paper_log_weights(dtype=None) -> LogWeights:
    """The starting point: the paper's Q and R, F = Q."""
    return LogWeights.from_weights(paper_weights(dtype=dtype))


class ObjectiveCoefficients(NamedTuple):
    """Coefficients of the outer objective (`weighted_objective`); defaults make each term 1 at its scale.

    Scales: 1 m RMS position error, 5 deg RMS swing error, a thrust peak 10 %
    of hover thrust above hover, 10 deg/s RMS thrust-angle rate, and 0.1 mm
    of Eq. (44)'s steady-state tracking error e_ss (the mean position error
    over t >= `settle_time`): 1 cm of it counts as much as 10 m RMS of
    position error over the run, so that the fit reaches the paper's
    centimetre-level tracking (docs/tuning.md measures both settings).
    """

    tracking: float = 1.0  # per m^2 of mean squared position error
    swing: float = 1.0 / (5.0 * DEG) ** 2  # per rad^2 of mean squared theta1, theta2 error
    peak_thrust: float = 10.0  # per unit of smooth-max (P - P_hover) / P_hover
    thrust_angle_rate: float = 1.0 / (10.0 * DEG) ** 2  # per (rad/s)^2 of mean squared lambda rate
    temperature: float = 0.01  # of the smooth max, in units of hover thrust
    steady_tracking: float = 1e4  # per m of Eq. (44)'s e_ss, the mean position error over t >= settle_time
    settle_time: float = 10.0  # s: Eq. (44)'s t_s (the paper's figures use 10 s)


class ClosedLoopTerms(NamedTuple):
    """The unweighted terms of the outer objective for one closed-loop run."""

    tracking: jnp.ndarray  # mean over k of |(x_s, y_s) - (x_c, y_c)|^2, m^2
    swing: jnp.ndarray  # mean over k of (theta1 - theta1c)^2 + (theta2 - theta2c)^2, rad^2
    peak_thrust: jnp.ndarray  # smooth max over k, i of (P_i - P_hover_i) / P_hover_i, -
    thrust_angle_rate: jnp.ndarray  # mean over k of |lambda_{k+1} - lambda_k|^2 / Ts^2, (rad/s)^2
    steady_tracking: jnp.ndarray  # Eq. (44) e_ss: mean over t_k >= settle_time of |position error|, m


def closed_loop_terms(states, controls, reference, hover_thrust, ts, temperature,
                      settle_time=10.0) -> ClosedLoopTerms:
    """The objective's terms for states (N + 1, 14), applied controls (N, 4), reference (N + 1, 14).

    The smooth max is a log-mean-exp, T log(mean exp(z / T)): between the mean
    and the max of z, within T log(2N) of the max. `settle_time` (s, may be
    traced): where Eq. (44)'s average starts; a run shorter than it has
    steady_tracking 0.
    """
    position = states[:, POSITION] - reference[:, POSITION]
    distance = jnp.sqrt(jnp.sum(position**2, axis=1) + jnp.finfo(states.dtype).tiny)  # smooth at 0
    settled = ts * jnp.arange(states.shape[0], dtype=states.dtype) >= settle_time
    swing = states[:, _SWING] - reference[:, _SWING]
    hover_thrust = jnp.broadcast_to(hover_thrust, controls[:, THRUSTS].shape)
    excess = (controls[:, THRUSTS] - hover_thrust) / hover_thrust
    smooth_max = temperature * (jax.nn.logsumexp(excess / temperature) - math.log(excess.size))
    rate = jnp.diff(controls[:, THRUST_ANGLES], axis=0) / ts
    return ClosedLoopTerms(
        tracking=jnp.mean(jnp.sum(position**2, axis=1)),
        swing=jnp.mean(jnp.sum(swing**2, axis=1)),
        peak_thrust=smooth_max,
        thrust_angle_rate=jnp.mean(jnp.sum(rate**2, axis=1)) if rate.shape[0] else jnp.zeros_like(smooth_max),
        steady_tracking=(jnp.sum(jnp.where(settled, distance, 0.0))
                         / jnp.maximum(jnp.sum(settled, dtype=states.dtype), 1.0)),
    )


def weighted_objective(terms: ClosedLoopTerms, coefficients: ObjectiveCoefficients):
    """c_e tracking + c_theta swing + c_P peak_thrust + c_lambda thrust_angle_rate + c_ss steady_tracking."""
    return (coefficients.tracking * terms.tracking + coefficients.swing * terms.swing
            + coefficients.peak_thrust * terms.peak_thrust
            + coefficients.thrust_angle_rate * terms.thrust_angle_rate
            + coefficients.steady_tracking * terms.steady_tracking)


def with_design_params(problem: ilqr.ILQRProblem, weights: CostWeights, params: Params) -> ilqr.ILQRProblem:
    """`problem` with new weights and design params (and their hover control reference and limits)."""
    dtype = problem.initial_state.dtype
    u_ref = jnp.broadcast_to(hover_control(params, dtype), problem.control_ref.shape)
    return problem._replace(weights=weights, params=params, control_ref=u_ref,
                            control_lower=control_limits(params, dtype)[0],
                            control_upper=control_limits(params, dtype)[1])


def closed_loop_objective(controller, problem: ilqr.ILQRProblem, plant: Params, coefficients, *,
                          ts: float, integrator: str = "rk4", initial_offset=None, wind=None):
    """The weighted objective of one closed-loop run of `controller` on `plant`.

    `controller`: a policy or a `simulation.Controller` (a design's online law
    `ilqr.ilqr_policy(design)`, a receding horizon). The plant starts at the
    problem's initial state plus `initial_offset` (14,), optionally in
    `wind`. Returns (objective, ClosedLoopTerms, the `SimulationResult`).
    """
    x0 = problem.initial_state if initial_offset is None else problem.initial_state + initial_offset
    run = simulate(controller, x0, plant, steps=problem.control_ref.shape[0], dt=ts, method=integrator,
                   wind=wind)
    hover = hover_control(plant, x0.dtype)[THRUSTS]
    terms = closed_loop_terms(run.states, run.controls, problem.reference, hover, ts,
                              coefficients.temperature, coefficients.settle_time)
    return weighted_objective(terms, coefficients), terms, run


def training_objective(log_weights: LogWeights, design_params: Params, problems: ilqr.ILQRProblem,
                       initial, plant_payloads, coefficients: ObjectiveCoefficients, *,
                       config: ilqr.ILQRConfig, gradient: str = "implicit", unverified: str = "nan",
                       smooth_limits: float | None = None):
    """Sum over scenarios of the mean over plants of the closed-loop objective.

    Args:
        log_weights: the candidate weights.
        design_params: the design model's parameters (the plants are these
            with m3 replaced by each of `plant_payloads`).
        problems: the scenarios' problems stacked on a leading axis S (initial
            states, references; their weights, params, control references and
            limits are replaced).
        initial: the solver starts, stacked on S: an `ilqr.InitialGuess`
            (controls (S, N, 4), states (S, N + 1, 14), gains (S, N, 4, 14)),
            flown in closed loop, which is what a 50 s horizon needs; or bare
            controls (S, N, 4), replayed open-loop (short horizons only).
        plant_payloads: (P,) plant payload masses, kg.
        coefficients: the objective's coefficients.
        config: static solver settings; gradient: "implicit" or "unrolled";
            unverified: the reverse pass of a design that is not a verified
            optimum (`ilqr.design`): "nan" or "gauss_newton"; smooth_limits:
            None (box-limited designs) or the sharpness of `ilqr.design`'s
            smooth squashing of the control limits (a design that is a
            differentiable map of the weights).

    Returns:
        (objective, aux) with aux = {"per_scenario": (S,), "guess": the
        designs as an `ilqr.InitialGuess` (S, ...) to warm-start the next
        call, "status": (S,), "kkt_residual": (S,) (`Design.kkt_residual`:
        above `kkt.KKT_TOLERANCE` the design's gradient is NaN)}.
    """
    weights = log_weights.to_weights()

    def one_scenario(problem, start):
        problem = with_design_params(problem, weights, design_params)
        design_ = design(problem, config, gradient, initial=start, unverified=unverified,
                         smooth_limits=smooth_limits)

        def one_plant(m3):
            plant = dataclasses.replace(design_params, m3=m3)
            return closed_loop_objective(ilqr.ilqr_policy(design_), problem, plant, coefficients,
                                         ts=config.ts, integrator=config.integrator)[0]

        guess = jax.lax.stop_gradient(ilqr.InitialGuess.from_solution(design_))
        return jnp.mean(jax.vmap(one_plant)(plant_payloads)), guess, design_.status, design_.kkt_residual

    if problems.initial_state.shape[0] == 1:
        # One scenario (the default): called as it is. A vmap would batch the whole traced design
        # (solve, polish, KKT pass) again, which doubled the objective's trace time.
        one = one_scenario(*jax.tree.map(lambda a: a[0], (problems, initial)))
        per_scenario, guess, status, residual = jax.tree.map(lambda a: a[None], one)
    else:
        per_scenario, guess, status, residual = jax.vmap(one_scenario)(problems, initial)
    return jnp.sum(per_scenario), {"per_scenario": per_scenario, "guess": guess, "status": status,
                                   "kkt_residual": residual}


@functools.partial(jax.jit, static_argnames=("config", "gradient", "smooth_limits"))
def objective_value(log_weights, design_params, problems, initial, plant_payloads, coefficients,
                    *, config, gradient="implicit", smooth_limits=None):
    """Jitted `training_objective` (forward only)."""
    return training_objective(log_weights, design_params, problems, initial, plant_payloads,
                              coefficients, config=config, gradient=gradient, smooth_limits=smooth_limits)


@functools.partial(jax.jit, static_argnames=("config", "gradient", "argnums", "unverified", "smooth_limits"))
def objective_and_grad(log_weights, design_params, problems, initial, plant_payloads, coefficients,
                       *, config, gradient="implicit", argnums=(0, 1, 2), unverified="nan",
                       smooth_limits=None):
    """((objective, aux), gradients), jitted: d/d log_weights, d/d design_params, d/d problems.

    `argnums` (static) picks which of the three, e.g. (0,) for the weights
    alone. `run_tuning` takes all three (the params' and problems'
    cotangents come from the same KKT solve, at little cost), so that it
    and the tests share one compiled program. Changing the weights, params
    or problems' values does not recompile.
    """
    return jax.value_and_grad(training_objective, argnums=argnums, has_aux=True)(
        log_weights, design_params, problems, initial, plant_payloads, coefficients,
        config=config, gradient=gradient, unverified=unverified, smooth_limits=smooth_limits,
    )


class StepRecord(NamedTuple):
    """One entry of the optimisation history."""

    step: int
    objective: float  # at the weights before this step's update
    grad_norm: float  # of d objective / d log-weights (NaN when skipped)
    skipped: bool  # True: a non-finite objective or gradient, no update made
    reason: str  # why it was skipped ("" when not)

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self._asdict().items()}


class OptimiserState(NamedTuple):
    """Where `optimise` stands between steps: enough to go on exactly as if it had never stopped."""

    step: int  # steps taken
    weights: LogWeights  # where the next step evaluates
    optimizer_state: Any  # the optax state
    best: LogWeights  # the lowest-objective weights seen
    best_value: float
    since_best: int  # steps since the best
    history: tuple  # StepRecord per step taken
    stopped: bool  # patience ran out: no more steps


def optimise(value_and_grad, initial: LogWeights, *, steps: int, learning_rate: float, patience: int,
             optimizer=None, checkpoint=None, checkpoint_every: int = 5, progress=None,
             resume: OptimiserState | None = None):
    """Gradient descent on the log-weights with optax (Adam by default).

    Args:
        value_and_grad: log_weights -> (objective, gradient LogWeights).
        initial: the starting log-weights.
        steps: the most updates to try, in all (a resumed run counts the steps it had).
        learning_rate: Adam's step size (in log-weight units) when `optimizer` is None.
        patience: stop after this many steps without a new best objective.
        optimizer: an optax GradientTransformation (default `optax.adam`).
        checkpoint: called with the `OptimiserState` every `checkpoint_every`
            steps and at the end.
        progress: called with a `ProgressEvent` per step.
        resume: a state a checkpoint saved: the run goes on from it.

    Returns:
        (best log-weights, history: list of StepRecord). A non-finite
        objective or gradient skips the update and is recorded, never
        hidden; the next step evaluates halfway between these weights and
        the best so far (when there is one), not the same weights again.
    """
    import optax

    optimizer = optimizer or optax.adam(learning_rate)
    state = resume or OptimiserState(0, initial, optimizer.init(initial), initial, math.inf, 0, (), False)
    while state.step < steps and not state.stopped:
        state = _optimiser_step(value_and_grad, optimizer, state, patience)
        record = state.history[-1]
        mark = f"  SKIPPED ({record.reason})" if record.reason else ""
        notify(progress, "tune", state.step, steps, "step",
               f"step {record.step:3d}  objective {record.objective:.6g}  |grad| {record.grad_norm:.3g}  "
               f"best {state.best_value:.6g}{mark}")
        if state.stopped:
            notify(progress, "tune", steps, steps, "step", f"no improvement for {patience} steps: stopping")
        if checkpoint and state.step % checkpoint_every == 0 and state.step < steps and not state.stopped:
            checkpoint(state)
    if checkpoint:
        checkpoint(state)
    return state.best, list(state.history)


def _optimiser_step(value_and_grad, optimizer, state: OptimiserState, patience: int) -> OptimiserState:
    import optax

    value, grad = value_and_grad(state.weights)
    value = float(value)
    grad_norm = float(jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree_util.tree_leaves(grad))))
    finite = math.isfinite(value) and math.isfinite(grad_norm)
    reason = "" if finite else "non-finite objective" if not math.isfinite(value) else "non-finite gradient"
    record = StepRecord(state.step, value, grad_norm, not finite, reason)
    best, best_value, since_best = state.best, state.best_value, state.since_best + 1
    if finite and value < best_value:
        best, best_value, since_best = state.weights, value, 0
    weights, optimizer_state = state.weights, state.optimizer_state
    if finite:
        # optax mixes weakly typed scalars with the weights; strict promotion refuses that.
        with jax.numpy_dtype_promotion("standard"):
            updates, optimizer_state = optimizer.update(grad, optimizer_state, weights)
            weights = optax.apply_updates(weights, updates)
    elif math.isfinite(best_value):
        # No gradient at these weights, and the same weights would fail again: step halfway back to the best.
        weights = jax.tree.map(lambda w, b: b + (w - b) / 2, weights, best)
    return OptimiserState(state.step + 1, weights, optimizer_state, best, best_value, since_best,
                          state.history + (record,), since_best >= patience)
