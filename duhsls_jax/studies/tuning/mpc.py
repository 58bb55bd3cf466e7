"""Tuning the receding horizon's Q and R by gradient through its closed loop (`duhsls tune --controller mpc`).

The receding horizon (`control.mpc`) re-plans every `replan_interval`
samples with a fixed iteration budget. With `ILQRConfig(differentiable=True)`
every re-plan is an unrolled scan of fixed length, and the reverse pass
recomputes a re-plan rather than storing its intermediates (`jax.checkpoint`
in the controller's step): the closed loop of a whole flight (plant,
estimator, re-plans) is differentiable in the weights by reverse mode, and
its gradient is that of the loop that is flown. F is not tuned: every plan's
terminal cost is the LQR value P of Q and R (`MPCConfig.terminal`).

The flown loop is piecewise smooth in the weights: each re-plan's line search
picks the first acceptable step size of a fixed list and its backward pass
clamps controls at their limits. The gradient holds those choices fixed;
where a small change of the weights flips one, the objective jumps, and
central differences across the jump grow as 1/step (docs/tuning.md).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ...control import mpc
from ...model.geometry import NUM_STATES
from ...model.params import Params
from .objective import LogWeights, ObjectiveCoefficients, closed_loop_objective, with_design_params
from .step import StepOutcome, TrainingState

# Floats a reverse pass keeps per sample and plant: the controller's carry (a plan's states, controls and
# gains over the horizon, 14 + 4 + 56 per step) besides the plant's few.
_CARRY_PER_HORIZON_STEP = NUM_STATES + 4 + 4 * NUM_STATES


def memory_bytes(config: mpc.MPCConfig, steps: int, plants: int, itemsize: int = 8) -> int:
    """Bytes a closed-loop gradient of `plants` flights of `steps` samples keeps for its reverse pass."""
    return 2 * steps * plants * (config.horizon + 1) * _CARRY_PER_HORIZON_STEP * itemsize


def training_objective(log_weights: LogWeights, design_params: Params, problem, plant_payloads,
                       coefficients: ObjectiveCoefficients, *, config: mpc.MPCConfig, integrator: str):
    """The mean over plants of the closed-loop objective of the receding horizon with `log_weights`.

    Args:
        log_weights: the candidate Q and R (F is unused: the terminal cost is P).
        design_params: the design model (the plants are these with m3
            replaced by each of `plant_payloads`, (P,) kg).
        problem: one scenario's whole-flight problem (its weights, params,
            control reference and limits are replaced).
        coefficients: the objective's coefficients.
        config: the receding horizon's settings (static), `differentiable` solver.
        integrator: the plant's.

    Returns:
        (objective, {"fallbacks": (P,) re-plan fallbacks of each flight}).
    """
    problem = with_design_params(problem, log_weights.to_weights(), design_params)
    controller = mpc.receding_horizon(problem, config)

    def one_plant(m3):
        value, _, run = closed_loop_objective(controller, problem, design_params.replace(m3=m3),
                                              coefficients, ts=config.solver.ts, integrator=integrator)
        return value, jnp.sum(run.controller_outputs.fallback)

    values, fallbacks = jax.vmap(one_plant)(plant_payloads)
    return jnp.mean(values), {"fallbacks": fallbacks}


@functools.partial(jax.jit, static_argnames=("config", "integrator"))
def objective_and_grad(log_weights, design_params, problem, plant_payloads, coefficients, *, config,
                       integrator):
    """((objective, aux), d objective / d log_weights) of `training_objective`, jitted."""
    return jax.value_and_grad(training_objective, has_aux=True)(
        log_weights, design_params, problem, plant_payloads, coefficients, config=config,
        integrator=integrator)


def training_step(evaluate, log_weights: LogWeights, before: TrainingState, *, names) -> StepOutcome:
    """One step of an MPC tuning: the scenarios' summed objective and gradient at `log_weights`.

    `evaluate`: log_weights -> (value, fallbacks (S, P), grads). There is
    no retry (the loop's gradient does not depend on a warm start) and no
    warm start to hand on. Re-plan fallbacks are reported per scenario in
    `attempts`, and said in the messages whenever there are any.
    """
    value, fallbacks, grads = evaluate(log_weights)
    fallbacks = np.asarray(fallbacks).sum(axis=1)
    attempts = [[f"{int(n)} re-plan fallbacks" for n in fallbacks]]
    messages = [f"{name}: {int(n)} re-plan fallbacks in the training flights (the previous plan's law "
                "flew on)" for name, n in zip(names, fallbacks) if n]
    if not all(bool(jnp.all(jnp.isfinite(g))) for g in grads):
        messages.append("no gradient: a closed loop or its reverse pass is not finite")
    return StepOutcome(value, grads, before, attempts, messages)
