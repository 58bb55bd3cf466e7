"""The LMC (Lyapunov method controller) of paper Section 3.3, Eq. (29)-(32), with its signs restored.

The law commands a force vector at each rotor hub, a spring to the commanded
hub position with linear (and, vertically, cubic) damping on the hub velocity
plus the weight that helicopter carries in hover:

  w_x1 = -k1 (xi1 - xi1c) - C1 xi1dot
  w_y1 = (m1 + m3/2) g - k3 (xi2 - xi2c) - C3 xi2dot - C4 xi2dot^3
  w_x2 = -k2 (xi3 - xi3c) - C2 xi3dot
  w_y2 = (m2 + m3/2) g - k4 (xi4 - xi4c) - C5 xi4dot - C6 xi4dot^3

with (xi1, xi2) = rotor hub 1 (x, y) and (xi3, xi4) = rotor hub 2 (x, y), as
in Eq. (6) and `geometry.rotor_hubs`. The thrust then realises that force:
P_i = sqrt(w_xi^2 + w_yi^2) and, since the thrust is
P_i (-sin(lambda_i + eta_i), cos(lambda_i + eta_i)) (Eq. 7,
`dynamics.thrust_vectors`), lambda_i = atan2(-w_xi, w_yi) - eta_i. The
paper's arctan(-w1/w3) is the same angle while w3 > 0.

Reading of the paper's indices. Eq. (31)-(32) name the forces w1..w4 with
w1, w3 for UAH1 and w2, w4 for UAH2 (P1 = sqrt(w1^2 + w3^2)), w3 and w4 the
vertical ones (they carry the gravity compensation and the cubic damping),
but write xi1, xi2, xi3, xi4 inside w1, w2, w3, w4. Inside Eq. (30)-(32) the
xi are therefore numbered (hub1 x, hub2 x, hub1 y, hub2 y), not as in Eq. (6).
Read physically, the gains map to the paper's names as

  paper k1, C1        -> UAH1 horizontal (hub1 x, our xi1)
  paper k2, C2        -> UAH2 horizontal (hub2 x, our xi3)
  paper k3, C3, C4    -> UAH1 vertical   (hub1 y, our xi2), C4 cubic
  paper k4, C5, C6    -> UAH2 vertical   (hub2 y, our xi4), C6 cubic

and `LMCGains` keeps the paper's names with that meaning.

Lyapunov function. Without wind the thrusts are the only non-conservative
forces, so d(T + U)/dt is their power, F1 . d(hub1)/dt + F2 . d(hub2)/dt.
With F_i = w_i and a fixed hub command,

  V = T + U - (m1 + m3/2) g xi2 - (m2 + m3/2) g xi4 + 1/2 sum_i k_i (xi_i - xi_ic)^2 + V0

has dV/dt = -C1 xi1dot^2 - C2 xi3dot^2 - C3 xi2dot^2 - C4 xi2dot^4
- C5 xi4dot^2 - C6 xi4dot^4 <= 0: Eq. (30) in the paper's xi numbering. The
shaped potential U - (m1 + m3/2) g xi2 - (m2 + m3/2) g xi4 + V0 equals

  m1 g a (1 - cos eta1) + m2 g a (1 - cos eta2)
  + m3/2 g [l1 (1 - cos th1) + l2 (1 - cos th2) + (a + b)(2 - cos eta1 - cos eta2)]

with V0 = g [(m1 + m2) a + m3/2 (l1 + l2 + 2 (a + b))], so V >= 0 and V = 0
exactly at rest in the commanded level configuration. This is the paper's
V = T + V1 + V2 (Eq. 29) with V1 = g [m1 (y_B - y_s) + m2 (y_C - y_s)], the
helicopters' potential energy relative to the load ("always positive"): V2's
gravity terms (m_i + m3/2) g [l_i (1 - cos th_i) + (a + b)(1 - cos eta_i)
+ L/2 (1 -+ sin eps)] are (m_i + m3/2) g (l_i + a + b + L/2 - (xi_y,i - y_s)),
and V1 plus them is the shaped potential above, up to a constant. (With
model.md's geometry the UAH1 term reads L/2 (1 + sin eps) and the UAH2 one
L/2 (1 - sin eps); the paper prints the opposite signs.)

Hub command. xi^c are the rotor hubs of the commanded configuration: the load
at (x_s^c, y_s^c), the commanded swing angles theta1^c, theta2^c, and
eps = eta1 = eta2 = 0. Because the shaped potential pulls the swing angles to
zero, a non-zero swing command is only met part of the way: with the default
gains, tracking condition 2 (theta1^c = 10 deg, theta2^c = -10 deg) holds
theta1 between 3.1 and 4.5 deg after 25 s (the paper's LMC: 5.6 to 6.4 deg).

The paper gives no gains; `LMCGains()` defaults were tuned on the hover case
against the quadratic cost that scores the other controllers (see
`studies.lmc_gains.tune_lmc_gains`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..model.dynamics import energy
from ..model.geometry import COORDINATES, NUM_STATES, RATES, State, rotor_hubs
from ..model.params import Params


class LMCGains(NamedTuple):
    """Gains of the LMC law (Eq. 32), named as in the paper (module doc gives the mapping).

    The paper gives none. Defaults: `tune_lmc_gains()` on the Table 4 hover run
    (Ts = 0.01 s, RK4, 30 s, no wind), equal gains for both helicopters,
    minimising the cost that scores the other controllers, `cost.total_cost`
    with `paper_weights()` (paper Q and R, F = Q) and u_ref = the hover
    control, over the applied (saturated) controls: a 768-point log grid
    (best 3.510e6 at k_x = 100, k_y = 100, C_x = 300, C_y = 300, C_y3 = 30)
    then 60 Adam steps on the log-gains through `simulate`; the result,
    rounded to 3 digits as below, scores J = 3.371e6. Adam from three other
    starts ends within 0.02 % of that with the same k and C (the cubic C_y3
    is barely identified: 6 to 53 all score alike).
    """

    k1: float = 99.0  # UAH1 horizontal hub stiffness, N/m
    k2: float = 99.0  # UAH2 horizontal hub stiffness, N/m
    k3: float = 131.0  # UAH1 vertical hub stiffness, N/m
    k4: float = 131.0  # UAH2 vertical hub stiffness, N/m
    C1: float = 414.0  # UAH1 horizontal damping, N s/m
    C2: float = 414.0  # UAH2 horizontal damping, N s/m
    C3: float = 387.0  # UAH1 vertical damping, N s/m
    C4: float = 51.4  # UAH1 vertical cubic damping, N s^3/m^3
    C5: float = 387.0  # UAH2 vertical damping, N s/m
    C6: float = 51.4  # UAH2 vertical cubic damping, N s^3/m^3

    @classmethod
    def symmetric(cls, k_x, k_y, C_x, C_y, C_y3) -> LMCGains:
        """The same gains for both helicopters: stiffness k_x, k_y (N/m), damping C_x, C_y
        (N s/m) and vertical cubic damping C_y3 (N s^3/m^3)."""
        return cls(k1=k_x, k2=k_x, k3=k_y, k4=k_y, C1=C_x, C2=C_x, C3=C_y, C4=C_y3, C5=C_y, C6=C_y3)

    def stiffness(self):
        """(4,) hub stiffnesses in xi order (hub1 x, hub1 y, hub2 x, hub2 y), N/m."""
        return jnp.stack([self.k1, self.k3, self.k2, self.k4])

    def damping(self):
        """(4,) linear hub damping in xi order, N s/m."""
        return jnp.stack([self.C1, self.C3, self.C2, self.C5])

    def cubic_damping(self):
        """(4,) cubic hub damping in xi order (zero horizontally), N s^3/m^3."""
        return jnp.stack([0.0 * self.C4, self.C4, 0.0 * self.C6, self.C6])


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda leaf: jnp.asarray(leaf, dtype), tree)


def commanded_configuration(reference_state, dtype=None):
    """q^c (7,) whose rotor hubs are the hub command: reference load position and swing
    angles, eps = eta1 = eta2 = 0.

    Args:
        reference_state: (14,) or (7,) commanded state X^c (m, rad).
        dtype: output dtype; default that of `reference_state`.
    """
    reference_state = jnp.asarray(reference_state, dtype)
    keep = jnp.array([1, 1, 0, 1, 1, 0, 0], reference_state.dtype)
    return keep * reference_state[COORDINATES]


def hub_command(reference_state, params: Params, dtype=None):
    """Commanded rotor hubs xi^c = (xi1c, xi2c, xi3c, xi4c) (4,), m, of a reference state (14,)."""
    return rotor_hubs(commanded_configuration(reference_state, dtype), params)


def hub_command_velocity(reference_state, params: Params, dtype=None):
    """d xi^c/dt (4,), m/s: the hub command's velocity along the reference rates (14,)."""
    reference_state = jnp.asarray(reference_state, dtype)
    q = commanded_configuration(reference_state)
    qdot = commanded_configuration(reference_state[RATES])
    return jax.jvp(lambda q_: rotor_hubs(q_, params), (q,), (qdot,))[1]


