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
from .dynamics import closed_form_state_derivative, thrust_vectors
from .geometry import COORDINATES, RATES
from .params import Params
from .wind import airspeed, drag_force


def cable_tensions(state, control, params: Params, wind_speed=None):
    """Tensions [T1, T2] (2,), N, in the two cables at one state and control.

    Newton's law for each helicopter along its cable: the point forces on its
    centroid (gravity, drag) and hub (thrust) less m_i a_i, projected on
    d r / d l_i = (-sin theta_i, cos theta_i). The accelerations come from
    one nested jvp of the two centroids' positions (J qddot + Jdot qdot in
    one tangent): against the Jacobians of all five points (`jax.jacfwd`) a
    Monte Carlo run's tension history ran about 3x faster (measured, 70 runs
    of 5000 samples on one CPU core).

    Args:
        state: (14,); control: (4,) as applied (after saturation).
        params: the model's parameters.
        wind_speed: V_air, m/s, or None for no aerodynamic force (as the model).
    """
    q, qdot = state[COORDINATES], state[RATES]
    qddot = closed_form_state_derivative(state, control, params, wind_speed)[RATES]

    def centroids(q_):
        points = geometry.body_positions(q_, params)
        return jnp.stack([points.uah1, points.uah2])  # (2, 2)

    def velocities(q_, qdot_):
        return jax.jvp(centroids, (q_,), (qdot_,))[1]

    velocity, acceleration = jax.jvp(velocities, (q, qdot), (qdot, qddot))  # (2, 2) each
    c = geometry.unpack(q)
    masses = jnp.stack([params.m1, params.m2]).astype(state.dtype)
    forces = jnp.stack(thrust_vectors(control, c.eta1, c.eta2)) + jnp.stack(
        [jnp.zeros_like(masses), -params.g * masses], axis=1)
    if wind_speed is not None:
        forces = forces + jnp.stack([drag_force(airspeed(v, wind_speed), params.Cd, params.rho, area)
                                     for v, area in zip(velocity, (params.S1, params.S2))])
    along_cable = jnp.stack([jnp.stack([-jnp.sin(theta), jnp.cos(theta)]) for theta in (c.theta1, c.theta2)])
    return jnp.sum((forces - masses[:, None] * acceleration) * along_cable, axis=1)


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
    # Samples in batches of 256: inside a vmapped Monte Carlo batch the intermediates of all samples at
    # once took gigabytes and ran 30 % slower (measured, 35 runs of 5000 samples on one CPU core).
    if wind is None:
        return jax.lax.map(lambda xu: cable_tensions(*xu, params), (states[:n], controls),
                           batch_size=_SAMPLES_AT_ONCE)
    times = dt * jnp.arange(n, dtype=controls.dtype)
    return jax.lax.map(lambda xuv: cable_tensions(xuv[0], xuv[1], params, xuv[2]),
                       (states[:n], controls, wind(times)), batch_size=_SAMPLES_AT_ONCE)


_SAMPLES_AT_ONCE = 256
