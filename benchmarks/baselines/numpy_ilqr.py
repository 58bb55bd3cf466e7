"""A plain NumPy iLQR for the hover problem: the baseline the JAX solver is timed against.

Written the way a port of the paper's MATLAB would look, on purpose:

- its own NumPy model (the hand-expanded Eq. 10 with the signs restored,
  docs/model.md; no wind), independent of JAX;
- Python loops over time in the rollout and in the backward pass;
- Jacobians of the RK4 step by central finite differences. The 2 x 18
  perturbed points of one time step go through the model as one NumPy batch
  (a column-by-column loop would only add interpreter overhead, and that would
  make the baseline a straw man);
- a standard backward Riccati pass in Q-function form, with
  Levenberg-Marquardt regularisation mu I on Quu;
- a forward pass with the nonlinear rollout and a backtracking line search on
  alpha in {1, 1/2, ..., 1/1024} that accepts the first step that lowers J;
- control limits by clipping the control in the forward pass. This is the
  simple treatment: the backward pass does not know about the limits, so at a
  saturated control the step is a projected one, not a box-constrained
  (e.g. Tassa et al. 2014) solution.

The initial guess is a control sequence (N, 4); `lqr_rollout` provides one from
a stabilising infinite-horizon LQR at the hover (the open-loop hover is
unstable, so constant hover thrust is a poor start on long horizons).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping

import numpy as np

from .problem import HoverProblem, cost

_FD_RELATIVE_STEP = 6e-6  # ~ (machine eps)^(1/3), the usual central-difference step


def model_terms(q, qdot, control, p: Mapping[str, float], sin: Callable, cos: Callable):
    """The mass matrix M(q) and right-hand side h(q, qdot, u) of M qddot = h, no wind.

    Written once for every backend: `sin` and `cos` come from `math` (Python
    floats), `numpy` (arrays, any leading batch shape) or `casadi` (symbols).
    Rows are in q order (x_s, y_s, eps, theta1, theta2, eta1, eta2); the y_s row
    uses cos(theta2), cos(eta2) (the paper prints sin).

    Args:
        q: sequence of the 7 coordinates.
        qdot: sequence of the 7 rates.
        control: sequence [P1, P2, lambda1, lambda2], N and rad.
        p: parameters with the keys of `Params.to_dict()`, SI.
        sin, cos: the trigonometric functions of the backend.

    Returns:
        (rows, h): M as 7 rows of 7 entries, h as 7 entries (entries may be floats).
    """
    _, _, eps, th1, th2, eta1, eta2 = q
    _, _, deps, dth1, dth2, deta1, deta2 = qdot
    P1, P2, lam1, lam2 = control
    m1, m2, m3, b, l1, l2, g = p["m1"], p["m2"], p["m3"], p["b"], p["l1"], p["l2"], p["g"]
    s, hub = 0.5 * p["L"], p["a"] + p["b"]
    total = m1 + m2 + m3

    se, ce = sin(eps), cos(eps)
    st1, ct1, st2, ct2 = sin(th1), cos(th1), sin(th2), cos(th2)
    sn1, cn1, sn2, cn2 = sin(eta1), cos(eta1), sin(eta2), cos(eta2)
    s1e, c1e = sin(th1 - eps), cos(th1 - eps)  # theta1 - eps
    s2e, c2e = sin(th2 - eps), cos(th2 - eps)
    sn1e, cn1e = sin(eta1 - eps), cos(eta1 - eps)  # eta1 - eps
    sn2e, cn2e = sin(eta2 - eps), cos(eta2 - eps)
    sn1t, cn1t = sin(eta1 - th1), cos(eta1 - th1)  # eta1 - theta1
    sn2t, cn2t = sin(eta2 - th2), cos(eta2 - th2)
    d1, d2 = eta1 + lam1, eta2 + lam2  # thrust directions

    # fmt: off
    rows = [
        [total, 0.0, s * (m1 - m2) * se, -m1 * l1 * ct1, -m2 * l2 * ct2, -m1 * b * cn1, -m2 * b * cn2],
        [0.0, total, s * (m2 - m1) * ce, -m1 * l1 * st1, -m2 * l2 * st2, -m1 * b * sn1, -m2 * b * sn2],
        [s * (m1 - m2) * se, s * (m2 - m1) * ce, s * s * (m1 + m2) + p["I3"],
         s * m1 * l1 * s1e, -s * m2 * l2 * s2e, s * m1 * b * sn1e, -s * m2 * b * sn2e],
        [-m1 * l1 * ct1, -m1 * l1 * st1, s * m1 * l1 * s1e, m1 * l1 * l1, 0.0, m1 * b * l1 * cn1t, 0.0],
        [-m2 * l2 * ct2, -m2 * l2 * st2, -s * m2 * l2 * s2e, 0.0, m2 * l2 * l2, 0.0, m2 * b * l2 * cn2t],
        [-m1 * b * cn1, -m1 * b * sn1, s * m1 * b * sn1e, m1 * b * l1 * cn1t, 0.0,
         p["I1"] + m1 * b * b, 0.0],
        [-m2 * b * cn2, -m2 * b * sn2, -s * m2 * b * sn2e, 0.0, m2 * b * l2 * cn2t, 0.0,
         p["I2"] + m2 * b * b],
    ]
    # fmt: on
    deps2, dth12, dth22, deta12, deta22 = deps * deps, dth1 * dth1, dth2 * dth2, deta1 * deta1, deta2 * deta2
    velocity = [
        m1 * (s * deps2 * ce + l1 * dth12 * st1 + b * deta12 * sn1)
        + m2 * (-s * deps2 * ce + l2 * dth22 * st2 + b * deta22 * sn2),
        m1 * (s * deps2 * se - l1 * dth12 * ct1 - b * deta12 * cn1)
        + m2 * (-s * deps2 * se - l2 * dth22 * ct2 - b * deta22 * cn2),
        s * m1 * l1 * c1e * dth12
        + s * m1 * b * cn1e * deta12
        - s * m2 * l2 * c2e * dth22
        - s * m2 * b * cn2e * deta22,
        -s * m1 * l1 * deps2 * c1e - m1 * b * l1 * sn1t * deta12,
        s * m2 * l2 * deps2 * c2e - m2 * b * l2 * sn2t * deta22,
        -s * m1 * b * deps2 * cn1e + m1 * b * l1 * sn1t * dth12,
        s * m2 * b * cn2e * deps2 + m2 * b * l2 * sn2t * dth22,
    ]
    gravity = [
        0.0,
        total * g,
        s * g * (m2 - m1) * ce,
        -m1 * g * l1 * st1,
        -m2 * g * l2 * st2,
        -m1 * g * b * sn1,
        -m2 * g * b * sn2,
    ]
    thrust = [
        -P1 * sin(d1) - P2 * sin(d2),
        P1 * cos(d1) + P2 * cos(d2),
        -s * P1 * cos(d1 - eps) + s * P2 * cos(d2 - eps),
        P1 * l1 * sin(d1 - th1),
        P2 * l2 * sin(d2 - th2),
        hub * P1 * sin(lam1),
        hub * P2 * sin(lam2),
    ]
    h = [thrust[i] - gravity[i] - velocity[i] for i in range(7)]
    return rows, h


def numpy_state_derivative(state, control, params_dict: Mapping[str, float]) -> np.ndarray:
    """d state / dt of the DUH-SLS in NumPy (no wind), batched over leading axes.

    Args:
        state: (..., 14) [q, qdot], m, rad, m/s, rad/s.
        control: (..., 4) [P1, P2, lambda1, lambda2], N and rad; broadcast against state.
        params_dict: parameters with the keys of `Params.to_dict()`, SI.

    Returns:
        (..., 14) time derivative [qdot, qddot].
    """
    state, control = np.asarray(state, float), np.asarray(control, float)
    shape = np.broadcast_shapes(state.shape[:-1], control.shape[:-1])
    rows, h = model_terms(
        [state[..., i] for i in range(7)],
        [state[..., 7 + i] for i in range(7)],
        [control[..., i] for i in range(4)],
        params_dict,
        np.sin,
        np.cos,
    )
    mass = np.stack([np.stack([np.broadcast_to(v, shape) for v in row], -1) for row in rows], -2)
    rhs = np.stack([np.broadcast_to(v, shape) for v in h], -1)
    qddot = np.linalg.solve(mass, rhs[..., None])[..., 0]
    return np.concatenate([np.broadcast_to(state[..., 7:], shape + (7,)), qddot], -1)


def state_derivative_point(state: np.ndarray, control: np.ndarray, p) -> np.ndarray:
    """`numpy_state_derivative` for one (14,) state, on Python floats (much less overhead)."""
    x, u = state.tolist(), control.tolist()
    rows, h = model_terms(x[:7], x[7:], u, p, math.sin, math.cos)
    return np.concatenate([state[7:], np.linalg.solve(np.array(rows), np.array(h))])


def rk4_step(state, control, ts: float, params_dict: Mapping[str, float]) -> np.ndarray:
    """One classical RK4 step of length ts (s), control held; batched like `numpy_state_derivative`."""
    state, control = np.asarray(state, float), np.asarray(control, float)
    f = state_derivative_point if state.shape == (14,) and control.shape == (4,) else numpy_state_derivative
    k1 = f(state, control, params_dict)
    k2 = f(state + 0.5 * ts * k1, control, params_dict)
    k3 = f(state + 0.5 * ts * k2, control, params_dict)
    k4 = f(state + ts * k3, control, params_dict)
    return state + (ts / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout(initial_state, controls, problem: HoverProblem) -> np.ndarray:
    """Open-loop RK4 rollout, a Python loop over time: states (N + 1, 14)."""
    controls = np.asarray(controls, float)
    states = np.empty((controls.shape[0] + 1, 14))
    states[0] = initial_state
    for k, u in enumerate(controls):
        states[k + 1] = rk4_step(states[k], u, problem.ts, problem.params)
    return states


def step_jacobians(state, control, problem: HoverProblem) -> tuple[np.ndarray, np.ndarray]:
    """A = d X_{k+1} / d X_k (14, 14) and B = d X_{k+1} / d u_k (14, 4), central differences.

    The step for entry j is 6e-6 max(1, |z_j|) in that entry's own unit, so
    thrusts (~5e3 N) and angles (~0.1 rad) are both perturbed sensibly.
    """
    z = np.concatenate([state, control])
    h = _FD_RELATIVE_STEP * np.maximum(1.0, np.abs(z))
    perturbed = z + np.concatenate([np.diag(h), -np.diag(h)])  # (36, 18)
    nxt = rk4_step(perturbed[:, :14], perturbed[:, 14:], problem.ts, problem.params)
    jacobian = ((nxt[:18] - nxt[18:]) / (2.0 * h)[:, None]).T  # (14, 18)
    return jacobian[:, :14], jacobian[:, 14:]


def lqr_gain(problem: HoverProblem, *, tolerance: float = 1e-10, max_iterations: int = 200_000):
    """Infinite-horizon discrete LQR at the hover, by iterating the Riccati equation.

    Linearises the RK4 step at (Xc, u_ref) (an equilibrium: the model does not
    depend on x_s, y_s) and iterates P <- Q + A'P(A - BK), K = (R + B'PB)^-1 B'PA
    from P = Q until max |dP| <= tolerance max |P|.

    Returns:
        K (4, 14) and P (14, 14).

    Raises:
        RuntimeError: the iteration did not converge.
    """
    A, B = step_jacobians(problem.target_state, problem.reference_control, problem)
    Q, R = problem.Q, problem.R
    P = Q.copy()
    for _ in range(max_iterations):
        BtP = B.T @ P
        K = np.linalg.solve(R + BtP @ B, BtP @ A)
        P_next = Q + A.T @ P @ (A - B @ K)
        P_next = 0.5 * (P_next + P_next.T)
        if np.max(np.abs(P_next - P)) <= tolerance * np.max(np.abs(P_next)):
            return K, P_next
        P = P_next
    raise RuntimeError(f"the discrete Riccati iteration did not converge in {max_iterations} iterations")


def lqr_rollout(problem: HoverProblem, K: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Closed loop u = clip(u_ref - K (x - Xc)) from the initial state, on the nonlinear RK4 model.

    Returns:
        states (N + 1, 14) and controls (N, 4): the controls are the iLQR's
        (and Ipopt's) initial guess.
    """
    if K is None:
        K, _ = lqr_gain(problem)
    states = np.empty((problem.horizon_steps + 1, 14))
    controls = np.empty((problem.horizon_steps, 4))
    states[0] = problem.initial_state
    for k in range(problem.horizon_steps):
        u = problem.reference_control - K @ (states[k] - problem.target_state)
        controls[k] = np.clip(u, problem.control_lower, problem.control_upper)
        states[k + 1] = rk4_step(states[k], controls[k], problem.ts, problem.params)
    return states, controls


