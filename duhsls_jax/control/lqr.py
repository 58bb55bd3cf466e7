"""Time-varying LQR: the backward Riccati recursion under `lax.scan`, and the paper's LQR controller.

`riccati_backward` solves the local problem of every iLQR iteration (paper
Step 3) and, with constant A, B, the finite-horizon tracking LQR of Eq. (26-28).
It uses the standard Q-function form, equivalent to the paper's Eq. (20-22):
with V the value function (S_k = V_xx, v_k ~ V_x),

  Q_x = l_x + A' V_x        Q_u = l_u + B' V_x
  Q_xx = l_xx + A' V_xx A   Q_uu = l_uu + B' V_xx B   Q_ux = B' V_xx A

and the control correction du = k + K dx. Control limits are handled by a
box-constrained QP per step (projected Newton, Tassa et al. 2014,
"Control-limited differential dynamic programming"): k solves
min 1/2 k' Q_uu k + Q_u' k subject to lower <= k <= upper, and the rows of K
of clamped channels are zero, so feedback never pushes a saturated channel
past its limit.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..linalg import cholesky_factor, cholesky_solve, factor_is_finite, matmul
from .cost import CostWeights

BOX_QP_ITERATIONS = 20
_ARMIJO = 0.1
_STEP_SIZES = 0.5 ** np.arange(10.0)  # NumPy: no JAX work at import


class BackwardPass(NamedTuple):
    """Result of the backward recursion."""

    K: jnp.ndarray  # (N, 4, 14) feedback gains
    k: jnp.ndarray  # (N, 4) feedforward corrections
    expected_linear: jnp.ndarray  # sum k' Q_u (scalar)
    expected_quadratic: jnp.ndarray  # sum 1/2 k' Q_uu k (scalar)
    success: jnp.ndarray  # bool: every Q_uu (regularised) was positive definite
    value_gradient: jnp.ndarray | None  # V_x at steps 1..N, (N, n), when asked for (else None)


def _masked_cholesky(H, free):
    """Factor of H restricted to the free channels (identity on the clamped ones)."""
    eye = jnp.eye(H.shape[-1], dtype=H.dtype)
    both = free[:, None] & free[None, :]
    return cholesky_factor(jnp.where(both, H, eye))


def box_qp(H, g, lower, upper, x0, fixed_iterations=False):
    """min 1/2 x'Hx + g'x s.t. lower <= x <= upper, by projected Newton (H SPD, (m, m)).

    Returns (x, free): the minimiser and the mask of channels not clamped.
    Converges in one Newton step when no bound is active. `fixed_iterations`
    runs exactly BOX_QP_ITERATIONS steps (a converged step changes nothing),
    which reverse-mode differentiation can go through; the default stops early.
    """
    def clamped_set(x, grad):
        return ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))

    def objective(x):
        return 0.5 * x @ H @ x + g @ x

    def body(carry):
        x, _, i = carry
        grad = g + H @ x
        free = ~clamped_set(x, grad)
        L = _masked_cholesky(H, free)
        direction = -cholesky_solve(L, jnp.where(free, grad, 0.0))
        direction = jnp.where(free, direction, 0.0)
        steps = x[None] + _STEP_SIZES.astype(x.dtype)[:, None] * direction[None]
        candidates = jnp.clip(steps, lower[None], upper[None])
        # objective() of the 10 candidates at once, with no library call (`matmul`).
        values = 0.5 * jnp.sum(matmul(candidates, H) * candidates, axis=1) + candidates @ g
        f0 = objective(x)
        ok = values <= f0 + _ARMIJO * (candidates - x[None]) @ grad
        first = jnp.argmax(ok)
        new_x = jnp.where(jnp.any(ok), candidates[first], x)
        done = jnp.max(jnp.abs(new_x - x)) <= 1e-12 * (1.0 + jnp.max(jnp.abs(x)))
        return new_x, done, i + 1

    x = jnp.clip(x0, lower, upper)
    if fixed_iterations:
        x = jax.lax.fori_loop(0, BOX_QP_ITERATIONS, lambda i, x_: body((x_, False, i))[0], x)
    else:
        x, _, _ = jax.lax.while_loop(
            lambda c: (~c[1]) & (c[2] < BOX_QP_ITERATIONS), body, (x, jnp.array(False), 0)
        )
    free = ~clamped_set(x, g + H @ x)
    return x, free


def _clamped_gains(Quu_reg, Qu, Qux, bounds, differentiable):
    """[k | K] (m, 1 + n) of the box QP (clamped rows of K zero); is the free block's factor finite."""
    lo, hi, k0 = bounds
    k, free = box_qp(Quu_reg, Qu, lo, hi, k0, differentiable)
    L = _masked_cholesky(Quu_reg, free)
    K = jnp.where(free[:, None], -cholesky_solve(L, Qux), 0.0)
    return jnp.concatenate([k[:, None], K], axis=1), factor_is_finite(L)