def _hubs_and_velocities(state, params):
    q, qdot = state[COORDINATES], state[RATES]
    return jax.jvp(lambda q_: rotor_hubs(q_, params), (q,), (qdot,))


def commanded_forces(state, gains: LMCGains, hub_command, params: Params, hub_command_velocity=None):
    """The hub force commands w (4,) = (w_x1, w_y1, w_x2, w_y2), N, of Eq. (32).

    In the paper's names these are (w1, w3, w2, w4).

    Args:
        state: (14,) measured state.
        gains: LMC gains.
        hub_command: xi^c (4,), m.
        params: model parameters (masses, g, geometry).
        hub_command_velocity: None for the paper's law (damping on the absolute
            hub velocity), or d xi^c/dt (4,) m/s to damp the velocity relative
            to the moving command instead.

    Returns:
        (4,) force commands, N, in xi order.
    """
    dtype = state.dtype
    gains = _cast(gains, dtype)
    hub, hub_velocity = _hubs_and_velocities(state, params)
    if hub_command_velocity is not None:
        hub_velocity = hub_velocity - jnp.asarray(hub_command_velocity, dtype)
    carried = jnp.stack([0.0, params.m1 + 0.5 * params.m3, 0.0, params.m2 + 0.5 * params.m3]) * params.g
    return (
        carried.astype(dtype)
        - gains.stiffness() * (hub - jnp.asarray(hub_command, dtype))
        - gains.damping() * hub_velocity
        - gains.cubic_damping() * hub_velocity**3
    )