@dataclasses.dataclass(frozen=True, eq=False)
class ILQRResult:
    """What `ilqr` returns. Times are wall-clock seconds of each accepted-or-final iteration."""

    states: np.ndarray  # (N + 1, 14) optimised trajectory
    controls: np.ndarray  # (N, 4) optimised controls, within the limits
    cost: float  # J of (states, controls)
    cost_history: np.ndarray  # (accepted steps + 1,) J of the initial guess, then after each accepted step
    iterations: int  # iterations run (each: Jacobians, backward pass(es), forward pass(es))
    converged: bool  # relative cost decrease fell below the tolerance
    status: str  # "converged", "max_iterations" or "no_descent" (line search failed at max mu)
    jacobian_time: np.ndarray  # (iterations,) s, finite-difference Jacobians
    backward_time: np.ndarray  # (iterations,) s, Riccati passes (with regularisation retries)
    forward_time: np.ndarray  # (iterations,) s, rollouts of the line search and their costs
    regularisation: np.ndarray  # (iterations,) mu on Quu at the end of each iteration

    @property
    def iteration_time(self) -> np.ndarray:
        """(iterations,) total seconds per iteration."""
        return self.jacobian_time + self.backward_time + self.forward_time


def _backward_pass(states, controls, A, B, problem: HoverProblem, mu: float):
    """Riccati recursion in Q-function form; returns the feedforward k (N, 4) and feedback K (N, 4, 14).

    Raises:
        np.linalg.LinAlgError: Quu + mu I is not positive definite at some step.
    """
    n = controls.shape[0]
    Q, R, F = problem.Q, problem.R, problem.F
    Vx = F @ (states[-1] - problem.target_state)
    Vxx = F.copy()
    feedforward = np.empty((n, 4))
    feedback = np.empty((n, 4, 14))
    regulariser = mu * np.eye(4)
    for k in range(n - 1, -1, -1):
        Ak, Bk = A[k], B[k]
        Qx = Q @ (states[k] - problem.target_state) + Ak.T @ Vx
        Qu = R @ (controls[k] - problem.reference_control) + Bk.T @ Vx
        VxxA, VxxB = Vxx @ Ak, Vxx @ Bk
        Qxx = Q + Ak.T @ VxxA
        Quu = R + Bk.T @ VxxB
        Qux = Bk.T @ VxxA
        chol = np.linalg.cholesky(Quu + regulariser)
        gains = -np.linalg.solve(chol.T, np.linalg.solve(chol, np.column_stack([Qu, Qux])))
        kk, KK = gains[:, 0], gains[:, 1:]
        feedforward[k], feedback[k] = kk, KK
        Vx = Qx + KK.T @ Quu @ kk + KK.T @ Qu + Qux.T @ kk
        Vxx = Qxx + KK.T @ Quu @ KK + KK.T @ Qux + Qux.T @ KK
        Vxx = 0.5 * (Vxx + Vxx.T)
    return feedforward, feedback


