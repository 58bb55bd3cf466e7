"""The hover problem through CasADi's Opti and Ipopt, by multiple shooting.

Decision variables X (14, N + 1) and U (4, N); equality constraints
X_0 = initial state and X_{k+1} = RK4(X_k, U_k) for every k; the control limits
as simple bounds on U (Opti states them as constraints, `detect_simple_bounds`
hands them to Ipopt as variable bounds); the same cost as `problem.cost`. The
model is the one `numpy_ilqr` uses (`model_terms`), evaluated on CasADi
symbols, and Ipopt gets exact second derivatives from CasADi.

CasADi is an optional dependency (`pip install duhsls_jax[casadi]`): this
module imports without it and `solve_casadi_ipopt` imports it when called.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from .numpy_ilqr import lqr_rollout, model_terms, rollout
from .problem import HoverProblem, cost


@dataclasses.dataclass(frozen=True, eq=False)
class IpoptResult:
    """What `solve_casadi_ipopt` returns."""

    states: np.ndarray  # (N + 1, 14) the X of the NLP solution
    controls: np.ndarray  # (N, 4) the U of the NLP solution, N and rad
    cost: float  # problem.cost of a NumPy RK4 rollout of `controls` from the initial state
    nlp_objective: float  # Ipopt's objective at the solution (same J on the shooting states)
    max_defect: float  # max |X_{k+1} - RK4(X_k, U_k)| at the solution
    iterations: int  # Ipopt iterations
    return_status: str  # Ipopt's return status, e.g. "Solve_Succeeded"
    success: bool  # Ipopt reported success
    setup_time: float  # s, building the symbolic NLP (Opti, the RK4 map)
    solve_time: float  # s, wall time of opti.solve() (solver construction + Ipopt)
    ipopt_time: float  # s, Ipopt's own wall time as CasADi reports it (t_wall_total), nan if absent


def casadi_state_derivative(params: dict[str, float], ts: float | None = None):
    """The model as CasADi Functions: `f(x, u) -> xdot`, and with `ts`, also `step(x, u) -> x_next` (RK4).

    Args:
        params: parameters with the keys of `Params.to_dict()`, SI.
        ts: sampling time, s; None for no step function.

    Returns:
        f, or (f, step) when ts is given; both SX Functions of x (14,) and u (4,).
    """
    import casadi as ca

    x, u = ca.SX.sym("x", 14), ca.SX.sym("u", 4)
    rows, h = model_terms(
        [x[i] for i in range(7)],
        [x[7 + i] for i in range(7)],
        [u[i] for i in range(4)],
        params,
        ca.sin,
        ca.cos,
    )
    mass = ca.vertcat(*[ca.horzcat(*row) for row in rows])
    qddot = ca.solve(mass, ca.vertcat(*h))
    f = ca.Function("duhsls_f", [x, u], [ca.vertcat(x[7:], qddot)], ["x", "u"], ["xdot"])
    if ts is None:
        return f
    k1 = f(x, u)
    k2 = f(x + 0.5 * ts * k1, u)
    k3 = f(x + 0.5 * ts * k2, u)
    k4 = f(x + ts * k3, u)
    x_next = x + (ts / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("duhsls_rk4", [x, u], [x_next], ["x", "u"], ["x_next"])
    return f, step


def solve_casadi_ipopt(
    problem: HoverProblem,
    initial_controls=None,
    *,
    tolerance: float = 1e-8,
    max_iterations: int = 3000,
    ipopt_options: dict | None = None,
) -> IpoptResult:
    """Solve the hover problem with Ipopt (multiple shooting, exact Hessian, MUMPS).

    Args:
        problem: the hover problem.
        initial_controls: (N, 4) initial guess; the LQR rollout (`lqr_rollout`)
            if None. The states are initialised with its NumPy RK4 rollout.
        tolerance: Ipopt's `tol`.
        max_iterations: Ipopt's `max_iter`.
        ipopt_options: more Ipopt options (override the defaults here).

    Returns:
        IpoptResult. A failed solve is returned (with `success` False and the
        last iterate), not raised.
    """
    import casadi as ca

    n = problem.horizon_steps
    if initial_controls is None:
        initial_states, initial_controls = lqr_rollout(problem)
    else:
        initial_controls = np.clip(
            np.asarray(initial_controls, float), problem.control_lower, problem.control_upper
        )
        initial_states = rollout(problem.initial_state, initial_controls, problem)

    t0 = time.perf_counter()
    _, step = casadi_state_derivative(problem.params, problem.ts)
    opti = ca.Opti()
    X, U = opti.variable(14, n + 1), opti.variable(4, n)
    opti.subject_to(X[:, 0] == problem.initial_state)
    opti.subject_to(X[:, 1:] == step.map(n)(X[:, :-1], U))
    opti.subject_to(
        opti.bounded(ca.repmat(problem.control_lower, 1, n), U, ca.repmat(problem.control_upper, 1, n))
    )
    dX = X - ca.repmat(problem.target_state, 1, n + 1)
    dU = U - ca.repmat(problem.reference_control, 1, n)
    objective = 0.5 * (
        ca.dot(dX[:, :n], ca.mtimes(problem.Q, dX[:, :n]))
        + ca.dot(dU, ca.mtimes(problem.R, dU))
        + ca.dot(dX[:, n], ca.mtimes(problem.F, dX[:, n]))
    )
    opti.minimize(objective)
    opti.set_initial(X, initial_states.T)
    opti.set_initial(U, initial_controls.T)
    options = {"print_level": 0, "sb": "yes", "tol": tolerance, "max_iter": max_iterations}
    options.update(ipopt_options or {})
    opti.solver("ipopt", {"print_time": False, "record_time": True, "detect_simple_bounds": True}, options)
    setup_time = time.perf_counter() - t0

    t1 = time.perf_counter()
    try:
        solution = opti.solve()
    except RuntimeError:  # Ipopt did not succeed: report the last iterate
        solution = opti.debug
    solve_time = time.perf_counter() - t1

    stats = solution.stats()
    states = np.asarray(solution.value(X)).T.reshape(n + 1, 14)
    controls = np.asarray(solution.value(U)).T.reshape(n, 4)
    defects = np.asarray(step.map(n)(states[:-1].T, controls.T)).T - states[1:]
    replay = rollout(problem.initial_state, controls, problem)
    return IpoptResult(
        states=states,
        controls=controls,
        cost=cost(replay, controls, problem),
        nlp_objective=float(solution.value(objective)),
        max_defect=float(np.max(np.abs(defects))),
        iterations=int(stats.get("iter_count", -1)),
        return_status=str(stats.get("return_status", "unknown")),
        success=bool(stats.get("success", False)),
        setup_time=setup_time,
        solve_time=solve_time,
        ipopt_time=float(stats.get("t_wall_total", np.nan)),
    )
