"""Implicit gradients of the iLQR optimum in KKT form: one time-varying LQR solve per reverse pass.

The optimal control problem (Eq. 15) with states, controls and costates as
variables,

    min J(x, u)  s.t.  x_0 = X_1 (the problem's initial state),
                       x_{k+1} = F_d(x_k, u_k, t_k; params),
                       u_kj = its limit where the solution is clamped,

has the Lagrangian L = J + lambda_0' (X_1 - x_0) + sum_k lambda_{k+1}' (F_d(x_k, u_k) - x_{k+1})
(+ the active limits' terms); its costates lambda_k are the value gradients
V_x. At the optimum the KKT conditions G(z, theta) = 0 hold (z: states,
controls, multipliers; theta: the problem data), and the implicit function
theorem gives the vector-Jacobian product of z*(theta) for output cotangents
(x-bar, u-bar):

    [[H, C'], [C, 0]] [v; eta] = -[x-bar; u-bar; 0]     (the KKT matrix, symmetric)
    theta-bar = d/dtheta [v' grad_z L(z*, lambda*; theta) + eta' c(z*; theta)]

with H the Lagrangian's exact Hessian in (x, u) (Q, R, F plus
sum_i lambda_{k+1,i} d^2 F_d,i / d(x_k, u_k)^2, `second_order_terms`) and C
the constraints' Jacobian. That linear system is the KKT system of an
equality-constrained QP in (v_x, v_u): min sum_k 1/2 [v_x; v_u]' H_k [v_x; v_u]
+ x-bar_k' v_xk + u-bar_k' v_uk (+ the terminal terms) subject to v_x0 = 0,
v_x{k+1} = A_k v_xk + B_k v_uk and v_u = 0 on the clamped channels: a
time-varying LQR problem, solved exactly by one Riccati backward pass and
one forward pass (`solve_tvlqr`). Its multipliers are its value gradients,
eta_k = P_k v_xk + p_k, read off the Riccati solution.

No recursion runs backward through the dynamics except a Riccati one. The
open-loop costate recursion eta_k = A_k' eta_{k+1} + q_k gives the same
numbers in exact arithmetic, but A_k carries the open-loop hover's unstable
eigenvalue (+0.81/s), so round-off grows along it by e^(0.81 t), about e^40
over the paper's 50 s; the Riccati recursion runs through the closed loop
A + B K instead. The problem's own costates lambda come the same way: the
value gradient V_x = Q_x + K' Q_u of a backward pass (`optimal_costates`).

The problem data's cotangents then follow by the chain rule (`kkt_cotangents`):

- initial state: eta_0 (= p_0, since v_x0 = 0);
- Q, R, F, reference, control reference: the gradient of the directional
  derivative of J along (v_x, v_u);
- params (e.g. the payload mass m3): sum_k v_k' d^2(lambda_{k+1}' F_d)/d(x, u) d params
  + eta_{k+1}' dF_d/d params, from per-step second derivatives (vmapped);
- control limits: the multipliers of the active limits (the QP's
  stationarity residual in the clamped controls), summed over the steps
  clamped at each limit.

The implicit function theorem is exact at an exact optimum only, and the
solver converges linearly (its Q_uu is Gauss-Newton plus a positive
diagonal): on the 4 s hover at Ts = 0.04 s the controls still moved by
0.01 N between tolerances 1e-10 and 1e-12. So the forward pass polishes the
solver's solution by Newton steps on the same KKT system (`newton_polish`:
the LQR with the exact Hessian and the cost gradient as linear terms, flown
as a feedback rollout, as in DDP): `NEWTON_STEPS_MIN` steps, then more
while the relative residual is above `POLISH_TARGET` (at most
`NEWTON_STEPS`). They converge quadratically: on the 50 s hover at Ts =
0.01 s from the solver's tolerance 1e-10 the residual went 0.37, 1.0e-2,
5.1e-6, 6.7e-11 (a fixed two steps would stop above `KKT_TOLERANCE`). The
second derivatives at the last point are the reverse pass's.

trajax's `ilqr` VJP also solves one `tvlqr` on the Hamiltonian's Hessian
with the incoming cotangents as linear terms; its costates come from the
open-loop adjoint recursion, and it returns zero cotangents for the initial
state and the dynamics' parameters.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from ...linalg import cholesky_factor, cholesky_solve, factor_is_finite, matmul
from ...model.discretisation import LINEARIZE_CHUNK, Discretisation, over_steps
from ..cost import total_cost
from ..lqr import riccati_backward
from .line_search import feedback_rollout
from .solver import solve_unchecked
from .types import ILQRConfig, ILQRProblem, SolverStatus

NEWTON_STEPS_MIN = 2  # Newton steps after the solver, at least (`newton_polish`): round-off from 1e-10
NEWTON_STEPS = 4  # ... and at most, while the relative KKT residual is above POLISH_TARGET
KKT_TOLERANCE = 1e-6  # float64: the largest relative stationarity residual (`kkt_residual`) with a gradient
KKT_TOLERANCE_FLOAT32 = 1e-1  # float32 and narrower (`kkt_tolerance`)
ACTIVE_SET_STEPS = 12  # ... at most with `ILQRConfig.active_set_polish` (each change of the set takes steps)
POLISH_TARGET = KKT_TOLERANCE / 10  # float64; `kkt_tolerance(dtype) / 10` in general


def kkt_tolerance(dtype) -> float:
    """The largest `kkt_residual` of a verified optimum in `dtype`: 1e-6 in float64, 1e-1 in float32.

    The polished residual sits at the dtype's round-off, which scales with
    its eps: about 6e-11 in float64 on the hover problems (module doc); in
    float32 8e-3 on the 1 s hover at Ts = 0.1 s (tests/test_gradient.py),
    2.6e-2 on the 5 s hover at Ts = 0.05 s, where the float32 cotangents
    agree with float64's to 3.5e-5 (docs/tuning.md). The float64 tolerance
    would refuse every float32 gradient; where the float32 residual passes
    1e-1 (the 20 s hover at Ts = 0.01 s, docs/tuning.md) the design says
    UNVERIFIED.
    """
    if jnp.finfo(dtype).eps <= jnp.finfo(jnp.float64).eps:
        return KKT_TOLERANCE
    return KKT_TOLERANCE_FLOAT32


class TimeVaryingLQRSolution(NamedTuple):
    """The solution of `solve_tvlqr`."""

    states: jnp.ndarray  # v_x (N + 1, n), v_x0 = 0
    controls: jnp.ndarray  # v_u (N, m), zero on clamped channels
    costates: jnp.ndarray  # eta_k = P_k v_xk + p_k (N + 1, n): multipliers of x_0 = X_1 and of the dynamics
    gains: jnp.ndarray  # K (N, m, n) of v_u = k + K v_x
    feedforward: jnp.ndarray  # k (N, m)
    success: jnp.ndarray  # bool: every free block of Q_uu was positive definite (else the result is NaN)


def _masked_gains(Quu, rhs, free):
    """-Q_uu^-1 rhs on the free channels, zero rows on the others; whether the free block is PD."""
    both = free[:, None] & free[None, :]
    eye = jnp.eye(Quu.shape[-1], dtype=Quu.dtype)
    factor = cholesky_factor(jnp.where(both, 0.5 * (Quu + Quu.T), eye))
    gains = -cholesky_solve(factor, jnp.where(free[:, None], rhs, 0.0), materialise=False)
    return jnp.where(free[:, None], gains, 0.0), factor_is_finite(factor)


def solve_tvlqr(hessians, gradients, terminal_hessian, terminal_gradient, A, B,
                free) -> TimeVaryingLQRSolution:
    """The equality-constrained QP of the module doc, by one Riccati backward and one forward pass.

    min sum_k 1/2 w_k' H_k w_k + g_k' w_k + 1/2 v_xN' H_N v_xN + g_N' v_xN,
    w_k = [v_xk; v_uk], subject to v_x0 = 0, v_x{k+1} = A_k v_xk + B_k v_uk and
    v_ukj = 0 where `free` is False.

    Args:
        hessians: H_k (N, n + m, n + m), symmetric (cross terms allowed).
        gradients: g_k (N, n + m).
        terminal_hessian: H_N (n, n); terminal_gradient: g_N (n,).
        A: (N, n, n), B: (N, n, m).
        free: (N, m) bool, the channels that may move.

    Returns:
        TimeVaryingLQRSolution. Q_uu's free block must be positive definite
        at every step (it is at a strict local minimum: the recursion
        factors the reduced Hessian); where it is not, the result is NaN and
        `success` is False.
    """
    n_steps, n, m = B.shape
    dtype = B.dtype

    def backward(carry, inputs):
        P, p, ok = carry
        H_k, g_k, A_k, B_k, free_k = inputs
        AB = jnp.concatenate([A_k, B_k], axis=1)  # (n, n + m)
        hessian = H_k + matmul(AB.T, matmul(P, AB))
        hessian = 0.5 * (hessian + hessian.T)
        gradient = g_k + AB.T @ p
        gains, ok_k = _masked_gains(hessian[n:, n:],
                                    jnp.concatenate([gradient[n:, None], hessian[n:, :n]], axis=1), free_k)
        k, K = gains[:, 0], gains[:, 1:]
        G = jnp.concatenate([jnp.eye(n, dtype=dtype), K])  # (n + m, n): w = G v_x + [0; k]
        P_new = matmul(G.T, matmul(hessian, G))
        p_new = G.T @ (gradient + hessian[:, n:] @ k)
        return (0.5 * (P_new + P_new.T), p_new, ok & ok_k), (K, k, P_new, p_new)

    terminal_hessian = 0.5 * (terminal_hessian + terminal_hessian.T)
    (_, _, ok), (K, k, P, p) = jax.lax.scan(
        backward, (terminal_hessian, terminal_gradient, jnp.array(True)), (hessians, gradients, A, B, free),
        reverse=True,
    )

    def forward(v_x, inputs):
        A_k, B_k, K_k, k_k = inputs
        v_u = k_k + K_k @ v_x
        return A_k @ v_x + B_k @ v_u, (v_x, v_u)

    last, (v_x, v_u) = jax.lax.scan(forward, jnp.zeros(n, dtype), (A, B, K, k))
    v_x = jnp.concatenate([v_x, last[None]])
    P = jnp.concatenate([P, terminal_hessian[None]])
    p = jnp.concatenate([p, terminal_gradient[None]])
    costates = jnp.einsum("kij,kj->ki", P, v_x) + p
    return TimeVaryingLQRSolution(v_x, v_u, costates, K, k, ok)


def _times(step, n, dtype):
    return step.dt * jnp.arange(n, dtype=dtype)


class SecondOrderTerms(NamedTuple):
    """What the KKT system needs at a trajectory (`second_order_terms`)."""

    A: jnp.ndarray  # (N, n, n) dF_d/dx
    B: jnp.ndarray  # (N, n, m) dF_d/du
    costates: jnp.ndarray  # lambda_{k+1} (N, n), the value gradients at steps 1..N
    hessians: jnp.ndarray  # (N, n + m, n + m): the Lagrangian's Hessian blocks, cost and dynamics
    jacobian_derivatives: jnp.ndarray  # (N, n, n + m, n + m + P): d[A B] / d(x, u, params), params flattened
    params_jacobian: jnp.ndarray  # (N, n, P): dF_d/d params (`jax.flatten_util.ravel_pytree` order)


def optimal_costates(step, problem: ILQRProblem, states, controls, A, B):
    """lambda_{k+1} = V_x at steps 1..N, (N, n), of one Gauss-Newton backward pass at (states, controls).

    V_x_k = Q_x + K' Q_u runs through the closed loop A + B K (stable); at a
    converged optimum Q_u vanishes on the free channels (clamped rows of K
    are zero), and V_x is the KKT conditions' costate. The open-loop costate
    recursion lambda_k = A_k' lambda_{k+1} + q_k is not used: it amplifies
    round-off by e^(0.81 t) on this model.
    """
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    back = riccati_backward(
        A, B, (states[:-1] - problem.reference[:-1]) @ problem.weights.Q,
        (controls - problem.control_ref) @ problem.weights.R, problem.weights,
        problem.weights.F @ (states[-1] - problem.reference[-1]), jnp.zeros((), controls.dtype),
        low[None] - controls, high[None] - controls, control_curvature=jnp.zeros_like(controls),
    )
    return back.value_gradient


def second_order_terms(step, problem: ILQRProblem, states, controls, *,
                       chunk: int = LINEARIZE_CHUNK) -> SecondOrderTerms:
    """The Jacobians, costates and exact second derivatives of the Lagrangian along a trajectory.

    Args:
        step: the discrete dynamics F_d `(state, control, t, params) -> next`.
        problem: supplies the weights, reference and params.
        states: (N + 1, n), a rollout of controls (N, m).
        chunk: steps vmapped together.

    One forward-mode evaluation per step gives everything: the step's value
    and [A B] at w = (x, u, params flattened), and their derivatives in w,
    `jax.jvp` vmapped over the unit tangents of w (as `jax.jacfwd` does,
    with the primal computed once), vmapped over the steps. The derivative
    of the value holds dF_d/d params; that of [A B] is
    `jacobian_derivatives`, whose contractions with the costates are the
    dynamics' part of the Hessian, sum_i lambda_{k+1,i} d^2 F_d,i / d(x, u)^2,
    and the mixed derivatives in the params. For a `Discretisation`, [A B]
    is its chain rule through the stages (`Discretisation.value_and_jacobians`), so
    this is forward over forward mode through the stage scan. The same
    derivatives carry the cotangents of the design's gains (a function of A
    and B) back to (x, u, params) in the reverse pass (`kkt_cotangents`), so
    the gains need no reverse pass of their own through the linearisation:
    that reverse pass was some 40 % of the tracing of the tuning objective's
    value and gradient (docs/tuning.md). Any other step is
    differentiated as `jax.jacfwd` of `jax.jacfwd`.
    """
    n_steps, n = controls.shape[0], states.shape[-1]
    nz = n + controls.shape[-1]
    flat, unravel = ravel_pytree(problem.params)

    def value_and_jacobians(t, w):  # (F_d (n,), [A B] (n, nz)) at w = (x, u, params flattened)
        x, u, params = w[:n], w[n:nz], unravel(w[nz:])
        if isinstance(step, Discretisation):
            return step.value_and_jacobians(x, u, t, params)
        A, B = jax.jacfwd(step, argnums=(0, 1))(x, u, t, params)
        return step(x, u, t, params), jnp.concatenate([A, B], axis=1)

    def at_step(x, u, t):
        w = jnp.concatenate([x, u, flat])
        along = functools.partial(jax.jvp, functools.partial(value_and_jacobians, t), (w,))
        (_, jacobians), (value_derivatives, derivatives) = jax.vmap(
            lambda v: along((v,)), out_axes=((None, None), (-1, -1)))(jnp.eye(w.shape[0], dtype=w.dtype))
        return jacobians, derivatives, value_derivatives[:, nz:]  # (n, nz), (n, nz, nz + P), (n, P)

    args = (states[:n_steps], controls, _times(step, n_steps, controls.dtype))
    jacobians, derivatives, params_jacobian = over_steps(at_step, *args, chunk=chunk)
    A, B = jacobians[..., :n], jacobians[..., n:]
    costates = optimal_costates(step, problem, states, controls, A, B)
    dynamics = jnp.einsum("ki,kizw->kzw", costates, derivatives[..., :nz])
    Q, R, _ = problem.weights
    cost = jax.scipy.linalg.block_diag(0.5 * (Q + Q.T), 0.5 * (R + R.T)).astype(states.dtype)
    hessians = cost[None] + 0.5 * (dynamics + jnp.swapaxes(dynamics, 1, 2))
    return SecondOrderTerms(A, B, costates, hessians, derivatives, params_jacobian)


def free_controls(problem: ILQRProblem, controls):
    """(N, m) bool: the controls strictly inside their limits (the solver clips: clamped ones equal them)."""
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    return (controls > low[None]) & (controls < high[None])


def _cost_gradients(problem: ILQRProblem, states, controls):
    """grad J: (N, n + m) stage gradients [Q (x - r); R (u - u_ref)] and the terminal F (x_N - r_N)."""
    grad_x, grad_u = jax.grad(total_cost, argnums=(0, 1))(
        states, controls, problem.reference, problem.control_ref, problem.weights)
    return jnp.concatenate([grad_x[:-1], grad_u], axis=1), grad_x[-1]


def control_multipliers(problem: ILQRProblem, controls, terms: SecondOrderTerms):
    """Q_u = R (u_k - u_ref,k) + B_k' lambda_{k+1} (N, m) and its scale, max |R (u - u_ref)| on the free set.

    dJ/du_k along the trajectory: zero on a free channel at a stationary
    point; on a clamped one the limit's multiplier, >= 0 at a lower limit and
    <= 0 at an upper one at a local minimum.
    """
    free = free_controls(problem, controls)
    control_cost = (controls - problem.control_ref) @ problem.weights.R
    q_u = control_cost + jnp.einsum("kij,ki->kj", terms.B, terms.costates)
    scale = jnp.max(jnp.where(free, jnp.abs(control_cost), 0.0))
    return q_u, jnp.maximum(scale, jnp.finfo(controls.dtype).tiny)


def wrong_sign(problem: ILQRProblem, controls, terms: SecondOrderTerms, margin):
    """(N, m) bool: the clamped controls whose multiplier points inward by more than `margin` (relative).

    A control at its lower limit whose Q_u < -margin x scale (the cost falls
    when it rises), or at its upper limit with Q_u > margin x scale: the
    limit holds it where the cost would move it away, so it is not an
    active constraint of a local minimum (`control_multipliers`).
    """
    q_u, scale = control_multipliers(problem, controls, terms)
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    return (((controls <= low[None]) & (q_u < -margin * scale))
            | ((controls >= high[None]) & (q_u > margin * scale)))


def newton_step(step, problem: ILQRProblem, states, controls, terms: SecondOrderTerms, free=None):
    """One Newton step on the KKT conditions at a feasible (states, controls), flown as a feedback rollout.

    The LQR of the module doc with the exact Hessian and the cost gradient as
    linear terms (an SQP step with the active limits fixed), then
    u_new = clip(u + k + K (x_new - x)) rolled out on the model, as in DDP: the
    rollout is closed loop, so it does not amplify round-off like an open-loop
    replay. `free`: (N, m) bool, the channels that move (None: those strictly
    inside their limits). Returns (states, controls, the LQR solution).
    """
    gradients, terminal = _cost_gradients(problem, states, controls)
    F = problem.weights.F.astype(states.dtype)
    free = free_controls(problem, controls) if free is None else free
    lqr = solve_tvlqr(terms.hessians, gradients, 0.5 * (F + F.T), terminal, terms.A, terms.B, free)
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    new_states, new_controls = feedback_rollout(step, problem, states, controls, lqr.gains, lqr.feedforward,
                                                jnp.ones((), controls.dtype), low, high)
    return new_states, new_controls, lqr


def newton_polish(step, problem: ILQRProblem, states, controls, steps: int = NEWTON_STEPS, *,
                  chunk: int = LINEARIZE_CHUNK, margin=None):
    """Newton steps (`newton_step`) from a converged solution until the KKT residual is small.

    Takes `NEWTON_STEPS_MIN` steps (or `steps`, if fewer), then goes on
    while `kkt_residual` is above `POLISH_TARGET` (a tenth of the dtype's
    `kkt_tolerance`), `steps` steps at most. A
    step whose rollout is not finite, or whose LQR finds a Q_uu that is not
    positive definite, is not taken (and ends the polish, keeping the terms
    already evaluated at that point). Returns (states, controls,
    SecondOrderTerms at them, the KKT residual there). The second
    derivatives are evaluated once per point inside one `lax.while_loop`
    (one copy of them to compile).

    `margin` (a relative multiplier, `ILQRConfig.active_set_margin`; None:
    the active set is the solver's): every step also frees the clamped
    controls whose multiplier has the wrong sign by more than `margin`
    (`wrong_sign`), and the residual counts those multipliers
    (`kkt_residual(..., dual=True)`): a primal-dual active-set Newton
    method, which ends on the active set of a KKT point, not on the one the
    solver's last clip left.
    """
    def body(carry):
        i, x, u, terms, residual, _ = carry
        free = None if margin is None else free_controls(problem, u) | wrong_sign(problem, u, terms, margin)
        x_new, u_new, lqr = newton_step(step, problem, x, u, terms, free)
        take = (i > 0) & lqr.success & jnp.all(jnp.isfinite(x_new)) & jnp.all(jnp.isfinite(u_new))
        x, u = jnp.where(take, x_new, x), jnp.where(take, u_new, u)

        def at_new_point():
            new_terms = second_order_terms(step, problem, x, u, chunk=chunk)
            return new_terms, kkt_residual(problem, u, new_terms, dual=margin is not None)

        # A refused step leaves the point as it was: its terms need no second evaluation (2-3 s at N = 5000).
        terms, residual = jax.lax.cond(take | (i == 0), at_new_point, lambda: (terms, residual))
        return i + 1, x, u, terms, residual, take | (i == 0)

    def more(carry):
        i, _, _, _, residual, moved = carry
        polished = residual <= kkt_tolerance(controls.dtype) / 10  # POLISH_TARGET in float64
        return moved & ((i <= min(NEWTON_STEPS_MIN, steps)) | ((i <= steps) & ~polished))

    inf = jnp.full((), jnp.inf, controls.dtype)
    start = (jnp.array(0), states, controls, _placeholder_terms(problem, controls), inf, jnp.array(True))
    _, states, controls, terms, residual, _ = jax.lax.while_loop(more, body, start)
    return states, controls, terms, residual


def _placeholder_terms(problem: ILQRProblem, controls) -> SecondOrderTerms:
    """Terms of `second_order_terms`'s shapes (identity Hessians, zeros), built without tracing it."""
    (n_steps, m), n = controls.shape, problem.initial_state.shape[-1]
    p = ravel_pytree(problem.params)[0].shape[0]
    zeros = functools.partial(jnp.zeros, dtype=controls.dtype)
    hessians = jnp.broadcast_to(jnp.eye(n + m, dtype=controls.dtype), (n_steps, n + m, n + m))
    return SecondOrderTerms(zeros((n_steps, n, n)), zeros((n_steps, n, m)), zeros((n_steps, n)), hessians,
                            zeros((n_steps, n, n + m, n + m + p)), zeros((n_steps, n, p)))


class KKTCotangents(NamedTuple):
    """The reverse pass's result: the problem's cotangent and the LQR solve it came from."""

    problem: ILQRProblem  # the cotangent of every array field
    lqr: TimeVaryingLQRSolution  # (v_x, v_u, eta, K, k, success)


def kkt_cotangents(problem: ILQRProblem, states, controls, terms: SecondOrderTerms, states_bar,
                   controls_bar, A_bar=None, B_bar=None, exact=True) -> KKTCotangents:
    """The cotangent of the problem data for output cotangents on the optimal states and controls.

    Args:
        problem: the problem solved.
        states: X* (N + 1, n), a rollout of controls u* (N, m).
        terms: the second-order terms at (X*, u*) (`second_order_terms`).
        states_bar: (N + 1, n); controls_bar: (N, m), the incoming cotangents.
        A_bar, B_bar: (N, n, n), (N, n, m) or None: cotangents of the
            linearisation A(X*, u*, params), B(...) at the optimum (what the
            gains are computed from), carried to (X*, u*) and the params by
            `terms.jacobian_derivatives`.
        exact: True (a bool, or a bool array under trace): the KKT matrix
            with the Lagrangian's exact Hessian in (x, u); False: its
            Gauss-Newton part, the cost's Hessian alone (the costate-weighted
            second derivatives of the dynamics in (x, u) dropped; those in
            (x, u) and the params, the right-hand side's, kept), whose
            Q_uu = R + B' P B is positive definite anywhere: the reverse pass
            of a design that is not a verified optimum (`UNVERIFIED`).
            Exact on dynamics linear in (x, u).

    Returns:
        KKTCotangents (module doc for the formulas).
    """
    n, nz = states.shape[-1], terms.hessians.shape[-1]
    F = problem.weights.F.astype(states.dtype)
    if exact is not True:
        Q, R, _ = problem.weights
        cost = jax.scipy.linalg.block_diag(0.5 * (Q + Q.T), 0.5 * (R + R.T)).astype(states.dtype)
        terms = terms._replace(hessians=jnp.where(exact, terms.hessians, cost[None]))
    free = free_controls(problem, controls)
    _, unravel = ravel_pytree(problem.params)
    params_direct = jnp.zeros(terms.params_jacobian.shape[-1], states.dtype)
    if A_bar is not None:
        jacobians_bar = jnp.concatenate([A_bar, B_bar], axis=2)  # (N, n, nz)
        through = jnp.einsum("kiz,kizw->kw", jacobians_bar, terms.jacobian_derivatives)
        states_bar = states_bar.at[:-1].add(through[:, :n])
        controls_bar = controls_bar + through[:, n:nz]
        params_direct = jnp.sum(through[:, nz:], axis=0)
    gradients = jnp.concatenate([states_bar[:-1], controls_bar], axis=1)
    lqr = solve_tvlqr(terms.hessians, gradients, 0.5 * (F + F.T), states_bar[-1], terms.A, terms.B, free)
    v_x, v_u, eta = lqr.states, lqr.controls, lqr.costates
    w = jnp.concatenate([v_x[:-1], v_u], axis=1)  # (N, n + m)

    def cost_directional(weights, reference, control_ref):
        cost = functools.partial(total_cost, reference=reference, control_ref=control_ref, weights=weights)
        return jax.jvp(lambda xs, us: cost(xs, us), (states, controls), (v_x, v_u))[1]

    weights_bar, reference_bar, control_ref_bar = jax.grad(cost_directional, argnums=(0, 1, 2))(
        problem.weights, problem.reference, problem.control_ref)
    mixed = jnp.einsum("ki,kizp->kzp", terms.costates, terms.jacobian_derivatives[..., nz:])
    params_bar = unravel(params_direct + jnp.einsum("kzp,kz->p", mixed, w)
                         + jnp.einsum("kip,ki->p", terms.params_jacobian, eta[1:]))

    # Multipliers of the active limits: the QP's stationarity residual in the clamped controls.
    residual = (jnp.einsum("kij,kj->ki", terms.hessians[:, n:, :], w) + controls_bar
                + jnp.einsum("kij,ki->kj", terms.B, eta[1:]))
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    at_low, at_high = ~free & (controls <= low[None]), ~free & (controls >= high[None])
    lower_bar = jnp.sum(jnp.where(at_low, residual, 0.0), axis=0)
    upper_bar = jnp.sum(jnp.where(at_high & ~at_low, residual, 0.0), axis=0)

    bar = ILQRProblem(
        initial_state=eta[0].astype(problem.initial_state.dtype),
        reference=reference_bar,
        control_ref=control_ref_bar,
        weights=weights_bar,
        params=params_bar,
        control_lower=lower_bar.astype(problem.control_lower.dtype),
        control_upper=upper_bar.astype(problem.control_upper.dtype),
        ts=problem.ts,  # static metadata: the cotangent's pytree is the problem's
    )
    return KKTCotangents(bar, lqr)


def forward_config(config: ILQRConfig) -> ILQRConfig:
    """The config of the forward solve: the normal while-loop solver (`differentiable=False`).

    Raises:
        ValueError: the "paper" variant, whose states are not a rollout of its controls.
    """
    if config.variant != "robust":
        raise ValueError("implicit gradients need the 'robust' variant: the 'paper' variant's states are not "
                         "a rollout of its controls, so the KKT conditions do not hold at its solution")
    return dataclasses.replace(config, differentiable=False)


def kkt_residual(problem: ILQRProblem, controls, terms: SecondOrderTerms, dual: bool = False):
    """The relative stationarity residual at a trajectory: max |Q_u| / max |R (u - u_ref)|, free controls.

    Q_u = R (u_k - u_ref,k) + B_k' lambda_{k+1}, lambda the value gradients
    of `terms` (a backward pass at the trajectory): zero on every free
    channel exactly at a stationary point. About 2e-9 after the Newton
    polish on the 4 s hover, 0.38 at the solver's tolerance 1e-10 before it.
    `dual`: the clamped controls' multipliers of the wrong sign count too
    (their size, relative): zero at a KKT point of the box-limited problem.
    """
    free = free_controls(problem, controls)
    q_u, scale = control_multipliers(problem, controls, terms)
    residual = jnp.max(jnp.where(free, jnp.abs(q_u), 0.0))
    if dual:
        low = problem.control_lower.astype(controls.dtype)[None]
        inward = jnp.where(controls <= low, -q_u, q_u)  # > 0: the cost falls moving off the limit
        residual = jnp.maximum(residual, jnp.max(jnp.where(free, 0.0, jnp.maximum(inward, 0.0))))
    return residual / scale


@functools.partial(jax.jit, static_argnums=(2,))
def _solve_and_polish(problem, initial, config):
    # Jitted so that the custom VJP's primal function and its forward rule share one trace (JAX traces
    # both under `jax.grad`): the objective's gradient then traces the solve and polish once, not twice.
    solution = solve_unchecked(problem, initial, forward_config(config))
    margin = config.active_set_margin if config.active_set_polish else None
    states, controls, terms, residual = newton_polish(
        config.step, problem, solution.states, solution.controls, polish_steps(config),
        chunk=config.linearize_chunk, margin=margin)
    return states, controls, solution.status, residual, terms


def polish_steps(config: ILQRConfig) -> int:
    """The most Newton steps of the polish: `config.polish_steps`, or `NEWTON_STEPS` (`ACTIVE_SET_STEPS`)."""
    if config.polish_steps is not None:
        return config.polish_steps
    return ACTIVE_SET_STEPS if config.active_set_polish else NEWTON_STEPS


UNVERIFIED = ("nan", "gauss_newton")  # the reverse pass of a design that is not a verified optimum


def is_verified(status, residual):
    """Whether a design is a verified optimum: its solve ended CONVERGED and its KKT residual is small.

    `status`: the solver's `SolverStatus` code; `residual`: `kkt_residual` after
    the polish, compared with `kkt_tolerance` of its dtype. Only there is the
    implicit gradient exact.
    """
    return (status == SolverStatus.CONVERGED) & (residual <= kkt_tolerance(residual.dtype))


def design_status(status, residual):
    """The design's `SolverStatus` code: the solver's, or UNVERIFIED where it converged unverified.

    A converged solve whose polished residual is above `kkt_tolerance` of
    its dtype (or NaN) has no implicit gradient: its status says so rather
    than CONVERGED beside a NaN gradient.
    """
    converged = status == SolverStatus.CONVERGED
    return jnp.where(converged & ~is_verified(status, residual), SolverStatus.UNVERIFIED, status)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def optimal_trajectory(problem: ILQRProblem, initial, config: ILQRConfig, unverified: str = "nan"):
    """(X*, u*, status, KKT residual, A*, B*) of the solver and `newton_polish`, in KKT form.

    X* (N + 1, n), u* (N, m); A*, B* (N, n, n), (N, n, m): the linearisation
    at (X*, u*), what the design's gains are computed from, differentiable
    here without a reverse pass through the linearisation (`kkt_cotangents`).

    `initial` (an `InitialGuess` or bare controls) gets a zero cotangent: the
    optimum does not depend on where the solver started. A design that is
    not a verified optimum (`is_verified`: a solve that did not end
    CONVERGED, or a polished point whose `kkt_residual` exceeds
    `kkt_tolerance` of its dtype), under `unverified="nan"`, or a KKT LQR that finds a
    Q_uu that is not positive definite (not a strict local minimum) gives
    NaN for every cotangent: never a silent number. Under
    `unverified="gauss_newton"` an unverified design's cotangents are those
    of the Gauss-Newton KKT system instead (`kkt_cotangents(exact=False)`):
    an approximation, a descent direction for tuning, not a derivative; the
    status and residual say which designs got it.
    """
    states, controls, status, residual, terms = _solve_and_polish(problem, initial, config)
    return states, controls, status, residual, terms.A, terms.B


def _optimal_trajectory_fwd(problem, initial, config, unverified):
    states, controls, status, residual, terms = _solve_and_polish(problem, initial, config)
    return ((states, controls, status, residual, terms.A, terms.B),
            (problem, initial, states, controls, status, residual, terms))


def _optimal_trajectory_bwd(config, unverified, residuals, cotangents):
    problem, initial, states, controls, status, residual, terms = residuals
    states_bar, controls_bar, _, _, A_bar, B_bar = cotangents
    verified = is_verified(status, residual)
    exact = True if unverified == "nan" else verified
    result = kkt_cotangents(problem, states, controls, terms, states_bar, controls_bar, A_bar, B_bar, exact)
    ok = result.lqr.success & (verified | (unverified == "gauss_newton"))
    problem_bar = jax.tree.map(lambda g: jnp.where(ok, g, jnp.nan), result.problem)
    return problem_bar, jax.tree.map(jnp.zeros_like, initial)


optimal_trajectory.defvjp(_optimal_trajectory_fwd, _optimal_trajectory_bwd)