def _forward_pass(states, controls, feedforward, feedback, alpha, problem: HoverProblem):
    """Nonlinear rollout of u = clip(u_k + alpha k_k + K_k (x - x_k))."""
    new_states = np.empty_like(states)
    new_controls = np.empty_like(controls)
    new_states[0] = states[0]
    lower, upper, ts, p = problem.control_lower, problem.control_upper, problem.ts, problem.params
    for k in range(controls.shape[0]):
        u = controls[k] + alpha * feedforward[k] + feedback[k] @ (new_states[k] - states[k])
        new_controls[k] = np.clip(u, lower, upper)
        new_states[k + 1] = rk4_step(new_states[k], new_controls[k], ts, p)
        if not np.all(np.isfinite(new_states[k + 1])):
            return new_states, new_controls, math.inf
    return new_states, new_controls, cost(new_states, new_controls, problem)


def ilqr(
    problem: HoverProblem,
    initial_controls,
    *,
    max_iterations: int = 200,
    tolerance: float = 1e-6,
    mu_initial: float = 1e-6,
    mu_min: float = 1e-8,
    mu_max: float = 1e10,
    mu_factor: float = 10.0,
    line_search_steps: int = 11,
) -> ILQRResult:
    """iLQR with finite-difference Jacobians, clipping for the control limits.

    Stops when an accepted step lowers J by less than `tolerance` relative to
    J, after `max_iterations`, or when no step size lowers J even at mu_max.
    With clipping, "converged" can also mean stalled against the limits: once
    many controls saturate, full steps stop lowering J, mu grows, and the
    steps shrink until they pass the tolerance.

    Args:
        problem: the hover problem.
        initial_controls: (N, 4) initial guess, N and rad (clipped to the limits).
        max_iterations: cap on iterations.
        tolerance: relative cost decrease below which the solver has converged.
        mu_initial, mu_min, mu_max, mu_factor: Levenberg-Marquardt schedule on
            Quu (mu is divided by mu_factor after an accepted step and
            multiplied by it after a failed backward or forward pass).
        line_search_steps: alpha runs over 1, 1/2, ..., 2^-(line_search_steps - 1).

    Returns:
        ILQRResult.
    """
    controls = np.asarray(initial_controls, float)
    if controls.shape != (problem.horizon_steps, 4):
        raise ValueError(f"initial_controls must be ({problem.horizon_steps}, 4), got {controls.shape}")
    controls = np.clip(controls, problem.control_lower, problem.control_upper)
    states = rollout(problem.initial_state, controls, problem)
    J = cost(states, controls, problem)
    history, times, mus = [J], [], []
    alphas = 0.5 ** np.arange(line_search_steps)
    mu, status = mu_initial, "max_iterations"
    n = problem.horizon_steps

    for _ in range(max_iterations):
        t0 = time.perf_counter()
        A, B = np.empty((n, 14, 14)), np.empty((n, 14, 4))
        for k in range(n):
            A[k], B[k] = step_jacobians(states[k], controls[k], problem)
        t_jac = time.perf_counter() - t0
        t_back = t_fwd = 0.0
        accepted = False
        while mu <= mu_max:
            t1 = time.perf_counter()
            try:
                kk, KK = _backward_pass(states, controls, A, B, problem, mu)
            except np.linalg.LinAlgError:
                t_back += time.perf_counter() - t1
                mu *= mu_factor
                continue
            t2 = time.perf_counter()
            t_back += t2 - t1
            for alpha in alphas:
                new_states, new_controls, J_new = _forward_pass(states, controls, kk, KK, alpha, problem)
                if J_new < J:
                    accepted = True
                    break
            t_fwd += time.perf_counter() - t2
            if accepted:
                mu = max(mu / mu_factor, mu_min)
                break
            mu *= mu_factor
        times.append((t_jac, t_back, t_fwd))
        mus.append(mu)
        if not accepted:
            status = "no_descent"
            break
        relative_decrease = (J - J_new) / J
        states, controls, J = new_states, new_controls, J_new
        history.append(J)
        if relative_decrease < tolerance:
            status = "converged"
            break

    split = np.array(times).reshape(-1, 3)
    return ILQRResult(
        states=states,
        controls=controls,
        cost=J,
        cost_history=np.array(history),
        iterations=len(times),
        converged=status == "converged",
        status=status,
        jacobian_time=split[:, 0],
        backward_time=split[:, 1],
        forward_time=split[:, 2],
        regularisation=np.array(mus),
    )