def _step_gains(Quu_reg, Qu, Qux, bounds, differentiable):
    """[k | K] (m, 1 + n) of one backward step, and the positive-definiteness flag.

    One factor of Q_uu gives the unconstrained k and K; a Q_uu that is not
    positive definite makes them NaN (a NaN pivot reaches the last entry of
    every column), so "all finite" is the flag. When that k lies strictly
    inside `bounds` (lower, upper, warm start; None: no limits) it is the box
    QP's unique minimiser with every channel free, so the projected-Newton
    loop runs only at steps where a bound is active or the factor failed.
    The factor stays out of the `lax.cond`: as an operand it would be
    materialised entry by entry, one kernel per scalar.
    """
    gains = -cholesky_solve(cholesky_factor(Quu_reg), jnp.concatenate([Qu[:, None], Qux], axis=1),
                            materialise=False)
    finite = lambda: (gains, jnp.all(jnp.isfinite(gains)))  # noqa: E731
    if bounds is None:
        return finite()
    if differentiable:
        return _clamped_gains(Quu_reg, Qu, Qux, bounds, True)
    lo, hi, _ = bounds
    inside = jnp.all((gains[:, 0] > lo) & (gains[:, 0] < hi))
    return jax.lax.cond(inside, finite, lambda: _clamped_gains(Quu_reg, Qu, Qux, bounds, False))


def riccati_backward(A, B, lx, lu, weights: CostWeights, terminal_gradient, regularization,
                     lower=None, upper=None, k_init=None, *, control_curvature=None,
                     differentiable=False) -> BackwardPass:
    """Backward recursion of a time-varying LQ problem with quadratic weights.

    Args:
        A: (N, n, n), B: (N, n, m) dynamics of the deviations dx_{k+1} = A dx + B du.
        lx: (N, n) state cost gradients Q (x_k - xc_k); lu: (N, m) R (u_k - u_ref_k).
        weights: Q, R, F (the cost Hessians).
        terminal_gradient: (n,) F (x_N - xc_N).
        regularization: mu >= 0, added to Q_uu (Levenberg-Marquardt).
        lower, upper: (N, m) bounds on du (control limits minus nominal), or None.
        k_init: (N, m) warm start of the box QP (the previous iteration's k).
        control_curvature: (N, m) >= 0 added to the diagonal of Q_uu (the
            iLQR solver's second-order correction), or None. When given, the
            result carries V_x of every step (`value_gradient`).
        differentiable: fixed-count box-QP loops, for reverse-mode differentiation.

    Returns:
        BackwardPass.
    """
    n_steps, n, m = B.shape
    dtype = B.dtype
    eye_m = jnp.eye(m, dtype=dtype)
    weights_block = jax.scipy.linalg.block_diag(weights.Q, weights.R)
    # Every per-step input and output of the scan is one dynamic slice or
    # update per step, a kernel each: stacked here, they are two of each.
    lxu = jnp.concatenate([lx, lu], axis=1)  # (N, n + m)
    bounds = None  # no limits (None is an empty pytree: the scan passes None to every step)
    if lower is not None:
        k_init = jnp.zeros((n_steps, m), dtype) if k_init is None else k_init
        bounds = jnp.stack([lower, upper, k_init], axis=1)  # (N, 3, m)

    def step(carry, inputs):
        Vx, Vxx, linear, quadratic, ok = carry
        A_k, B_k, lxu_k, bounds_k, curvature_k = inputs
        # [A B] in one block: the Q-function's Hessian blocks and gradient in
        # three products instead of eight. The matrix products are `matmul`s,
        # no library calls, so XLA compiles the whole scan into one kernel
        # (`_linalg.matmul`; tests/test_lqr.py checks it).
        AB = jnp.concatenate([A_k, B_k], axis=1)  # (n, n + m)
        hessian = matmul(AB.T, matmul(Vxx, AB)) + weights_block  # [[Qxx, Qxu], [Qux, Quu]]
        if curvature_k is not None:
            hessian = hessian + jnp.diag(jnp.concatenate([jnp.zeros(n, dtype), curvature_k]))
        gradient = lxu_k + AB.T @ Vx  # [Qx, Qu]
        Qu = gradient[n:]
        Quu, Qux = hessian[n:, n:], hessian[n:, :n]
        Quu_reg = 0.5 * (Quu + Quu.T) + regularization * eye_m
        gains, ok_k = _step_gains(Quu_reg, Qu, Qux, None if bounds_k is None else tuple(bounds_k),
                                  differentiable)
        k, K = gains[:, 0], gains[:, 1:]
        # With G = [I; K] and du = k + K dx: Vxx' = G' H G, Vx' = G' (g + H [0; k]).
        G = jnp.concatenate([jnp.eye(n, dtype=dtype), K])  # (n + m, n)
        Vxx_new = matmul(G.T, matmul(hessian, G))
        Vxx_new = 0.5 * (Vxx_new + Vxx_new.T)
        Vx_new = G.T @ (gradient + hessian[:, n:] @ k)
        outputs = gains if curvature_k is None else (gains, Vx)
        return (Vx_new, Vxx_new, linear + k @ Qu, quadratic + 0.5 * k @ Quu @ k, ok & ok_k), outputs

    zero = jnp.zeros((), dtype)
    (_, _, linear, quadratic, ok), outputs = jax.lax.scan(
        step, (terminal_gradient, weights.F, zero, zero, jnp.array(True)),
        (A, B, lxu, bounds, control_curvature), reverse=True,
    )
    gains, value_gradient = (outputs, None) if control_curvature is None else outputs
    return BackwardPass(gains[:, :, 1:], gains[:, :, 0], linear, quadratic, ok, value_gradient)


