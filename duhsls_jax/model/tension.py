"""Cable tensions: the constraint force that holds each rigid cable at its length.

The model treats the cables as rigid links of length l1, l2 (it has no
cable-length coordinate), which is valid only while both pull: a cable
cannot push. Its tension is the force the constraint must supply. Take the
cable length l_i as an extra coordinate held fixed by the constraint;
Lagrange's equation for it, with the positions r_j(q, l) of `geometry`, the
points' accelerations a_j = J_j qddot + Jdot_j qdot from the model's
qddot, and the applied forces F_j (gravity and drag at the centroids, thrust
at the hubs), gives

    T_i = sum_j (F_j - m_j a_j) . d r_j / d l_i    (N; > 0: the cable pulls)

Only helicopter i's centroid and hub move with l_i (along its cable), so
this is Newton's law for helicopter i along its cable. The tests check it
against Newton's law for the load, an independent computation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import geometry
from .dynamics import closed_form_state_derivative, point_forces, point_kinematics
from .geometry import COORDINATES, RATES
from .params import Params


def cable_tensions(state, control, params: Params, wind_speed=None):
    """Tensions [T1, T2] (2,), N, in the two cables at one state and control.

    Args:
        state: (14,); control: (4,) as applied (after saturation).
        params: the model's parameters.
        wind_speed: V_air, m/s, or None for no aerodynamic force (as the model).
    """
    q, qdot = state[COORDINATES], state[RATES]
    qddot = closed_form_state_derivative(state, control, params, wind_speed)[RATES]
    jacobians, _, bias = point_kinematics(q, qdot, params)
    accelerations = jnp.einsum("iaj,j->ia", jacobians, qddot) + bias  # (5, 2)
    masses = jnp.concatenate([jnp.stack([params.m1, params.m2, params.m3]),
                              jnp.zeros(2, accelerations.dtype)])
    unbalanced = point_forces(state, control, params, wind_speed) - masses[:, None] * accelerations

    def positions(lengths):
        return jnp.stack(geometry.body_positions(q, params.replace(l1=lengths[0], l2=lengths[1])))

    along_length = jax.jacfwd(positions)(jnp.stack([params.l1, params.l2]).astype(state.dtype))  # (5, 2, 2)
    return jnp.einsum("ia,iak->k", unbalanced, along_length)


def tension_history(states, controls, params: Params, wind=None, dt: float | None = None):
    """Cable tensions (N, 2), N, at every sample of a run: state k with the control applied over step k.

    Args:
        states: (N + 1, 14) or (N, 14) (the last state is not used).
        controls: (N, 4), the applied controls (`SimulationResult.controls`).
        params: the plant's parameters.
        wind: the run's wind profile (`wind.ConstantWind`, ...) or None; with
            a wind, `dt` (s) gives the sample times.
    """
    n = controls.shape[0]
    if wind is None:
        return jax.vmap(lambda x, u: cable_tensions(x, u, params))(states[:n], controls)
    times = dt * jnp.arange(n, dtype=controls.dtype)
    return jax.vmap(lambda x, u, v: cable_tensions(x, u, params, v))(states[:n], controls, wind(times))
