"""The paper's hand-expanded Eq. (10) and (A1), with the lost signs restored and typos fixed.

An independent second implementation of the model, written term by term from
the printed equations (docs: model.md), used by the tests to check
`dynamics`, which derives the same equations from the geometry. Being closed
form, it is also the fast path of the solver and simulator
(`ModelVectorField(form="closed")`); the public `state_derivative` stays on
the geometry-derived model. Fixes:

- rows are in q order (x_s, y_s, eps, theta1, theta2, eta1, eta2); the paper
  prints the eps row last, which makes its "M" look unsymmetric;
- row y_s: the UAH2 velocity-product terms are cos(theta2) and cos(eta2)
  (printed sin, in Eq. 10 and A1 alike);
- drag is f_i = -1/2 Cd rho S_i |V_i| V_i (the printed arctan direction is
  only right while v_x + V_air > 0).

The terms read as printed (`sin(th1 - eps)`), but every angle is an `_Angle`
carrying one sine and one cosine, and sums and differences follow by the
addition formulas: 14 trigonometric evaluations per model evaluation, where
XLA compiled about 160 (it re-emits a sine inside every fusion that reads
it). Measured on 5000-step RK4 rollouts 3x faster, linearisation 1.4x, and
the vector-field Jacobian compiles in half the time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..linalg import stack
from .geometry import ANGLES, COORDINATES, RATES, Control, State
from .params import Params
from .wind import airspeed, drag_force


class _Angle:
    """An angle held as its sine and cosine: sums and differences by the addition formulas."""

    __slots__ = ("sin", "cos")

    def __init__(self, sin, cos):
        self.sin, self.cos = sin, cos

    def __add__(self, other):
        s1, c1, s2, c2 = self.sin, self.cos, other.sin, other.cos
        return _Angle(s1 * c2 + c1 * s2, c1 * c2 - s1 * s2)

    def __sub__(self, other):
        s1, c1, s2, c2 = self.sin, self.cos, other.sin, other.cos
        return _Angle(s1 * c2 - c1 * s2, c1 * c2 + s1 * s2)


def _angles(*values):
    """The angles `values` as `_Angle`s: one sine and one cosine each, materialised.

    Every other trigonometric term of the equations (sin(theta1 - eps),
    cos(eta1 + lambda1 - eps), ...) follows by the addition formulas. XLA's
    CPU backend otherwise re-emits a sine inside every fusion that reads it.
    """
    sines, cosines = jax.lax.optimization_barrier(([jnp.sin(v) for v in values],
                                                   [jnp.cos(v) for v in values]))
    return [_Angle(s, c) for s, c in zip(sines, cosines)]


def sin(angle: _Angle):
    """sin of an `_Angle` (the equations' notation)."""
    return angle.sin


def cos(angle: _Angle):
    """cos of an `_Angle`."""
    return angle.cos


def mass_matrix(q, params: Params):
    """M(q) (7, 7) read off the qddot coefficients of Eq. (10)."""
    eps, th1, th2, eta1, eta2 = _angles(*(q[i] for i in range(ANGLES.start, ANGLES.stop)))
    m1, m2, m3, b, l1, l2 = params.m1, params.m2, params.m3, params.b, params.l1, params.l2
    s = params.L / 2
    total = m1 + m2 + m3
    zero = jnp.zeros_like(q[State.EPS])
    rows = [
        [
            total,
            zero,
            s * sin(eps) * (m1 - m2),
            -m1 * l1 * cos(th1),
            -m2 * l2 * cos(th2),
            -m1 * b * cos(eta1),
            -m2 * b * cos(eta2),
        ],
        [
            zero,
            total,
            s * cos(eps) * (m2 - m1),
            -m1 * l1 * sin(th1),
            -m2 * l2 * sin(th2),
            -m1 * b * sin(eta1),
            -m2 * b * sin(eta2),
        ],
        [
            s * (m1 - m2) * sin(eps),
            s * (m2 - m1) * cos(eps),
            s**2 * m1 + s**2 * m2 + params.I3,
            s * m1 * l1 * sin(th1 - eps),
            -s * m2 * l2 * sin(th2 - eps),
            s * m1 * b * sin(eta1 - eps),
            -s * m2 * b * sin(eta2 - eps),
        ],
        [
            -m1 * l1 * cos(th1),
            -m1 * l1 * sin(th1),
            s * m1 * l1 * sin(th1 - eps),
            m1 * l1**2,
            zero,
            m1 * b * l1 * cos(eta1 - th1),
            zero,
        ],
        [
            -m2 * l2 * cos(th2),
            -m2 * l2 * sin(th2),
            -s * m2 * l2 * sin(th2 - eps),
            zero,
            m2 * l2**2,
            zero,
            m2 * b * l2 * cos(eta2 - th2),
        ],
        [
            -m1 * b * cos(eta1),
            -m1 * b * sin(eta1),
            s * m1 * b * sin(eta1 - eps),
            m1 * b * l1 * cos(eta1 - th1),
            zero,
            params.I1 + m1 * b**2,
            zero,
        ],
        [
            -m2 * b * cos(eta2),
            -m2 * b * sin(eta2),
            -s * m2 * b * sin(eta2 - eps),
            zero,
            m2 * b * l2 * cos(eta2 - th2),
            zero,
            params.I2 + m2 * b**2,
        ],
    ]
    return jnp.stack([stack([jnp.asarray(v) + zero for v in row]) for row in rows])


def _velocity_terms(q, qdot, params):
    """The qdot^2 terms of Eq. (10), on the left-hand side, (7,)."""
    eps, th1, th2, eta1, eta2 = _angles(*(q[i] for i in range(ANGLES.start, ANGLES.stop)))
    _, _, deps, dth1, dth2, deta1, deta2 = (qdot[i] for i in range(7))
    m1, m2, b, l1, l2 = params.m1, params.m2, params.b, params.l1, params.l2
    s = params.L / 2
    return stack(
        [
            m1 * (s * deps**2 * cos(eps) + l1 * dth1**2 * sin(th1) + b * deta1**2 * sin(eta1))
            + m2 * (-s * deps**2 * cos(eps) + l2 * dth2**2 * sin(th2) + b * deta2**2 * sin(eta2)),
            m1 * (s * deps**2 * sin(eps) - l1 * dth1**2 * cos(th1) - b * deta1**2 * cos(eta1))
            + m2 * (-s * deps**2 * sin(eps) - l2 * dth2**2 * cos(th2) - b * deta2**2 * cos(eta2)),
            s * m1 * l1 * cos(th1 - eps) * dth1**2
            + s * m1 * b * cos(eta1 - eps) * deta1**2
            - s * m2 * l2 * cos(th2 - eps) * dth2**2
            - s * m2 * b * cos(eta2 - eps) * deta2**2,
            -s * m1 * l1 * deps**2 * cos(th1 - eps) - m1 * b * l1 * sin(eta1 - th1) * deta1**2,
            s * m2 * l2 * deps**2 * cos(th2 - eps) - m2 * b * l2 * sin(eta2 - th2) * deta2**2,
            -s * m1 * b * deps**2 * cos(eta1 - eps) + m1 * b * l1 * sin(eta1 - th1) * dth1**2,
            s * m2 * b * cos(eta2 - eps) * deps**2 + m2 * b * l2 * sin(eta2 - th2) * dth2**2,
        ]
    )


def _gravity_terms(q, params):
    """The g terms of Eq. (10), on the left-hand side, (7,)."""
    eps, th1, th2, eta1, eta2 = _angles(*(q[i] for i in range(ANGLES.start, ANGLES.stop)))
    m1, m2, m3, b, l1, l2, g = params.m1, params.m2, params.m3, params.b, params.l1, params.l2, params.g
    s = params.L / 2
    zero = jnp.zeros_like(q[State.EPS])
    return stack(
        [
            zero,
            (m1 + m2 + m3) * g + zero,
            -s * m1 * g * cos(eps) + s * m2 * g * cos(eps),
            -m1 * g * l1 * sin(th1),
            -m2 * g * l2 * sin(th2),
            -m1 * g * b * sin(eta1),
            -m2 * g * b * sin(eta2),
        ]
    )


def generalized_thrust(q, control, params: Params):
    """Q1..Q7 of Eq. (9), (7,)."""
    eps, th1, th2, eta1, eta2 = _angles(*(q[i] for i in range(ANGLES.start, ANGLES.stop)))
    P1, P2 = control[Control.P1], control[Control.P2]
    lam1, lam2 = _angles(control[Control.LAMBDA1], control[Control.LAMBDA2])
    s, hub = params.L / 2, params.a + params.b
    return stack(
        [
            -P1 * sin(eta1 + lam1) - P2 * sin(eta2 + lam2),
            P1 * cos(eta1 + lam1) + P2 * cos(eta2 + lam2),
            -s * P1 * cos(eta1 + lam1 - eps) + s * P2 * cos(eta2 + lam2 - eps),
            P1 * params.l1 * sin(eta1 + lam1 - th1),
            P2 * params.l2 * sin(eta2 + lam2 - th2),
            hub * P1 * sin(lam1),
            hub * P2 * sin(lam2),
        ]
    )


def _drag_terms(q, qdot, params, wind_speed):
    """The f terms of Eq. (A1), moved to the right-hand side, (7,)."""
    eps, th1, th2, eta1, eta2 = _angles(*(q[i] for i in range(ANGLES.start, ANGLES.stop)))
    dx, dy, deps, dth1, dth2, deta1, deta2 = (qdot[i] for i in range(7))
    b, l1, l2 = params.b, params.l1, params.l2
    s = params.L / 2
    v_uah1 = jnp.stack(
        [
            dx + s * sin(eps) * deps - l1 * cos(th1) * dth1 - b * cos(eta1) * deta1,
            dy - s * cos(eps) * deps - l1 * sin(th1) * dth1 - b * sin(eta1) * deta1,
        ]
    )
    v_uah2 = jnp.stack(
        [
            dx - s * sin(eps) * deps - l2 * cos(th2) * dth2 - b * cos(eta2) * deta2,
            dy + s * cos(eps) * deps - l2 * sin(th2) * dth2 - b * sin(eta2) * deta2,
        ]
    )
    v_load = jnp.stack([dx, dy])
    f1x, f1y = drag_force(airspeed(v_uah1, wind_speed), params.Cd, params.rho, params.S1)
    f2x, f2y = drag_force(airspeed(v_uah2, wind_speed), params.Cd, params.rho, params.S2)
    fsx, fsy = drag_force(airspeed(v_load, wind_speed), params.Cd, params.rho, params.S3)
    return stack(
        [
            f1x + f2x + fsx,
            f1y + f2y + fsy,
            s * ((f1x - f2x) * sin(eps) + (f2y - f1y) * cos(eps)),
            -l1 * (f1x * cos(th1) + f1y * sin(th1)),
            -l2 * (f2x * cos(th2) + f2y * sin(th2)),
            -b * (f1x * cos(eta1) + f1y * sin(eta1)),
            -b * (f2x * cos(eta2) + f2y * sin(eta2)),
        ]
    )


def right_hand_side(state, control, params: Params, wind_speed=None):
    """h(q, qdot, u) (7,) of M qddot = h, from Eq. (10) (or A1 when wind_speed is a number)."""
    q, qdot = state[COORDINATES], state[RATES]
    h = generalized_thrust(q, control, params) - _gravity_terms(q, params) - _velocity_terms(q, qdot, params)
    if wind_speed is not None:
        h = h + _drag_terms(q, qdot, params, wind_speed)
    return h


def state_derivative(state, control, params: Params, wind_speed=None):
    """d state / dt from the hand-expanded equations, (14,)."""
    qddot = jnp.linalg.solve(
        mass_matrix(state[COORDINATES], params), right_hand_side(state, control, params, wind_speed)
    )
    return jnp.concatenate([state[RATES], qddot])
