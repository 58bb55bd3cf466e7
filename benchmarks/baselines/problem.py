"""The paper's hover problem as plain NumPy data, shared by the baseline solvers.

State (14,) [x_s, y_s, eps, theta1, theta2, eta1, eta2, and their rates] (m, rad,
m/s, rad/s); control (4,) [P1, P2, lambda1, lambda2] (N, rad). The dynamics are
one RK4 step of the continuous model (no wind) with the control held over the
sampling time Ts. The cost is

    J = 1/2 (X_N - Xc)' F (X_N - Xc)
        + 1/2 sum_{k=0}^{N-1} [(X_k - Xc)' Q (X_k - Xc) + (u_k - u_ref)' R (u_k - u_ref)]

with the defaults below: the paper's Tables 3 and 4 where it gives values,
our choices (F = Q, Ts = 0.01 s) where it does not.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from duhsls_jax.model.params import Params

DEG = math.pi / 180.0

# fmt: off
STATE_WEIGHTS = (102.0, 305.0, 510.0, 510.0, 8200.0, 8200.0, 8200.0,
                 250.0, 500.0, 5100.0, 5150.0, 5000.0, 5000.0, 5000.0)  # diag(Q)
# fmt: on
CONTROL_WEIGHTS = (0.01, 0.01, 0.001, 0.001)  # diag(R), per N^2 and per rad^2


@dataclasses.dataclass(frozen=True, eq=False)
class HoverProblem:
    """A finite-horizon tracking problem for the DUH-SLS, all NumPy float64."""

    horizon_steps: int  # N, number of control steps
    ts: float  # sampling time Ts, s
    params: dict[str, float]  # model parameters (Params().to_dict() keys), SI
    initial_state: np.ndarray  # X_0, (14,)
    target_state: np.ndarray  # Xc, (14,), constant over the horizon
    reference_control: np.ndarray  # u_ref, (4,): the hover control, N and rad
    Q: np.ndarray  # (14, 14) stage state weight
    R: np.ndarray  # (4, 4) control weight
    F: np.ndarray  # (14, 14) terminal state weight
    control_lower: np.ndarray  # (4,) [P_min, P_min, lambda_min, lambda_min], N and rad
    control_upper: np.ndarray  # (4,) [P_max, P_max, lambda_max, lambda_max], N and rad


def hover_problem(horizon_steps: int, ts: float = 0.01, params: Params | None = None) -> HoverProblem:
    """The hover problem: from the Table 4 state to the load at (15, 5) m, level and at rest.

    Args:
        horizon_steps: N, the number of control steps (the horizon is N * ts s).
        ts: sampling time, s.
        params: model parameters; `Params()` (Table 3) by default.

    Returns:
        HoverProblem with the initial state x_s = 5 m, y_s = 10 m, eps = 10 deg,
        theta1 = 10 deg, theta2 = -10 deg, eta1 = 5 deg, eta2 = -5 deg, rates 0;
        target (15, 5, 0, ..., 0); u_ref = [(m1 + m3/2) g, (m2 + m3/2) g, 0, 0];
        Q, R as in `STATE_WEIGHTS`, `CONTROL_WEIGHTS`, and F = Q.
    """
    if int(horizon_steps) != horizon_steps or horizon_steps < 1:
        raise ValueError(f"horizon_steps = {horizon_steps!r} must be a whole number >= 1")
    if not ts > 0:
        raise ValueError(f"ts = {ts!r} must be > 0")
    p = (params or Params()).to_dict()
    initial_state = np.zeros(14)
    initial_state[:7] = [5.0, 10.0, 10 * DEG, 10 * DEG, -10 * DEG, 5 * DEG, -5 * DEG]
    target_state = np.zeros(14)
    target_state[:2] = [15.0, 5.0]
    half_load = 0.5 * p["m3"]
    reference_control = np.array([(p["m1"] + half_load) * p["g"], (p["m2"] + half_load) * p["g"], 0.0, 0.0])
    Q = np.diag(STATE_WEIGHTS)
    return HoverProblem(
        horizon_steps=int(horizon_steps),
        ts=float(ts),
        params=p,
        initial_state=initial_state,
        target_state=target_state,
        reference_control=reference_control,
        Q=Q,
        R=np.diag(CONTROL_WEIGHTS),
        F=Q.copy(),
        control_lower=np.array([p["thrust_min"]] * 2 + [p["thrust_angle_min"]] * 2),
        control_upper=np.array([p["thrust_max"]] * 2 + [p["thrust_angle_max"]] * 2),
    )


def cost(states: np.ndarray, controls: np.ndarray, problem: HoverProblem) -> float:
    """The tracking cost J of a trajectory.

    Args:
        states: (N + 1, 14), X_0 ... X_N.
        controls: (N, 4), u_0 ... u_{N-1}.
        problem: the problem whose weights and targets are used.

    Returns:
        J as a Python float (inf if the trajectory holds a non-finite value).
    """
    states, controls = np.asarray(states, float), np.asarray(controls, float)
    n = controls.shape[0]
    if states.shape != (n + 1, 14) or controls.shape != (n, 4):
        raise ValueError(f"states {states.shape} and controls {controls.shape} must be (N + 1, 14), (N, 4)")
    dx = states - problem.target_state
    du = controls - problem.reference_control
    stage = np.einsum("ki,ij,kj->", dx[:-1], problem.Q, dx[:-1]) + np.einsum("ki,ij,kj->", du, problem.R, du)
    terminal = dx[-1] @ problem.F @ dx[-1]
    total = 0.5 * (stage + terminal)
    return float(total) if np.isfinite(total) else math.inf
