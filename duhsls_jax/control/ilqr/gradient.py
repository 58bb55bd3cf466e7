"""The iLQR design as a differentiable function of its problem: implicit and unrolled gradients.

`design(problem, initial_controls, config, gradient)` solves the problem and
returns what the online law needs (states, controls, gains), differentiable
w.r.t. every field of `problem` (weights, initial state, reference, control
reference, the design model's params such as the payload mass m3), two ways:

- "unrolled": `ILQRConfig(differentiable=True, max_iterations=K)` and plain
  reverse mode through K iterations;
- "implicit": `optimal_controls`, a `jax.custom_vjp` whose forward pass is the
  normal while-loop solver and whose backward pass applies the implicit
  function theorem at the optimum (see its docstring).

Either way the design's states are the rollout of its controls (single
shooting: keep horizons short, the open-loop model is unstable; README,
"Tuning the weights by gradient") and its gains are recomputed by one
differentiable backward pass at the optimum (`_gains_at`), so the two paths
differ only in how du*/dtheta is obtained. `tuning` optimises weights with it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...model.discretisation import linearize, rollout
from ..cost import total_cost
from ..lqr import riccati_backward
from .solver import solve_unchecked
from .types import ILQRConfig, ILQRProblem

GRADIENTS = ("implicit", "unrolled")


class Design(NamedTuple):
    """A design: what `solver.ilqr_policy` needs (states, controls, gains) and the solver status."""

    states: jnp.ndarray  # X_opt (N + 1, 14)
    controls: jnp.ndarray  # u_opt (N, 4)
    gains: jnp.ndarray  # K (N, 4, 14) at the optimum
    status: jnp.ndarray  # the solver's status code (as the controls' dtype under "implicit")


def _stationarity(controls, problem: ILQRProblem, step):
    """grad_u J(u; problem), J the cost of the rollout of u: zero at the optimum on the free set."""
    def cost(u):
        states = rollout(step, problem.initial_state, u, problem.params)
        return total_cost(states, u, problem.reference, problem.control_ref, problem.weights)

    return jax.grad(cost)(controls)


def _free_set(problem, controls):
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    # The solver clips, so a clamped control equals its limit exactly.
    return (controls > low[None]) & (controls < high[None])


def _gauss_newton_solve(A, B, weights, rhs, free):
    """G^{-1} rhs on the free set, G the Gauss-Newton Hessian of J (one LQR pass at the optimum)."""
    inf = jnp.full_like(rhs, jnp.inf)
    back = riccati_backward(
        A, B, jnp.zeros(A.shape[:2], A.dtype), -rhs, weights, jnp.zeros(A.shape[1], A.dtype),
        jnp.zeros((), A.dtype), jnp.where(free, -inf, 0.0), jnp.where(free, inf, 0.0),
    )

    def body(dx, inputs):
        A_k, B_k, K_k, k_k = inputs
        du = k_k + K_k @ dx
        return A_k @ dx + B_k @ du, du

    _, du = jax.lax.scan(body, jnp.zeros(A.shape[1], A.dtype), (A, B, back.K, back.k))
    return jnp.where(free, du, 0.0)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def optimal_controls(problem: ILQRProblem, initial_controls, config: ILQRConfig):
    """u* = argmin J(u; problem) by the normal iLQR solver, differentiable by the implicit function theorem.

    Returns (controls (N, 4), status as the controls' dtype).

    Backward pass. At the optimum the free (unclamped) controls satisfy
    g(u*; theta) = grad_u J = 0, clamped ones have zero sensitivity. So
    du*/dtheta = -H^{-1} dg/dtheta on the free set, H the Hessian of J w.r.t.
    the free controls, and a cotangent u*-bar maps to
    theta-bar = -(d/dtheta)(g(u*; theta) . v) with H v = u*-bar (free set).
    H v = w is solved by conjugate gradients with exact Hessian-vector
    products (`jax.jvp` of `jax.grad` through the rollout), preconditioned by
    the Gauss-Newton Hessian, whose inverse is one LQR pass at the optimum
    (`lqr.riccati_backward` with the clamped channels fixed at zero). Why:
    a dense Hessian needs 4N Hessian-vector products (800 at 10 s, Ts 0.05),
    plain CG is slow because thrust (N) and angle (rad) scales differ by
    10^4, and Gauss-Newton is what iLQR itself uses, so it is close to H
    near a small-residual optimum: CG then converges in a few iterations and
    stays exact (the dynamics' second-order terms enter through the HVPs).
    theta is the whole problem: weights, initial state, reference, control
    reference and the design model's params; `initial_controls` gets a zero
    cotangent (the optimum does not depend on where the solver started).
    The accuracy is that of the forward solve: use a tight `config.tolerance`.
    """
    solution = solve_unchecked(problem, initial_controls, dataclasses.replace(config, differentiable=False))
    return solution.controls, solution.status.astype(solution.controls.dtype)


def _optimal_controls_fwd(problem, initial_controls, config):
    controls, status = optimal_controls(problem, initial_controls, config)
    return (controls, status), (problem, controls)


def _optimal_controls_bwd(config, residuals, cotangents):
    problem, controls = residuals
    controls_bar, _ = cotangents
    step = config.step
    free = _free_set(problem, controls)
    states = rollout(step, problem.initial_state, controls, problem.params)
    A, B = linearize(step, states, controls, problem.params)
    g = functools.partial(_stationarity, problem=problem, step=step)

    def hvp(v):
        return jnp.where(free, jax.jvp(g, (controls,), (jnp.where(free, v, 0.0),))[1], 0.0)

    def precondition(r):
        return _gauss_newton_solve(A, B, problem.weights, r, free)

    w = jnp.where(free, controls_bar, 0.0)
    v, _ = jax.scipy.sparse.linalg.cg(hvp, w, M=precondition, tol=1e-12, maxiter=50)
    _, vjp = jax.vjp(lambda p: _stationarity(controls, p, step), problem)
    (problem_bar,) = vjp(-v)
    return problem_bar, jnp.zeros_like(controls)


optimal_controls.defvjp(_optimal_controls_fwd, _optimal_controls_bwd)


def _gains_at(problem: ILQRProblem, states, controls, step):
    """K (N, 4, 14) of one differentiable backward pass at (states, controls), mu = 0, clamped rows 0."""
    Q, R, F = problem.weights
    A, B = linearize(step, states, controls, problem.params)
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    back = riccati_backward(
        A, B, (states[:-1] - problem.reference[:-1]) @ Q, (controls - problem.control_ref) @ R,
        problem.weights, F @ (states[-1] - problem.reference[-1]), jnp.zeros((), controls.dtype),
        low[None] - controls, high[None] - controls, differentiable=True,
    )
    return back.K


def design(problem: ILQRProblem, initial_controls, config: ILQRConfig,
           gradient: str = "implicit") -> Design:
    """The iLQR design of `problem`, differentiable w.r.t. every field of `problem`.

    Args:
        problem: weights, initial state, params, ... (all may be traced).
        initial_controls: (N, 4) solver start (no gradient flows through it).
        config: the solver settings; under "unrolled" `max_iterations` is the
            number of unrolled iterations K.
        gradient: "implicit" (`optimal_controls`) or "unrolled".
    """
    step = config.step
    initial_controls = jax.lax.stop_gradient(initial_controls)
    if gradient == "implicit":
        controls, status = optimal_controls(problem, initial_controls, config)
        states = rollout(step, problem.initial_state, controls, problem.params)
    elif gradient == "unrolled":
        unrolled = dataclasses.replace(config, differentiable=True)
        solution = solve_unchecked(problem, initial_controls, unrolled)
        states, controls, status = solution.states, solution.controls, solution.status
    else:
        raise ValueError(f"gradient {gradient!r} is unknown: use one of {GRADIENTS}")
    return Design(states, controls, _gains_at(problem, states, controls, step), status)
