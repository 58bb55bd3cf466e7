"""iLQR's forward pass: the three update rules that turn a backward pass into a new trajectory.

- `backtracking_search` ("robust", the default): nonlinear rollouts of the
  feedback law u = clip(u* + alpha k + K (x - x*)) for alpha = alpha0,
  alpha0 / 2, ... until the Armijo test against the expected decrease holds;
  alpha0 warm-starts from the previous accepted step
  (`ILQRConfig.line_search_warm_start`).
- `parallel_search` ("robust" with `differentiable=True`): every step size
  rolled out at once (fixed trip count, so reverse mode works), the first
  acceptable one taken.
- `paper_step` ("paper"): the paper's Step 4 as printed, dX propagated
  through the linear model at full step; the new "trajectory" X* + dX is not
  a rollout of u* + du (`ILQRSolution.defect` measures by how much).

Each returns an `Update`; `update` picks the rule from the config.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..cost import total_cost
from ..lqr import BackwardPass
from .types import ILQRConfig, ILQRProblem, SolverLoop


class Update(NamedTuple):
    """A forward pass's proposal and whether it is accepted."""

    states: jnp.ndarray  # (N + 1, 14) proposed trajectory
    controls: jnp.ndarray  # (N, 4)
    cost: jnp.ndarray  # its J
    accepted: jnp.ndarray  # bool: it lowers J enough (and the backward pass succeeded)
    trials: jnp.ndarray  # nonlinear rollouts spent
    alpha0: jnp.ndarray  # first step size of the next line search


def trajectory_cost(problem: ILQRProblem, states, controls):
    """J of Eq. (15) for a trajectory of `problem`: states (N + 1, 14), controls (N, 4)."""
    return total_cost(states, controls, problem.reference, problem.control_ref, problem.weights)


def feedback_rollout(step, problem: ILQRProblem, states, controls, K, k, alpha, low, high):
    """Nonlinear rollout of u = clip(u* + alpha k + K (x - x*)) from the problem's initial state.

    Returns (states (N + 1, 14), controls (N, 4)) of the flown law.
    """
    times = step.dt * jnp.arange(controls.shape[0], dtype=controls.dtype)

    def body(x, inputs):
        x_nom, u_nom, K_k, k_k, t = inputs
        u = jnp.clip(u_nom + alpha * k_k + K_k @ (x - x_nom), low, high)
        x_next = step(x, u, t, problem.params)
        return x_next, (x_next, u)

    _, (xs, us) = jax.lax.scan(body, problem.initial_state, (states[:-1], controls, K, k, times))
    return jnp.concatenate([problem.initial_state[None], xs]), us


def _sufficient_decrease(config: ILQRConfig, loop: SolverLoop, back: BackwardPass, alpha, cost):
    """Armijo: J falls, by at least `armijo` times the decrease the quadratic model expects at alpha."""
    expected = -(alpha * back.expected_linear + alpha**2 * back.expected_quadratic)
    return (cost < loop.cost) & ((loop.cost - cost) >= config.armijo * expected)


def backtracking_search(config: ILQRConfig, problem: ILQRProblem, loop: SolverLoop, back: BackwardPass,
                        low, high) -> Update:
    """Halve alpha from `loop.alpha0` until the rollout passes the Armijo test (while loop)."""
    dtype = loop.states.dtype
    half = jnp.asarray(0.5, dtype)

    def try_alpha(carry):
        i, _, _, _, _ = carry
        alpha = loop.alpha0 * half**i
        xs, us = feedback_rollout(config.step, problem, loop.states, loop.controls, back.K, back.k,
                                  alpha, low, high)
        cost = trajectory_cost(problem, xs, us)
        return i + 1, _sufficient_decrease(config, loop, back, alpha, cost), xs, us, cost

    init = (jnp.array(0), jnp.array(False), loop.states, loop.controls, loop.cost)
    trials, ok, states, controls, cost = jax.lax.while_loop(
        lambda c: back.success & ~c[1] & (c[0] < config.line_search_steps), try_alpha, init
    )
    accepted = ok & back.success
    alpha0 = loop.alpha0
    if config.line_search_warm_start:
        accepted_alpha = loop.alpha0 * half ** (trials - 1)
        grown = jnp.where(trials == 1, jnp.minimum(2.0 * accepted_alpha, 1.0), accepted_alpha)
        alpha0 = jnp.where(accepted, grown, jnp.ones_like(loop.alpha0))
    return Update(states, controls, cost, accepted, trials, alpha0)


def parallel_search(config: ILQRConfig, problem: ILQRProblem, loop: SolverLoop, back: BackwardPass,
                    low, high) -> Update:
    """Every alpha = 1, 1/2, ... rolled out at once (vmap); the largest acceptable one taken."""
    dtype = loop.states.dtype
    alphas = jnp.asarray(0.5, dtype) ** jnp.arange(config.line_search_steps, dtype=dtype)

    def trial(alpha):
        xs, us = feedback_rollout(config.step, problem, loop.states, loop.controls, back.K, back.k,
                                  alpha, low, high)
        cost = trajectory_cost(problem, xs, us)
        return xs, us, cost, _sufficient_decrease(config, loop, back, alpha, cost)

    xs, us, costs, oks = jax.vmap(trial)(alphas)
    first = jnp.argmax(oks)
    trials = jnp.full_like(loop.rollouts, config.line_search_steps)
    return Update(xs[first], us[first], costs[first], back.success & jnp.any(oks), trials, loop.alpha0)


def paper_step(problem: ILQRProblem, loop: SolverLoop, back: BackwardPass, A, B, low, high) -> Update:
    """The paper's Step 4: dX_{k+1} = A dX + B du, du = k + K dX, X_new = X* + dX (full step)."""
    def body(dx, inputs):
        A_k, B_k, K_k, k_k, u_nom = inputs
        du = jnp.clip(u_nom + k_k + K_k @ dx, low, high) - u_nom
        return A_k @ dx + B_k @ du, (dx, du)

    dx_last, (dxs, dus) = jax.lax.scan(body, jnp.zeros_like(problem.initial_state),
                                       (A, B, back.K, back.k, loop.controls))
    states = loop.states + jnp.concatenate([dxs, dx_last[None]])
    controls = loop.controls + dus
    cost = trajectory_cost(problem, states, controls)
    return Update(states, controls, cost, back.success & (cost < loop.cost), jnp.zeros_like(loop.rollouts),
                  loop.alpha0)


def update(config: ILQRConfig, problem: ILQRProblem, loop: SolverLoop, back: BackwardPass, A, B,
           low, high) -> Update:
    """The forward pass that `config` asks for (module doc)."""
    if config.variant == "paper":
        return paper_step(problem, loop, back, A, B, low, high)
    if config.differentiable:
        return parallel_search(config, problem, loop, back, low, high)
    return backtracking_search(config, problem, loop, back, low, high)
