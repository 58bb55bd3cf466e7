"""The iLQR design as a differentiable function of its problem: KKT, shooting and unrolled gradients.

`design(problem, config, gradient=..., initial=...)` solves the problem and
returns what the online law needs (states, controls, gains) and the solver
status, differentiable w.r.t. every array field of `problem` (weights,
initial state, reference, control reference, control limits, the design
model's params such as the payload mass m3), three ways:

- "implicit" (default): `kkt.optimal_trajectory`, the normal solver forward,
  and in reverse one time-varying LQR solve on the KKT system at the optimum
  (states, controls and costates as variables, the dynamics as equality
  constraints, the active limits fixed): exact at the optimum, and stable on
  the paper's 50 s horizons because every backward recursion is a Riccati
  one (`kkt` module doc);
- "shooting": `optimal_controls`, the controls alone as variables, rolled
  out open-loop; the implicit function theorem on grad_u J = 0 solved by
  conjugate gradients. It needs the open-loop rollout, whose round-off grows
  by e^(0.81 t): inaccurate beyond a few seconds (docs/tuning.md);
- "unrolled": `ILQRConfig(differentiable=True, max_iterations=K)` and plain
  reverse mode through K iterations.

The gains are recomputed by one differentiable backward pass at the optimum
(`_gains_at`), so the paths differ only in how dX*/dtheta and du*/dtheta (and,
under "implicit", the linearisation A*, B* the gains are computed from) are
obtained. A solve that did not converge gives NaN cotangents under
"implicit" and "shooting" (the status is in the `Design`), or under
"implicit" with `unverified="gauss_newton"` the Gauss-Newton KKT system's
(an approximation, for tuning where no stationary point is reached); the
unrolled path differentiates its K iterations whatever they reached.

Inputs are checked whatever is traced: shapes and the problem's sampling
time (`ILQRProblem.ts`, static metadata) against the config's at trace
time; the rules that depend on values (finite inputs, symmetric PSD
weights, ordered limits, a payload the model can hover) raise a ValueError
on concrete values and, on traced ones, make every output and every
cotangent NaN with the status INVALID_INPUT or INFEASIBLE (`input_defects`).
Under `jax.experimental.checkify.checkify` the same rules raise with a
message naming the input (`checkify.debug_check`: free otherwise).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...model.discretisation import linearize, rollout
from ...validation import check_real_number, check_sampling_time, check_solve_memory, is_concrete
from ..cost import total_cost
from ..lqr import riccati_backward
from .defects import defect_status, input_defects, nan_where
from .kkt import UNVERIFIED, design_status, free_controls, optimal_trajectory
from .smooth import smooth_guess, smooth_problem, squashed_controls_and_gains
from .solver import check_payload, initial_guess, solve_unchecked, validate_problem
from .types import ILQRConfig, ILQRProblem, InitialGuess, SolverStatus, open_loop_guess

GRADIENTS = ("implicit", "shooting", "unrolled")


class Design(NamedTuple):
    """A design: what `solver.ilqr_policy` needs (states, controls, gains) and the solver status."""

    states: jnp.ndarray  # X_opt (N + 1, 14)
    controls: jnp.ndarray  # u_opt (N, 4)
    gains: jnp.ndarray  # K (N, 4, 14) at the optimum
    status: jnp.ndarray  # a `SolverStatus` code: the solver's, or INVALID_INPUT, INFEASIBLE, UNVERIFIED
    kkt_residual: jnp.ndarray  # relative stationarity residual at the design ("implicit"; NaN: not checked)


def _stationarity(controls, problem: ILQRProblem, step):
    """grad_u J(u; problem), J the cost of the open-loop rollout of u: zero at the optimum on the free set."""
    def cost(u):
        states = rollout(step, problem.initial_state, u, problem.params)
        return total_cost(states, u, problem.reference, problem.control_ref, problem.weights)

    return jax.grad(cost)(controls)


def _gauss_newton_solve(A, B, weights, rhs, free):
    """G^{-1} rhs on the free set, G the Gauss-Newton Hessian of J (one LQR pass at the optimum)."""
    inf = jnp.full_like(rhs, jnp.inf)
    back = riccati_backward(
        A, B, jnp.zeros(A.shape[:2], A.dtype), -rhs, weights, jnp.zeros(A.shape[1], A.dtype),
        jnp.zeros((), A.dtype), jnp.where(free, -inf, 0.0), jnp.where(free, inf, 0.0),
    )

    def body(dx, inputs):
        A_k, B_k, K_k, k_k = inputs
        du = k_k + K_k @ dx
        return A_k @ dx + B_k @ du, du

    _, du = jax.lax.scan(body, jnp.zeros(A.shape[1], A.dtype), (A, B, back.K, back.k))
    return jnp.where(free, du, 0.0)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def optimal_controls(problem: ILQRProblem, initial, config: ILQRConfig):
    """u* by the normal iLQR solver, differentiable by single shooting (`gradient="shooting"`).

    Returns (controls (N, 4), status as the controls' dtype).

    Backward pass. At the optimum the free (unclamped) controls satisfy
    g(u*; theta) = grad_u J = 0, J the cost of the open-loop rollout of u;
    clamped ones have zero sensitivity. So du*/dtheta = -H^{-1} dg/dtheta on
    the free set, H the Hessian of J w.r.t. the free controls, and a
    cotangent u*-bar maps to theta-bar = -(d/dtheta)(g(u*; theta) . v) with
    H v = u*-bar (free set), solved by conjugate gradients with exact
    Hessian-vector products (`jax.jvp` of `jax.grad` through the rollout),
    preconditioned by the Gauss-Newton Hessian (one LQR pass). Every product
    goes through the open-loop rollout and its adjoint, which amplify
    round-off by e^(0.81 t) on this model: use "implicit" beyond a few
    seconds (docs/tuning.md measures where this path fails). A solve that
    did not converge gives NaN cotangents. `initial` gets a zero cotangent.
    """
    solution = solve_unchecked(problem, initial, dataclasses.replace(config, differentiable=False))
    return solution.controls, solution.status.astype(solution.controls.dtype)


def _optimal_controls_fwd(problem, initial, config):
    controls, status = optimal_controls(problem, initial, config)
    return (controls, status), (problem, initial, controls, status)


def _optimal_controls_bwd(config, residuals, cotangents):
    problem, initial, controls, status = residuals
    controls_bar, _ = cotangents
    step = config.step
    free = free_controls(problem, controls)
    states = rollout(step, problem.initial_state, controls, problem.params)
    A, B = linearize(step, states, controls, problem.params, chunk=config.linearize_chunk)
    g = functools.partial(_stationarity, problem=problem, step=step)

    def hvp(v):
        return jnp.where(free, jax.jvp(g, (controls,), (jnp.where(free, v, 0.0),))[1], 0.0)

    def precondition(r):
        return _gauss_newton_solve(A, B, problem.weights, r, free)

    w = jnp.where(free, controls_bar, 0.0)
    v, _ = jax.scipy.sparse.linalg.cg(hvp, w, M=precondition, tol=1e-12, maxiter=50)
    _, vjp = jax.vjp(lambda p: _stationarity(controls, p, step), problem)
    (problem_bar,) = vjp(-v)
    converged = jnp.round(status) == SolverStatus.CONVERGED
    problem_bar = jax.tree.map(lambda x: jnp.where(converged, x, jnp.nan), problem_bar)
    return problem_bar, jax.tree.map(jnp.zeros_like, initial)


optimal_controls.defvjp(_optimal_controls_fwd, _optimal_controls_bwd)


def _gains_at(problem: ILQRProblem, states, controls, A, B):
    """K (N, 4, 14) of one differentiable Gauss-Newton backward pass at (states, controls), mu = 0.

    A, B: the linearisation at (states, controls). The rows of clamped
    channels are zero (the box QP). Differentiated by plain reverse mode:
    the Riccati recursion's adjoint runs through its closed loop, which is
    stable.
    """
    Q, R, F = problem.weights
    low, high = (b.astype(controls.dtype) for b in (problem.control_lower, problem.control_upper))
    back = riccati_backward(
        A, B, (states[:-1] - problem.reference[:-1]) @ Q, (controls - problem.control_ref) @ R,
        problem.weights, F @ (states[-1] - problem.reference[-1]), jnp.zeros((), controls.dtype),
        low[None] - controls, high[None] - controls, differentiable=True,
    )
    return back.K


def _default_initial(problem: ILQRProblem, config: ILQRConfig):
    """The LQR guess (closed loop, with its gains) for the DUH-SLS, else the control reference (open loop)."""
    if config.dynamics is None:
        return initial_guess(problem, "lqr", config)
    return problem.control_ref


def design(problem: ILQRProblem, config: ILQRConfig, gradient: str = "implicit", *, initial=None,
           unverified: str = "nan", memory_limit_gb: float | None = None, smooth_limits=None) -> Design:
    """The iLQR design of `problem`, differentiable w.r.t. every array field of `problem`.

    Under `jax.jit`, make `config` and `gradient` static:
    `jax.jit(design, static_argnames=("config", "gradient"))(problem, config, initial=guess)`.

    Args:
        problem: weights, initial state, reference, params, ... (all may be traced).
        config: the solver settings ("robust" variant for "implicit"); under
            "unrolled" `max_iterations` is the number of unrolled iterations K.
            The gradients are as accurate as the solve: use a tight
            `tolerance` (1e-10 in the tests).
        gradient: "implicit" (KKT, `kkt.optimal_trajectory`), "shooting"
            (`optimal_controls`, short horizons only) or "unrolled".
        initial: where the solver starts: an `InitialGuess` (warm start from
            an earlier design: `InitialGuess.from_solution(d)`)
            or bare (N, 4) controls (replayed open-loop: short horizons only);
            None: the LQR guess (`initial_guess(problem, "lqr", config)`), or
            the control reference for a custom `config.dynamics`. No gradient
            flows through it.
        unverified: under "implicit", the cotangents of a design that is not
            a verified optimum (`kkt.is_verified`): "nan" (default) or
            "gauss_newton", the Gauss-Newton KKT system's (the dynamics'
            second derivatives dropped): an approximation for a descent
            direction where the solve reaches no stationary point, as on the
            50 s tracking problems (docs/tuning.md), never a derivative.
        memory_limit_gb: the most memory the solve's arrays may take, GB, as
            `solve`'s (a Python number: static under `jax.jit`).
        smooth_limits: None (the box-limited design) or a sharpness b > 0
            (may be traced): the control limits as a smooth squashing
            u = s(v) with corners 1 / b of each channel's range wide
            (`smooth` module doc), a design that is a differentiable map of
            the problem wherever it is a strict local minimum; it tends to the
            box-limited one as b grows. Or a tuple of increasing sharpnesses
            (e.g. (10, 30)): a continuation, each stage solved from the one
            before, the design the last's (a sharp squashing solved from the
            LQR guess directly stops far from an optimum; docs/solver.md).
            `initial` is then in u, as always.

    Returns:
        Design(states, controls, gains, status, kkt_residual). Check
        `status` (a `SolverStatus` code): under "implicit" and "shooting" a
        solve that did not end CONVERGED gives NaN cotangents for every
        field. Under "implicit" a converged design whose `kkt_residual`
        (`kkt.kkt_residual`) exceeds `kkt.kkt_tolerance` of its dtype (1e-6
        in float64) has the status UNVERIFIED and NaN cotangents (unless
        `unverified="gauss_newton"`): a solver that stopped far from the
        optimum, which the Newton polish could not finish, or float32
        round-off. A traced input that `validate_problem` would refuse
        (`input_defects`) gives NaN outputs and cotangents, and the status
        INVALID_INPUT, or INFEASIBLE for a payload above the hover limit.

    Raises:
        ValueError: an unknown gradient or `unverified`, a `config` that is not an
            `ILQRConfig`, or a problem `solve` refuses (`validate_problem`:
            shapes, finite values, ordered limits, PSD weights, a payload m3
            above the hover limit `max_payload` (named with both masses), the
            problem's ts against the config's, the memory limit). Shapes, ts
            and the memory limit are checked always (traced inputs too), the
            values where they are concrete. The memory limit, ts and the
            payload are checked before the default LQR guess is built.
    """
    if not isinstance(config, ILQRConfig):
        raise ValueError(f"config must be an ILQRConfig, not {type(config).__name__}: call "
                         "design(problem, config, gradient=..., initial=...)")
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient {gradient!r} is unknown: use one of {GRADIENTS}")
    if unverified not in UNVERIFIED or (unverified != "nan" and gradient != "implicit"):
        raise ValueError(f"unverified={unverified!r} is unknown or not for gradient={gradient!r}: use one of "
                         f"{UNVERIFIED} ('gauss_newton' under 'implicit' only)")
    step = config.step
    # From the arguments alone, before the LQR guess is built: a horizon beyond the memory limit or built
    # for another sampling time, or a payload the model cannot hover, is refused at once.
    steps = np.shape(problem.control_ref)[0]
    check_solve_memory(steps, problem.initial_state.dtype, memory_limit_gb)
    check_sampling_time(problem.ts, step.dt, steps)
    check_payload(problem)
    initial = _default_initial(problem, config) if initial is None else initial
    # Values where they are concrete; shapes always.
    validate_problem(problem, initial, config, memory_limit_gb=memory_limit_gb)
    invalid = infeasible = jnp.array(False)
    if not is_concrete(problem):  # and where they are traced, the same rules as a status
        invalid, infeasible = input_defects(problem)
        problem = nan_where(invalid | infeasible, problem)
    if smooth_limits is not None:
        smooth = _smooth_design(problem, config, gradient, initial, unverified, memory_limit_gb,
                                smooth_limits)
        return smooth._replace(status=defect_status(invalid, infeasible, smooth.status))
    initial = jax.lax.stop_gradient(initial)
    residual = jnp.full((), jnp.nan, problem.initial_state.dtype)
    if gradient == "implicit":
        states, controls, status, residual, A, B = optimal_trajectory(problem, initial, config, unverified)
        status = design_status(status, residual)
    else:
        if gradient == "shooting":
            controls, status = optimal_controls(problem, initial, config)
            states = rollout(step, problem.initial_state, controls, problem.params)
            status = jnp.round(status).astype(jnp.int32)
        else:
            unrolled = dataclasses.replace(config, differentiable=True)
            solution = solve_unchecked(problem, initial, unrolled)
            states, controls, status = solution.states, solution.controls, solution.status
        A, B = linearize(step, states, controls, problem.params)
    return Design(states, controls, _gains_at(problem, states, controls, A, B),
                  defect_status(invalid, infeasible, status), jax.lax.stop_gradient(residual))



def sharpness_stages(smooth_limits) -> tuple:
    """`design`'s `smooth_limits` as its continuation's stages: a number, or increasing positive numbers.

    Raises:
        ValueError: an empty sequence, a concrete stage that is not a positive
            number, or concrete stages that do not increase (each named).
    """
    stages = tuple(smooth_limits) if isinstance(smooth_limits, (tuple, list)) else (smooth_limits,)
    if not stages:
        raise ValueError("smooth_limits = () holds no sharpness: pass a number or increasing numbers")
    for b in stages:
        if is_concrete(b):
            check_real_number("smooth_limits", b, positive=True)
    for earlier, later in zip(stages, stages[1:]):
        if is_concrete(earlier) and is_concrete(later) and not float(earlier) < float(later):
            raise ValueError(f"smooth_limits = {stages!r} must increase: a continuation sharpens the "
                             f"squashing, {float(earlier)!r} then {float(later)!r}")
    return stages


def _smooth_design(problem, config, gradient, initial, unverified, memory_limit_gb, smooth_limits) -> Design:
    """`design` with `smooth_limits`: the squashed problem in v designed, its law mapped back to u.

    Each stage but the last is a solve of the squashed problem at its
    sharpness (no polish, no gradient), warm-starting the next.
    """
    *earlier, sharpness = sharpness_stages(smooth_limits)
    guess = initial if isinstance(initial, InitialGuess) else open_loop_guess(problem, initial)
    for stage in earlier:  # no gradient flows through a warm start
        guess = _smooth_stage(*jax.lax.stop_gradient((problem, guess, stage)), config)
    squashed, squashed_config = smooth_problem(problem, config, sharpness)
    inner = design(squashed, squashed_config, gradient, initial=smooth_guess(problem, sharpness, guess),
                   unverified=unverified, memory_limit_gb=memory_limit_gb)
    controls, gains = squashed_controls_and_gains(problem, sharpness, inner.controls, inner.gains)
    return inner._replace(controls=controls, gains=gains)


def _smooth_stage(problem, guess: InitialGuess, sharpness, config) -> InitialGuess:
    """One stage of the continuation: the squashed problem solved from `guess`, as a guess in u."""
    squashed, squashed_config = smooth_problem(problem, config, sharpness)
    solution = solve_unchecked(squashed, smooth_guess(problem, sharpness, guess), squashed_config)
    controls, gains = squashed_controls_and_gains(problem, sharpness, solution.controls, solution.gains)
    return InitialGuess(controls, solution.states, gains)
