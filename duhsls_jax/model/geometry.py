"""Body and rotor-hub positions of the DUH-SLS as functions of q (paper Eq. 2 and 6).

Generalized coordinates, in this order:
q = [x_s, y_s, eps, theta1, theta2, eta1, eta2] (m, m, rad, rad, rad, rad, rad).
Inertial frame: x to the right, y up, angles counter-clockwise (docs: model.md).

This module is the whole geometry of the model: `dynamics` builds the mass
matrix, the velocity-product terms and the generalized forces from the
Jacobians of these positions, so extending the model means changing this file.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax.numpy as jnp

from .params import Params

NUM_COORDINATES = 7
NUM_STATES = 14
NUM_CONTROLS = 4

COORDINATE_NAMES = ("x_s", "y_s", "eps", "theta1", "theta2", "eta1", "eta2")
STATE_NAMES = COORDINATE_NAMES + tuple(name + "_dot" for name in COORDINATE_NAMES)
CONTROL_NAMES = ("P1", "P2", "lambda1", "lambda2")


class State(enum.IntEnum):
    """Index of each entry of the state X = [q, q_dot], shape (14,); `name.lower()` is in `STATE_NAMES`."""

    X_S = 0  # load centroid x, m
    Y_S = 1  # load centroid y, m
    EPS = 2  # load pitch, rad
    THETA1 = 3  # cable 1 angle from the vertical, rad
    THETA2 = 4  # cable 2 angle from the vertical, rad
    ETA1 = 5  # UAH1 pitch, rad
    ETA2 = 6  # UAH2 pitch, rad
    X_S_DOT = 7  # m/s
    Y_S_DOT = 8  # m/s
    EPS_DOT = 9  # rad/s
    THETA1_DOT = 10  # rad/s
    THETA2_DOT = 11  # rad/s
    ETA1_DOT = 12  # rad/s
    ETA2_DOT = 13  # rad/s


class Control(enum.IntEnum):
    """Index of each entry of the control u, shape (4,); `name.lower()` is its `CONTROL_NAMES` entry."""

    P1 = 0  # UAH1 rotor thrust, N
    P2 = 1  # UAH2 rotor thrust, N
    LAMBDA1 = 2  # UAH1 thrust angle, rad
    LAMBDA2 = 3  # UAH2 thrust angle, rad


# Groups of state entries (index the last axis: `states[:, ANGLES]`).
POSITION = slice(State.X_S.value, State.Y_S + 1)  # load centroid (x_s, y_s), m
ANGLES = slice(State.EPS.value, State.ETA2 + 1)  # eps, theta1, theta2, eta1, eta2, rad
COORDINATES = slice(State.X_S.value, NUM_COORDINATES)  # q
RATES = slice(NUM_COORDINATES, NUM_STATES)  # q_dot
# Groups of control entries.
THRUSTS = slice(Control.P1.value, Control.P2 + 1)  # P1, P2, N
THRUST_ANGLES = slice(Control.LAMBDA1.value, Control.LAMBDA2 + 1)  # lambda1, lambda2, rad


class Coordinates(NamedTuple):
    """The seven generalized coordinates, unpacked from q (shape (7,))."""

    x_s: jnp.ndarray  # load centroid x, m
    y_s: jnp.ndarray  # load centroid y, m
    eps: jnp.ndarray  # load pitch, rad
    theta1: jnp.ndarray  # cable 1 angle from the vertical, rad
    theta2: jnp.ndarray  # cable 2 angle from the vertical, rad
    eta1: jnp.ndarray  # UAH1 pitch, rad
    eta2: jnp.ndarray  # UAH2 pitch, rad


class BodyPositions(NamedTuple):
    """Inertial positions (each shape (2,), m) of the points the model uses."""

    uah1: jnp.ndarray  # UAH1 centroid o_B
    uah2: jnp.ndarray  # UAH2 centroid o_C
    load: jnp.ndarray  # load centroid o_D
    hub1: jnp.ndarray  # UAH1 rotor hub (xi1, xi2), where P1 acts
    hub2: jnp.ndarray  # UAH2 rotor hub (xi3, xi4), where P2 acts


def unpack(q) -> Coordinates:
    """Split q (shape (7,)) into named coordinates."""
    return Coordinates(*(q[i] for i in range(NUM_COORDINATES)))


def _helicopter_point(end, cable_length, theta, height, eta):
    """A point `height` above a helicopter's cable attachment (body up-axis (-sin eta, cos eta))."""
    return end + jnp.stack(
        [
            -cable_length * jnp.sin(theta) - height * jnp.sin(eta),
            cable_length * jnp.cos(theta) + height * jnp.cos(eta),
        ]
    )


def body_positions(q, params: Params) -> BodyPositions:
    """Positions of both helicopter centroids, the load centroid and both rotor hubs.

    Args:
        q: generalized coordinates, shape (7,).
        params: model parameters.

    Returns:
        BodyPositions, each entry shape (2,), m.
    """
    c = unpack(q)
    half_rod = 0.5 * params.L * jnp.stack([jnp.cos(c.eps), jnp.sin(c.eps)])
    load = jnp.stack([c.x_s, c.y_s])
    end1, end2 = load - half_rod, load + half_rod
    hub_height = params.a + params.b
    return BodyPositions(
        uah1=_helicopter_point(end1, params.l1, c.theta1, params.b, c.eta1),
        uah2=_helicopter_point(end2, params.l2, c.theta2, params.b, c.eta2),
        load=load,
        hub1=_helicopter_point(end1, params.l1, c.theta1, hub_height, c.eta1),
        hub2=_helicopter_point(end2, params.l2, c.theta2, hub_height, c.eta2),
    )


def rotor_hubs(q, params: Params):
    """Rotor-hub coordinates (xi1, xi2, xi3, xi4) of Eq. (6), shape (4,), m."""
    p = body_positions(q, params)
    return jnp.concatenate([p.hub1, p.hub2])
