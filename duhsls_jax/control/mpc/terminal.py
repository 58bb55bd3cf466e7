"""The receding horizon's terminal cost: the infinite-horizon LQR value at hover (discrete Riccati equation).

A short horizon ends far from the command; its terminal weight stands for
the cost of everything after it. With F = P, the solution of the discrete
algebraic Riccati equation (DARE) of the design model linearised at hover,
the horizon's cost is the infinite-horizon LQR cost of its end state, and
the plan's last gains are the stationary LQR gains.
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