def forces_to_control(forces, state):
    """The control [P1, P2, lambda1, lambda2] (4,) whose thrust vectors are the hub forces (4,).

    P_i = |w_i| (N), lambda_i = atan2(-w_xi, w_yi) - eta_i (rad); not saturated.
    """
    eta1, eta2 = state[State.ETA1], state[State.ETA2]
    w_x1, w_y1, w_x2, w_y2 = forces[0], forces[1], forces[2], forces[3]
    return jnp.stack([
        jnp.sqrt(w_x1**2 + w_y1**2),
        jnp.sqrt(w_x2**2 + w_y2**2),
        jnp.arctan2(-w_x1, w_y1) - eta1,
        jnp.arctan2(-w_x2, w_y2) - eta2,
    ])


def lmc_control(state, gains: LMCGains, hub_command, params: Params, hub_command_velocity=None):
    """The LMC law (Eq. 31-32): control (4,) [P1 (N), P2 (N), lambda1 (rad), lambda2 (rad)].

    Unsaturated; `simulate` clips it to the actuator limits. Arguments as
    `commanded_forces`. Follows the dtype of `state`.
    """
    forces = commanded_forces(state, gains, hub_command, params, hub_command_velocity)
    return forces_to_control(forces, state)


def _policy(gains, reference, params, k, t, state):
    return lmc_control(state, gains, hub_command(reference[k], params, state.dtype), params)


