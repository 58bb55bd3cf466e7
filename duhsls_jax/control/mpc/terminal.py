"""The receding horizon's terminal cost: the infinite-horizon LQR value at hover (discrete Riccati equation).

A short horizon ends far from the command; its terminal weight stands for
the cost of everything after it. With F = P, the solution of the discrete
algebraic Riccati equation (DARE) of the design model linearised at hover,
the horizon's cost is the infinite-horizon LQR cost of its end state, and
the plan's last gains are the stationary LQR gains.

A moving command (the ellipse) is not over at the horizon's end: the cost
of what follows depends on where the command goes next. `tail_targets`
gives the LQR value of tracking the rest of the flight's reference from a
plan's end state, V(x) = 1/2 (x - x_t)' P (x - x_t) + const, as the target
x_t of the terminal cost; for a constant command it is the command itself.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...model.dynamics import hover_control, hover_state

DOUBLING_STEPS = 40  # the doubling converges quadratically: 2**40 Riccati steps


class HoverLQR(NamedTuple):
    """The stationary LQR of the design model at hover: value P and gain K (du = K dx)."""

    P: jnp.ndarray  # (14, 14) value matrix, V(dx) = 1/2 dx' P dx
    K: jnp.ndarray  # (4, 14) gain, N/m, rad/rad, ...


def solve_dare(A, B, Q, R):
    """P of P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q, by the structure-preserving doubling algorithm.

    Fixed trip count (`DOUBLING_STEPS`), so it jits, vmaps and differentiates;
    A may be unstable (the open-loop hover is), (A, B) stabilisable and
    (A, Q^1/2) detectable.
    """
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    G = B @ jnp.linalg.solve(R, B.T)

    def double(_, carry):
        A_k, G_k, H_k = carry
        W = eye + G_k @ H_k
        WA, WG = jnp.linalg.solve(W, A_k), jnp.linalg.solve(W, G_k)
        H_next = H_k + A_k.T @ H_k @ WA
        return A_k @ WA, G_k + A_k @ WG @ A_k.T, 0.5 * (H_next + H_next.T)

    _, _, P = jax.lax.fori_loop(0, DOUBLING_STEPS, double, (A, G, Q))
    return P


@functools.partial(jax.jit, static_argnums=0)
def hover_lqr(step, weights, params) -> HoverLQR:
    """The stationary LQR value and gain of `step` (the design model's F_d) at hover with weights Q, R.

    Jitted (`step`, a `Discretisation`, is static): run eagerly, the one-point
    Jacobian and the doubling loop were traced op by op.
    """
    dtype = weights.Q.dtype
    x_eq, u_eq = hover_state(dtype=dtype), hover_control(params, dtype)
    A, B = jax.jacfwd(step, argnums=(0, 1))(x_eq, u_eq, jnp.zeros((), dtype), params)
    P = solve_dare(A, B, weights.Q, weights.R)
    K = -jnp.linalg.solve(weights.R + B.T @ P @ B, B.T @ P @ A)
    return HoverLQR(P, K)


@functools.partial(jax.jit, static_argnums=0)
def tail_targets(step, weights, params, lqr: HoverLQR, reference):
    """Terminal targets (N + 1, 14): x_t[k] for a plan that ends at sample k of `reference`.

    The LQR value of the rest of the flight, the design model linearised at
    hover (positions enter it only through their rates, so one linearisation
    holds along any path): with e = x - x_eq, V_k(e) = 1/2 e' P e + s_k' e,
    s_k = (A + B K)' s_{k+1} - Q (r_k - x_eq) backwards from
    s_N = -P (r_N - x_eq) (the command held after its end), and
    x_t[k] = x_eq - P^-1 s_k. A constant command that is an equilibrium is
    its own target.

    Args:
        step: the design model's `Discretisation` (static).
        weights: Q (and R, through `lqr`) of the plans.
        params: the design model.
        lqr: `hover_lqr(step, weights, params)`.
        reference: (N + 1, 14) the flight's command.
    """
    dtype = reference.dtype
    x_eq, u_eq = hover_state(dtype=dtype), hover_control(params, dtype)
    A, B = jax.jacfwd(step, argnums=(0, 1))(x_eq, u_eq, jnp.zeros((), dtype), params)
    closed_loop = (A + B @ lqr.K).T
    offsets = reference - x_eq[None]

    def back(s_next, offset):
        s = closed_loop @ s_next - weights.Q @ offset
        return s, s

    s_end = -lqr.P @ offsets[-1]
    _, s = jax.lax.scan(back, s_end, offsets[:-1], reverse=True)
    s = jnp.concatenate([s, s_end[None]])
    return x_eq[None] - jnp.linalg.solve(lqr.P, s.T).T
