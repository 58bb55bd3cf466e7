"""Implicit gradients of the iLQR optimum in KKT form: one time-varying LQR solve per reverse pass.

The optimal control problem (Eq. 15) with states, controls and costates as
variables,

    min J(x, u)  s.t.  x_0 = X_1 (the problem's initial state),
                       x_{k+1} = F_d(x_k, u_k, t_k; params),
                       u_kj = its limit where the solution is clamped,

has the Lagrangian L = J + lambda_0' (X_1 - x_0) + sum_k lambda_{k+1}' (F_d(x_k, u_k) - x_{k+1})
(+ the active bounds' terms), whose stationarity in x is the costate
equation and whose costates lambda_k are the value gradients V_x. At the
optimum the KKT conditions G(z, theta) = 0 hold (z = states, controls and
multipliers, theta = the problem data); the implicit function theorem gives
the vector-Jacobian product of z*(theta) for output cotangents (x-bar, u-bar):

    [[H, C'], [C, 0]] [v; eta] = -[x-bar, u-bar; 0]      (the KKT matrix is symmetric)
    theta-bar = d/dtheta [v' grad_z L(z*, lambda*; theta) + eta' c(z*; theta)]

with H the Lagrangian's exact Hessian in (x, u) (blocks Q, R, F plus
sum_i lambda_{k+1,i} d^2 F_d,i / d(x_k, u_k)^2, `lagrangian_hessians`) and
C the constraint Jacobian. That system is the KKT system of an
equality-constrained QP in (v_x, v_u): min sum_k 1/2 [v_x; v_u]' H_k [v_x; v_u]
+ x-bar_k' v_x + u-bar_k' v_u + terminal, subject to v_x0 = 0, the linearised
dynamics v_x{k+1} = A_k v_xk + B_k v_uk and v_u = 0 on clamped channels: a
time-varying LQR problem, solved exactly by one Riccati backward pass and one
forward pass (`solve_tvlqr`). Its multipliers are its value gradients,
eta_k = P_k v_xk + p_k, read off the Riccati solution: no recursion runs
backward through the dynamics except the Riccati one. The open-loop costate
recursion eta_k = A_k' eta_{k+1} + q_k would give the same numbers in exact
arithmetic, but A_k has the open-loop hover's unstable eigenvalue (+0.81/s),
so round-off grows by e^(0.81 t) along it: about e^40 over the paper's 50 s.
The Riccati recursion propagates through the closed loop A + B K instead.
The problem's own costates lambda (in H and in theta-bar) come the same way:
the value gradient of a backward pass at the optimum (`optimal_costates`).

The problem data's cotangents then follow by the chain rule (`kkt_cotangents`):

- initial state: eta_0 (= p_0, since v_x0 = 0);
- Q, R, F, reference, control reference: the gradient of the directional
  derivative of J along (v_x, v_u);
- params (e.g. the payload mass m3): the gradient of
  sum_k lambda_{k+1}' dF_d(x_k, u_k)[v_xk, v_uk] + eta_{k+1}' F_d(x_k, u_k), a vjp
  of the dynamics at each step (vmapped, no recursion);
- control limits: the multipliers of the active bounds, the residual of the
  QP's stationarity in the clamped controls, summed over the steps clamped
  at each limit.

Compared with trajax's `ilqr` VJP (one `tvlqr` on the Hamiltonian's Hessian
with the incoming cotangents as linear terms, the same idea), the costates
here come from a Riccati recursion, not the open-loop adjoint recursion, and
the initial state, the dynamics' params and the control limits get their
cotangents too (trajax returns zeros for those).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...linalg import cholesky_factor, cholesky_solve, factor_is_finite, matmul
from ...model.discretisation import LINEARIZE_CHUNK, linearize
from ..cost import total_cost
from ..lqr import riccati_backward
from .solver import solve_unchecked
from .types import ILQRConfig, ILQRProblem, SolverStatus


class TimeVaryingLQRSolution(NamedTuple):
    """The solution of `solve_tvlqr`."""

    states: jnp.ndarray  # v_x (N + 1, n), v_x0 = 0
    controls: jnp.ndarray  # v_u (N, m), zero on clamped channels
    costates: jnp.ndarray  # eta_k = P_k v_xk + p_k (N + 1, n): the multipliers of x_0 = given and the dynamics
    gains: jnp.ndarray  # K (N, m, n) of v_u = k + K v_x
    success: jnp.ndarray  # bool: every free block of Q_uu was positive definite (else the result is NaN)


def _masked_gains(Quu, rhs, free):
    """-Q_uu^-1 rhs on the free channels, zero rows on the others; whether the free block is PD."""
    both = free[:, None] & free[None, :]
    eye = jnp.eye(Quu.shape[-1], dtype=Quu.dtype)
    factor = cholesky_factor(jnp.where(both, 0.5 * (Quu + Quu.T), eye))
    gains = -cholesky_solve(factor, jnp.where(free[:, None], rhs, 0.0), materialise=False)
    return jnp.where(free[:, None], gains, 0.0), factor_is_finite(factor)


def solve_tvlqr(hessians, gradients, terminal_hessian, terminal_gradient, A, B, free) -> TimeVaryingLQRSolution:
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
        at every step (it is at a strict local minimum: the Riccati recursion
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
    return TimeVaryingLQRSolution(v_x, v_u, costates, K, ok)


def _per_step(fn, args, chunk, pad_values):
    """fn over the leading (time) axis of `args`, `chunk` steps at a time (fn takes a whole chunk).

    Padded steps repeat the last step's values for the arguments whose
    `pad_values` entry is None and are zero for the others; the padding is
    dropped from the result (or, for a reduction, must contribute nothing).
    Returns the stacked per-chunk results, (chunks, ...), or fn(args) whole.
    """
    n = args[0].shape[0]
    if n <= chunk:
        return jax.tree.map(lambda r: r[None], fn(*args))
    chunks = -(-n // chunk)
    pad = chunks * chunk - n

    def padded(a, zero):
        tail = jnp.zeros_like(a[-1:]) if zero else a[-1:]
        a = jnp.concatenate([a, jnp.broadcast_to(tail, (pad,) + a.shape[1:])])
        return a.reshape((chunks, chunk) + a.shape[1:])

    return jax.lax.map(lambda a: fn(*a), tuple(padded(a, z) for a, z in zip(args, pad_values)))


def _times(step, n, dtype):
    return step.dt * jnp.arange(n, dtype=dtype)


def lagrangian_hessians(step, states, controls, costates, params, *, chunk: int = LINEARIZE_CHUNK):
    """sum_i lambda_{k+1,i} d^2 F_d,i / d(x_k, u_k)^2 at every step: (N, n + m, n + m), symmetric.

    Args:
        step: the discrete dynamics F_d `(state, control, t, params) -> next`.
        states: (N + 1, n) or (N, n) (the last state is not used).
        controls: (N, m).
        costates: lambda_{k+1}, (N, n) (the value gradients at steps 1..N).
        chunk: steps vmapped together.

    `jax.hessian` (forward over reverse) of lambda' F_d at each step, vmapped:
    18 Hessian-vector products per step for the DUH-SLS.
    """
    n_steps, n = controls.shape[0], states.shape[-1]

    def one(x, u, t, lam):
        H = jax.hessian(lambda z: lam @ step(z[:n], z[n:], t, params))(jnp.concatenate([x, u]))
        return 0.5 * (H + H.T)

    args = (states[:n_steps], controls, _times(step, n_steps, controls.dtype), costates)
    stacked = _per_step(jax.vmap(one), args, chunk, (False, False, False, False))
    return stacked.reshape((-1,) + stacked.shape[2:])[:n_steps]


def _params_cotangent(step, states, controls, costates, multipliers, v_x, v_u, params, chunk):
    """d/dparams sum_k lambda_{k+1}' dF_d[v_xk, v_uk] + eta_{k+1}' F_d(x_k, u_k), vmapped in chunks."""
    n_steps = controls.shape[0]

    def one(p, x, u, t, lam, eta, dx, du):
        value, tangent = jax.jvp(lambda x_, u_: step(x_, u_, t, p), (x, u), (dx, du))
        return lam @ tangent + eta @ value

    def chunk_gradient(*args):
        return jax.grad(lambda p: jnp.sum(jax.vmap(one, in_axes=(None,) + (0,) * 7)(p, *args)))(params)

    args = (states[:n_steps], controls, _times(step, n_steps, controls.dtype), costates, multipliers,
            v_x[:n_steps], v_u)
    # Padded steps carry zero weights (lambda, eta, v): they add nothing to the sum.
    per_chunk = _per_step(chunk_gradient, args, chunk, (False, False, False, True, True, True, True))
    return jax.tree.map(lambda g: jnp.sum(g, axis=0), per_chunk)


def free_controls(problem: ILQRProblem, controls):
    """(N, m) bool: the controls strictly inside their limits (the solver clips, so a clamped one equals its limit)."""
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    return (controls > low[None]) & (controls < high[None])


class KKTCotangents(NamedTuple):
    """The reverse pass's result: the problem's cotangent and the LQR solve it came from."""

    problem: ILQRProblem  # the cotangent of every array field
    lqr: TimeVaryingLQRSolution  # (v_x, v_u, eta, K, success)


def kkt_cotangents(step, problem: ILQRProblem, states, controls, costates, A, B, states_bar, controls_bar,
                   *, chunk: int = LINEARIZE_CHUNK) -> KKTCotangents:
    """The cotangent of the problem data for output cotangents on the optimal states and controls.

    Args:
        step: the design model F_d.
        problem: the problem solved.
        states: X* (N + 1, n), a rollout of controls: u* (N, m).
        costates: lambda_{k+1} (N, n) at the optimum (`optimal_costates`).
        A, B: the dynamics' Jacobians along (X*, u*), (N, n, n) and (N, n, m).
        states_bar: (N + 1, n); controls_bar: (N, m), the incoming cotangents.
        chunk: steps vmapped together in the second derivatives.

    Returns:
        KKTCotangents (module doc for the formulas).
    """
    n = states.shape[-1]
    Q, R, F = problem.weights
    free = free_controls(problem, controls)
    cost_hessian = jax.scipy.linalg.block_diag(0.5 * (Q + Q.T), 0.5 * (R + R.T)).astype(states.dtype)
    hessians = cost_hessian[None] + lagrangian_hessians(step, states, controls, costates, problem.params,
                                                        chunk=chunk)
    gradients = jnp.concatenate([states_bar[:-1], controls_bar], axis=1)
    lqr = solve_tvlqr(hessians, gradients, F.astype(states.dtype), states_bar[-1], A, B, free)
    v_x, v_u, eta = lqr.states, lqr.controls, lqr.costates

    def cost_directional(weights, reference, control_ref):
        cost = functools.partial(total_cost, reference=reference, control_ref=control_ref, weights=weights)
        return jax.jvp(lambda xs, us: cost(xs, us), (states, controls), (v_x, v_u))[1]

    weights_bar, reference_bar, control_ref_bar = jax.grad(cost_directional, argnums=(0, 1, 2))(
        problem.weights, problem.reference, problem.control_ref)
    params_bar = _params_cotangent(step, states, controls, costates, eta[1:], v_x, v_u, problem.params, chunk)

    # Multipliers of the active bounds: the QP's stationarity residual in the clamped controls.
    residual = (jnp.einsum("kij,kj->ki", hessians[:, n:, :], jnp.concatenate([v_x[:-1], v_u], axis=1))
                + controls_bar + jnp.einsum("kij,ki->kj", B, eta[1:]))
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
    )
    return KKTCotangents(bar, lqr)


def optimal_costates(step, problem: ILQRProblem, states, controls, A, B):
    """lambda_{k+1} = V_x at steps 1..N, (N, n), of one Gauss-Newton backward pass at the optimum.

    V_x_k = Q_x + K' Q_u runs through the closed loop A + B K (stable); at a
    converged optimum Q_u vanishes on the free channels (clamped rows of K
    are zero) and V_x is the costate of the KKT conditions. The open-loop
    costate recursion lambda_k = A_k' lambda_{k+1} + q_k is not used: it
    amplifies round-off by e^(0.81 t) on this model.
    """
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    back = riccati_backward(
        A, B, (states[:-1] - problem.reference[:-1]) @ problem.weights.Q,
        (controls - problem.control_ref) @ problem.weights.R, problem.weights,
        problem.weights.F @ (states[-1] - problem.reference[-1]), jnp.zeros((), controls.dtype),
        low[None] - controls, high[None] - controls, control_curvature=jnp.zeros_like(controls),
    )
    return back.value_gradient


def forward_config(config: ILQRConfig) -> ILQRConfig:
    """The config of the forward solve: the normal while-loop solver (`differentiable=False`)."""
    if config.variant != "robust":
        raise ValueError("implicit gradients need the 'robust' variant: the 'paper' variant's states are not "
                         "a rollout of its controls, so the KKT conditions do not hold at its solution")
    return dataclasses.replace(config, differentiable=False)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def optimal_trajectory(problem: ILQRProblem, initial, config: ILQRConfig):
    """(X* (N + 1, n), u* (N, m), status) of the normal solver, differentiable in KKT form (module doc).

    `initial` (an `InitialGuess` or bare controls) gets a zero cotangent: the
    optimum does not depend on where the solver started. A solve that did
    not end CONVERGED, or whose KKT LQR finds a Q_uu that is not positive
    definite (not a strict local minimum), gives NaN for every cotangent:
    never a silent number. The accuracy is that of the forward solve: use a
    tight `config.tolerance` (1e-10 in the tests).
    """
    solution = solve_unchecked(problem, initial, forward_config(config))
    return solution.states, solution.controls, solution.status


def _optimal_trajectory_fwd(problem, initial, config):
    states, controls, status = optimal_trajectory(problem, initial, config)
    step = config.step
    A, B = linearize(step, states, controls, problem.params, chunk=config.linearize_chunk)
    costates = optimal_costates(step, problem, states, controls, A, B)
    return (states, controls, status), (problem, initial, states, controls, status, A, B, costates)


def _optimal_trajectory_bwd(config, residuals, cotangents):
    problem, initial, states, controls, status, A, B, costates = residuals
    states_bar, controls_bar, _ = cotangents
    result = kkt_cotangents(config.step, problem, states, controls, costates, A, B, states_bar, controls_bar,
                            chunk=config.linearize_chunk)
    ok = (status == SolverStatus.CONVERGED) & result.lqr.success
    problem_bar = jax.tree.map(lambda g: jnp.where(ok, g, jnp.nan), result.problem)
    return problem_bar, jax.tree.map(jnp.zeros_like, initial)


optimal_trajectory.defvjp(_optimal_trajectory_fwd, _optimal_trajectory_bwd)
