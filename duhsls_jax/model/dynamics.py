"""Equations of motion of the DUH-SLS, built from the geometry by automatic differentiation.

With the point positions r_i(q) of `geometry` and J_i = d r_i / d q:

  T = 1/2 sum_i m_i |J_i qdot|^2 + 1/2 (I1 eta1dot^2 + I2 eta2dot^2 + I3 epsdot^2)
  U = g sum_i m_i r_i.y

Lagrange's equations (paper Eq. 4) give M(q) qddot = h(q, qdot, u) with

  M = sum_i m_i J_i^T J_i + diag(0, 0, I3, 0, 0, I1, I2)
  h = sum_j J_j^T F_j - sum_i m_i J_i^T (dJ_i/dt qdot)

where F_j are the forces at their points (gravity and drag at the centroids,
thrust at the rotor hubs, paper Eq. 7-9) and dJ_i/dt qdot is the second
directional derivative of r_i along qdot (a nested jvp). `paper_equations`
holds the hand-expanded Eq. (10) as an independent check.

Two forms of the vector field share this module. `state_derivative` (the
public entry point) is the autodiff model above, the reference. The solver and
the simulator use `closed_form_state_derivative`: the hand-expanded M and h of
`paper_equations` with M qddot = h solved by an unrolled Cholesky
factorisation (`spd_solve`), which vectorises over a batch instead of calling
LAPACK once per matrix, and whose derivative reuses the factor. The tests hold
the two forms together (tests/test_fast_path.py).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..linalg import cholesky_factor, cholesky_solve
from ..validation import check_finite, check_shape
from . import geometry, paper_equations
from .geometry import (
    ANGLES,
    COORDINATES,
    NUM_CONTROLS,
    NUM_COORDINATES,
    NUM_STATES,
    RATES,
    THRUSTS,
    Control,
    State,
)
from .params import Params, hover_thrusts
from .wind import airspeed, drag_force


class Mechanics(NamedTuple):
    """The terms of M(q) qddot = h for one state and control."""

    mass_matrix: jnp.ndarray  # M(q), (7, 7), SI
    velocity_product: jnp.ndarray  # sum m_i J_i^T Jdot_i qdot, (7,)
    gravity: jnp.ndarray  # dU/dq, (7,)
    thrust_force: jnp.ndarray  # generalized thrust force Q, (7,)
    drag_force: jnp.ndarray  # generalized drag force, (7,) (zero without wind)


def _point_positions(q, params):
    p = geometry.body_positions(q, params)
    return jnp.stack([p.uah1, p.uah2, p.load, p.hub1, p.hub2])  # (5, 2)


def point_kinematics(q, qdot, params: Params):
    """The model's five points (UAH1, UAH2 and load centroids, hubs 1 and 2): J_i, velocities, Jdot_i qdot.

    Returns:
        (J (5, 2, 7) = d r_i / d q, velocities (5, 2) in m/s, the bias
        accelerations dJ_i/dt qdot (5, 2) in m/s^2: a point's acceleration
        is J_i qddot plus its bias).
    """
    positions = lambda q_: _point_positions(q_, params)  # noqa: E731
    jacobians = jax.jacfwd(positions)(q)
    point_velocity = lambda q_: jax.jvp(positions, (q_,), (qdot,))[1]  # noqa: E731
    velocities, bias_accelerations = jax.jvp(point_velocity, (q,), (qdot,))
    return jacobians, velocities, bias_accelerations


def point_forces(state, control, params: Params, wind_speed=None):
    """The applied forces (5, 2), N, at the five points of `point_kinematics`.

    Gravity and, with `wind_speed`, drag at the three centroids; thrust
    (Eq. 7) at the two hubs.
    """
    q, qdot = state[COORDINATES], state[RATES]
    _, velocities, _ = point_kinematics(q, qdot, params)
    masses = _masses(params)
    weights = jnp.stack([jnp.zeros_like(masses), -params.g * masses], axis=1)  # (3, 2)
    if wind_speed is not None:
        weights = weights + _centroid_drag(velocities, params, wind_speed)
    c = geometry.unpack(q)
    return jnp.concatenate([weights, jnp.stack(thrust_vectors(control, c.eta1, c.eta2))])


def _centroid_drag(velocities, params: Params, wind_speed):
    """Drag (3, 2), N, on the UAH1, UAH2 and load centroids moving at `velocities` (first three rows)."""
    areas = (params.S1, params.S2, params.S3)
    return jnp.stack([drag_force(airspeed(velocities[i], wind_speed), params.Cd, params.rho, areas[i])
                      for i in range(3)])


def _masses(params):
    return jnp.stack([params.m1, params.m2, params.m3])


def _rotational_inertia(params, like):
    zero = jnp.zeros((), like.dtype)
    return jnp.stack([zero, zero, params.I3, zero, zero, params.I1, params.I2])


def thrust_vectors(control, eta1, eta2):
    """Thrust forces F1, F2 (each (2,), N) of Eq. (7): P_i (-sin(lambda_i + eta_i), cos(...))."""
    P1, P2 = control[Control.P1], control[Control.P2]
    thrust_angle1, thrust_angle2 = control[Control.LAMBDA1], control[Control.LAMBDA2]
    direction1, direction2 = thrust_angle1 + eta1, thrust_angle2 + eta2
    return (
        P1 * jnp.stack([-jnp.sin(direction1), jnp.cos(direction1)]),
        P2 * jnp.stack([-jnp.sin(direction2), jnp.cos(direction2)]),
    )


def mechanics(state, control, params: Params, wind_speed=None) -> Mechanics:
    """All terms of the equations of motion at one state and control.

    Args:
        state: (14,) [q, qdot], SI units and rad.
        control: (4,) [P1, P2, lambda1, lambda2], N and rad.
        params: model parameters.
        wind_speed: None for no aerodynamic force (Eq. 10), or V_air in m/s.

    Returns:
        Mechanics with M (7, 7) and the generalized force terms (7,).
    """
    q, qdot = state[COORDINATES], state[RATES]
    jacobians, velocities, bias_accelerations = point_kinematics(q, qdot, params)

    masses = _masses(params)
    mass_jacobians = jacobians[:3]  # centroids of UAH1, UAH2, load
    mass_matrix = jnp.einsum("i,iaj,iak->jk", masses, mass_jacobians, mass_jacobians)
    mass_matrix = mass_matrix + jnp.diag(_rotational_inertia(params, q))
    velocity_product = jnp.einsum("i,iaj,ia->j", masses, mass_jacobians, bias_accelerations[:3])
    gravity = params.g * jnp.einsum("i,ij->j", masses, mass_jacobians[:, 1, :])

    c = geometry.unpack(q)
    thrust1, thrust2 = thrust_vectors(control, c.eta1, c.eta2)
    thrust_force = jacobians[3].T @ thrust1 + jacobians[4].T @ thrust2

    if wind_speed is None:
        drag = jnp.zeros_like(q)
    else:
        drag = jnp.einsum("iaj,ia->j", mass_jacobians, _centroid_drag(velocities, params, wind_speed))
    return Mechanics(mass_matrix, velocity_product, gravity, thrust_force, drag)


def generalized_acceleration(state, control, params: Params, wind_speed=None):
    """qddot (7,) from M qddot = Q_thrust + Q_drag - dU/dq - velocity products."""
    m = mechanics(state, control, params, wind_speed)
    rhs = m.thrust_force + m.drag_force - m.gravity - m.velocity_product
    return jnp.linalg.solve(m.mass_matrix, rhs)


def autodiff_state_derivative(state, control, params, wind_speed):
    """dX/dt (14,) from the energies by automatic differentiation (`mechanics`), unchecked and traceable."""
    qddot = generalized_acceleration(state, control, params, wind_speed)
    return jnp.concatenate([state[RATES], qddot])


@jax.custom_jvp
def spd_solve(M, b):
    """x = M^-1 b for a small symmetric positive definite M (n, n) and b (n,), by Cholesky.

    Only the lower triangle of M is read. Its derivative, dx = M^-1 (db - dM x),
    reuses the factor (one factorisation for the value and all tangents).
    """
    return cholesky_solve(cholesky_factor(M), b)


@spd_solve.defjvp
def _spd_solve_jvp(primals, tangents):
    M, b = primals
    dM, db = tangents
    factor = cholesky_factor(M)
    x = cholesky_solve(factor, b)
    return x, cholesky_solve(factor, db - dM @ x)


def closed_form_state_derivative(state, control, params: Params, wind_speed=None):
    """d state / dt (14,) from the hand-expanded M and h, solved by Cholesky: the solver's fast path.

    Same arguments and result as `state_derivative` (agreeing to round-off,
    tests/test_fast_path.py), without the input checks; jittable, vmappable
    and differentiable.
    """
    q = state[COORDINATES]
    mass_matrix = paper_equations.mass_matrix(q, params)
    rhs = paper_equations.right_hand_side(state, control, params, wind_speed)
    return jnp.concatenate([state[RATES], spd_solve(mass_matrix, rhs)])


def closed_form_jacobians(state, control, params: Params, wind_speed=None):
    """The closed-form vector field f and its Jacobians df/dstate (14, 14), df/dcontrol (14, 4).

    With qddot = M^-1 h: d qddot = M^-1 (dh - (dM dq) qddot), so one Cholesky
    factor of M serves the value and all 18 directions. The columns of
    dh - (dM dq) qddot come from three jvps, one per group of inputs (the
    angles eps..eta2, the rates, the controls), each vmapped over its group's
    unit tangents: `paper_equations` accepts lists of scalars, so the other
    groups carry symbolic zero tangents (the rates and the controls never
    touch M). The x_s and y_s columns are zero: the model is translation
    invariant (tests/test_fast_path.py holds the result to `jax.jacfwd` of the
    autodiff model). Against one jvp per scalar input the three groups trace
    and compile in about 60 % and 80 % of the time and run as fast; against
    `jax.jacfwd` of the whole h they run 2.7x faster.

    Returns:
        (f (14,), A (14, 14), B (14, 4)).
    """
    inputs = [state[i] for i in range(NUM_STATES)] + [control[i] for i in range(NUM_CONTROLS)]
    dtype = state.dtype

    def rhs(values):
        return paper_equations.right_hand_side(values[:NUM_STATES], values[NUM_STATES:], params, wind_speed)

    factor = cholesky_factor(paper_equations.mass_matrix(inputs[:NUM_COORDINATES], params))
    qddot = cholesky_solve(factor, rhs(inputs))

    def residual(values):  # h - M qddot at fixed qddot: its derivative is dh - (dM dq) qddot
        return rhs(values) - paper_equations.mass_matrix(values[:NUM_COORDINATES], params) @ qddot

    def group_columns(group):
        def moved(*values):
            return residual([values[group.index(i)] if i in group else v for i, v in enumerate(inputs)])

        def along(tangent):
            return jax.jvp(moved, tuple(inputs[i] for i in group), tuple(tangent))[1]

        return jax.vmap(along, out_axes=1)(jnp.eye(len(group), dtype=dtype))  # (7, len(group))

    groups = (range(ANGLES.start, ANGLES.stop), range(RATES.start, RATES.stop),
              range(NUM_STATES, len(inputs)))
    position_columns = jnp.zeros((NUM_COORDINATES, ANGLES.start), dtype)  # h does not depend on x_s, y_s
    columns = jnp.concatenate(
        [position_columns] + [group_columns(list(group)) for group in groups], axis=1
    )
    dqddot = cholesky_solve(factor, columns)  # (7, 18)
    top_state = jnp.concatenate(
        [jnp.zeros((NUM_COORDINATES, NUM_COORDINATES), dtype), jnp.eye(NUM_COORDINATES, dtype=dtype)], axis=1
    )
    A = jnp.concatenate([top_state, dqddot[:, :NUM_STATES]])
    B = jnp.concatenate([jnp.zeros((NUM_COORDINATES, NUM_CONTROLS), dtype), dqddot[:, NUM_STATES:]])
    return jnp.concatenate([state[RATES], qddot]), A, B


def second_derivatives_along_axes(fn, x):
    """d^2 fn / dx_j^2 for every axis j of x (n,), by two nested `jax.jvp`s: (n,)."""
    def along(direction):
        slope = lambda y: jax.jvp(fn, (y,), (direction,))[1]  # noqa: E731
        return jax.jvp(slope, (x,), (direction,))[1]

    return jax.vmap(along)(jnp.eye(x.shape[0], dtype=x.dtype))


def thrust_angle_curvature(control, control_jacobian, costate):
    """d^2/du_j^2 [costate' f] for each control j, (4,), from the vector field's control Jacobian df/du.

    Every term of rotor j in the generalized thrust Q (Eq. 9) is P_j times
    the sine or cosine of lambda_j plus a state angle, and nothing else in
    M qddot = h depends on the controls (M and the wind drag do not): Q is
    linear in the thrusts (zero curvature) and d^2 Q / d lambda_j^2 = -P_j
    dQ / dP_j. With qddot = M^-1 h, d^2 f / d lambda_j^2 = -P_j df / dP_j, so
    the curvature along lambda_j is -P_j costate' df/dP_j: a dot product
    with a column the linearisation has already computed.
    tests/test_fast_path.py holds it to nested jvps of the autodiff model.

    Args:
        control: (4,) [P1, P2, lambda1, lambda2].
        control_jacobian: df/du (14, 4) at this state and control.
        costate: (14,).
    """
    thrust_slopes = costate @ control_jacobian[:, THRUSTS]  # costate' df/dP_j
    zero = jnp.zeros_like(thrust_slopes)
    return jnp.concatenate([zero, -control[THRUSTS] * thrust_slopes])


def state_derivative(state, control, params: Params, wind_speed=None):
    """d state / dt of the DUH-SLS (paper Eq. 12, or Eq. A1 with wind).

    Jittable, vmappable and differentiable in every argument. Concrete inputs
    are checked; traced ones pass through.

    Args:
        state: (14,) [x_s, y_s, eps, theta1, theta2, eta1, eta2, and their
            rates], m, rad, m/s, rad/s.
        control: (4,) [P1, P2, lambda1, lambda2], N and rad.
        params: model parameters.
        wind_speed: None means the paper's Eq. (10), with no aerodynamic force.
            A number (0.0 included) means Appendix A's drag on both
            helicopters and the load against their airspeed, with a wind of
            that speed (m/s) blowing towards -x.

    Returns:
        (14,) time derivative of the state.

    Raises:
        ValueError: a wrong shape, or a concrete NaN or infinite entry.

    Examples:
        >>> import duhsls_jax as dj, jax.numpy as jnp
        >>> p = dj.Params()
        >>> dj.state_derivative(dj.hover_state(15.0, 5.0), dj.hover_control(p), p)
    """
    check_shape("state", state, (NUM_STATES,))
    check_shape("control", control, (NUM_CONTROLS,))
    check_finite("state", state)
    check_finite("control", control)
    if wind_speed is not None:
        check_finite("wind_speed", wind_speed)
    return autodiff_state_derivative(jnp.asarray(state), jnp.asarray(control), params, wind_speed)


def energy(state, params: Params):
    """Kinetic and potential energy (T, U), J, of Eq. (5); U = 0 at y = 0."""
    q, qdot = state[COORDINATES], state[RATES]
    m = mechanics(state, jnp.zeros(NUM_CONTROLS, state.dtype), params)
    kinetic = 0.5 * qdot @ m.mass_matrix @ qdot
    positions = _point_positions(q, params)
    potential = params.g * _masses(params) @ positions[:3, 1]
    return kinetic, potential


def hover_state(x_s=0.0, y_s=0.0, dtype=None):
    """The level hover state at load position (x_s, y_s): all angles and rates zero, (14,)."""
    state = jnp.zeros(NUM_STATES, dtype=dtype or jnp.result_type(float))
    return state.at[State.X_S].set(x_s).at[State.Y_S].set(y_s)


def hover_control(params: Params, dtype=None):
    """The hover equilibrium control [(m1 + m3/2) g, (m2 + m3/2) g, 0, 0], (4,)."""
    P1, P2 = hover_thrusts(params)
    zero = jnp.zeros((), dtype=dtype or jnp.result_type(P1))
    return jnp.stack([P1 + zero, P2 + zero, zero, zero])