def _policy_relative(gains, reference, params, k, t, state):
    command = reference[k]
    return lmc_control(
        state, gains, hub_command(command, params, state.dtype), params,
        hub_command_velocity(command, params, state.dtype),
    )


def lmc_policy(gains: LMCGains, reference, params: Params, *, damp_relative_velocity: bool = False):
    """The LMC as a `simulate` policy `(k, t, state) -> control`, a `jax.tree_util.Partial`.

    Args:
        gains: LMC gains (traced data: changing them does not recompile).
        reference: (N + 1, 14) commanded states X^c_k; row k gives the hub
            command at step k (load position and swing angles, see module doc).
        params: the controller's model parameters (masses for the gravity
            compensation, geometry for the hubs).
        damp_relative_velocity: False (default) is the paper's law, damping the
            absolute hub velocity, which lags a moving command; True damps the
            hub velocity relative to the command's velocity (from the
            reference rates), a tracking variant the paper does not use.

    Returns:
        A pytree policy for `simulate`.

    Examples:
        >>> import duhsls_jax as dj, jax.numpy as jnp
        >>> from duhsls_jax.lyapunov import LMCGains, lmc_policy
        >>> from duhsls_jax.simulation import simulate
        >>> p = dj.Params()
        >>> reference = jnp.tile(dj.hover_state(15.0, 5.0), (3001, 1))
        >>> run = simulate(lmc_policy(LMCGains(), reference, p), dj.hover_state(5.0, 10.0), p, steps=3000)
    """
    reference = jnp.asarray(reference)
    if reference.ndim != 2 or reference.shape[1] != NUM_STATES:
        raise ValueError(f"reference must have shape (N + 1, {NUM_STATES}), got {reference.shape}")
    fn = _policy_relative if damp_relative_velocity else _policy
    return jax.tree_util.Partial(fn, gains, reference, params)


def lyapunov_offset(params: Params):
    """V0 = g [(m1 + m2) a + m3/2 (l1 + l2 + 2 (a + b))], J: makes V >= 0 with V = 0 at the command."""
    return params.g * ((params.m1 + params.m2) * params.a
                       + 0.5 * params.m3 * (params.l1 + params.l2 + 2.0 * (params.a + params.b)))


def lyapunov_function(state, gains: LMCGains, hub_command, params: Params):
    """The LMC's Lyapunov function V (J) at `state` (14,) for a fixed hub command xi^c (4,), m.

    V = T + U - (m1 + m3/2) g xi2 - (m2 + m3/2) g xi4 + 1/2 sum k (xi - xi^c)^2 + V0
    (module doc). Along the unsaturated closed loop without wind,
    dV/dt = `lyapunov_rate` <= 0.
    """
    dtype = state.dtype
    gains = _cast(gains, dtype)
    kinetic, potential = energy(state, params)
    hub = rotor_hubs(state[COORDINATES], params)
    carried = jnp.stack([params.m1 + 0.5 * params.m3, params.m2 + 0.5 * params.m3]) * params.g
    shaped = potential - carried.astype(dtype) @ hub[jnp.array([1, 3])] + lyapunov_offset(params)
    spring = 0.5 * jnp.sum(gains.stiffness() * (hub - jnp.asarray(hub_command, dtype)) ** 2)
    return kinetic + shaped + spring


def lyapunov_rate(state, gains: LMCGains, params: Params):
    """The closed-loop dV/dt (W) predicted by Eq. (30): -sum C xidot^2 - C4 xi2dot^4 - C6 xi4dot^4.

    Exact for the unsaturated law with a fixed command and no wind.
    """
    gains = _cast(gains, state.dtype)
    _, hub_velocity = _hubs_and_velocities(state, params)
    return -jnp.sum(gains.damping() * hub_velocity**2 + gains.cubic_damping() * hub_velocity**4)
