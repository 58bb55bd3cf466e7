"""The paper's experiments as data: initial states, commands and problems (Tables 4 and 7).

Settings the paper leaves open, and our defaults (stated beside every result):
Ts = 0.01 s, RK4, horizon 50 s (5000 steps), F = Q, u_ref = hover control.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from ..control.cost import CONTROL_REFERENCES, CostWeights, paper_weights
from ..control.ilqr import ILQRProblem
from ..model.dynamics import hover_control
from ..model.geometry import NUM_STATES, State
from ..model.params import DEG, Params, control_limits
from ..validation import horizon_steps

HOVER_COMMAND = (15.0, 5.0)  # m, Section 4.1
TRACKING_PERIOD = 50.0  # s: x = 12 sin(pi t / 25), y = 5 + 5 cos(pi t / 25)
DEFAULT_DURATION = 50.0  # s
DEFAULT_TS = 0.01  # s


def table4_state(dtype=None):
    """Hover initial state (Table 4): load at (5, 10) m, eps 10, theta 10/-10, eta 5/-5 deg."""
    values = [5.0, 10.0, 10 * DEG, 10 * DEG, -10 * DEG, 5 * DEG, -5 * DEG] + [0.0] * 7
    return jnp.asarray(values, dtype=dtype or jnp.result_type(float))


def table7_state(x_s0: float = 12.0, dtype=None):
    """Tracking initial state (Table 7): load at (x_s0, 10) m, all angles 0.

    The sign of x_s0 was lost in the text; the printed (12, 10) is the default.
    """
    values = [x_s0, 10.0] + [0.0] * 12
    return jnp.asarray(values, dtype=dtype or jnp.result_type(float))


def hover_reference(steps: int, command=HOVER_COMMAND, dtype=None):
    """Constant command Xc = (15, 5, 0, ..., 0), shape (steps + 1, 14)."""
    reference = jnp.zeros((steps + 1, NUM_STATES), dtype or jnp.result_type(float))
    return reference.at[:, State.X_S].set(command[0]).at[:, State.Y_S].set(command[1])


def ellipse_reference(steps: int, ts: float, condition: int = 1, dtype=None):
    """The ellipse of Section 4.2 with its velocities, and the swing commands.

    Condition 1: theta1c = theta2c = 0. Condition 2: theta1c = +10 deg,
    theta2c = -10 deg (the sign of theta2c was lost; -10 deg spreads the
    helicopters apart, the paper's stated purpose). Shape (steps + 1, 14).
    """
    if condition not in (1, 2):
        raise ValueError(f"tracking condition {condition!r} is unknown: use 1 or 2")
    dtype = dtype or jnp.result_type(float)
    t = ts * jnp.arange(steps + 1, dtype=dtype)
    w = 2.0 * math.pi / TRACKING_PERIOD
    reference = jnp.zeros((steps + 1, NUM_STATES), dtype)
    reference = reference.at[:, State.X_S].set(12.0 * jnp.sin(w * t))
    reference = reference.at[:, State.Y_S].set(5.0 + 5.0 * jnp.cos(w * t))
    reference = reference.at[:, State.X_S_DOT].set(12.0 * w * jnp.cos(w * t))
    reference = reference.at[:, State.Y_S_DOT].set(-5.0 * w * jnp.sin(w * t))
    if condition == 2:
        reference = reference.at[:, State.THETA1].set(10 * DEG).at[:, State.THETA2].set(-10 * DEG)
    return reference


def control_reference(steps: int, params: Params, kind: str = "hover", dtype=None):
    """u_ref (steps, 4): the hover control (default, a deviation cost) or zero (paper-literal)."""
    if kind not in CONTROL_REFERENCES:
        raise ValueError(f"control reference {kind!r} is unknown: use one of {CONTROL_REFERENCES}")
    u = hover_control(params, dtype)
    if kind == "zero":
        u = jnp.zeros_like(u)
    return jnp.tile(u, (steps, 1))


def _hover(steps: int, ts: float, dtype):
    return table4_state(dtype), hover_reference(steps, dtype=dtype)


def _tracking(condition: int):
    def build(steps: int, ts: float, dtype):
        return table7_state(dtype=dtype), ellipse_reference(steps, ts, condition, dtype)

    return build


# Each scenario: its name and `(steps, ts, dtype) -> (initial state (14,), reference (steps + 1, 14))`.
# A new scenario is one entry here; the CLI and the studies take their choices from this table.
SCENARIO_BUILDERS = {
    "hover": _hover,  # Table 4 start, the load commanded to (15, 5) m
    "tracking1": _tracking(1),  # Table 7 start, the ellipse of Section 4.2, condition 1
    "tracking2": _tracking(2),  # the same with the swing commands of condition 2
}
SCENARIOS = tuple(SCENARIO_BUILDERS)


def scenario_problem(
    name: str = "hover",
    *,
    duration: float = DEFAULT_DURATION,
    ts: float = DEFAULT_TS,
    params: Params | None = None,
    weights: CostWeights | None = None,
    control_ref: str = "hover",
    initial_state=None,
    dtype=None,
) -> ILQRProblem:
    """One of the problems of `SCENARIO_BUILDERS` (the paper's "hover", "tracking1", "tracking2").

    Raises:
        ValueError: an unknown scenario, ts <= 0 or a duration shorter than one step.
    """
    if name not in SCENARIO_BUILDERS:
        raise ValueError(f"scenario {name!r} is unknown: use one of {tuple(SCENARIO_BUILDERS)}")
    steps = horizon_steps(duration, ts)
    dtype = dtype or jnp.result_type(float)
    params = params or Params()
    weights = weights or paper_weights(dtype=dtype)
    x0, reference = SCENARIO_BUILDERS[name](steps, ts, dtype)
    if initial_state is not None:
        x0 = jnp.asarray(initial_state, dtype)
    u_ref = control_reference(steps, params, control_ref, dtype)
    return ILQRProblem(x0, reference, u_ref, weights, params, *control_limits(params, dtype), ts=ts)