class LQRController(NamedTuple):
    """The paper's LQR controller (Eq. 26-28): u_k = u* + k_k + K_k (X_k - X*)."""

    K: jnp.ndarray  # (N, 4, 14) feedback gains
    k: jnp.ndarray  # (N, 4) tracking feedforward (the g_k terms of Eq. 28)
    state_eq: jnp.ndarray  # X*, (14,): the linearisation point (hover at the command)
    control_eq: jnp.ndarray  # u*, (4,): the hover control


@functools.partial(jax.jit, static_argnames=("step",))
def design_lqr(
    step, reference, control_ref, weights: CostWeights, params, state_eq, control_eq
) -> LQRController:
    """Finite-horizon tracking LQR on the model linearised at the equilibrium (state_eq, control_eq).

    A~_L, B~_L = dF_d/dX, dF_d/du at the equilibrium (jacfwd, one point: the
    model is translation invariant, so hover at any position gives the same
    matrices). Cost: 1/2 sum (X - Xc)' Q (X - Xc) + (u - u_ref)' R (u - u_ref)
    with the terminal F, on the linear model; no control limits (the
    simulator's actuators saturate), as in the paper.

    Args:
        step: the discretisation F_d.
        reference: (N + 1, 14) commands Xc_k; control_ref: (N, 4).
        weights: Q, R, F.
        params: design model parameters.
        state_eq, control_eq: the equilibrium, (14,) and (4,).

    Jitted (`step` static: a `Discretisation` is hashable): run eagerly, the
    one-point jacfwd and the recursion's scan were traced and compiled again
    at every call, hundreds of times the jitted call's time (docs/performance.md).
    """
    A, B = jax.jacfwd(step, argnums=(0, 1))(state_eq, control_eq, 0.0, params)
    n = control_ref.shape[0]
    offset = reference - state_eq[None]  # the command in deviation coordinates
    lx = -offset[:-1] @ weights.Q
    lu = (control_eq[None] - control_ref) @ weights.R
    back = riccati_backward(
        jnp.broadcast_to(A, (n,) + A.shape), jnp.broadcast_to(B, (n,) + B.shape),
        lx, lu, weights, -weights.F @ offset[-1], jnp.zeros((), A.dtype),
    )
    return LQRController(back.K, back.k, state_eq, control_eq)


def _lqr_law(controller: LQRController, k, t, state):
    i = jnp.minimum(k, controller.K.shape[0] - 1)
    return controller.control_eq + controller.k[i] + controller.K[i] @ (state - controller.state_eq)


def lqr_policy(controller: LQRController):
    """The LQR law as a simulation policy `(k, t, state) -> control` (a pytree)."""
    return jax.tree_util.Partial(_lqr_law, controller)
