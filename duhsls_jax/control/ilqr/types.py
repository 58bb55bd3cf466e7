"""The iLQR solver's data: the problem (Eq. 15), its settings, its status, its state and its result.

`solver` solves; these are what goes in and comes out (pytrees, and the
frozen, hashable `ILQRConfig` that shapes the compiled code). The public ones
are exported by `duhsls_jax.ilqr`; `open_loop_guess` and `SolverLoop` serve
the solver.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...model.discretisation import INTEGRATORS, LINEARIZE_CHUNK, Discretisation, model_step
from ...model.params import Params
from ...validation import check_count, check_real_number
from ..cost import CostWeights

VARIANTS = ("robust", "paper")


class SolverStatus(enum.IntEnum):
    """How a solve ended. The code is what `ILQRSolution.status` holds (an int array under `jit`).

    Each member has a `label` (lowercase name, as written to JSON beside the
    code) and a `message` for people.
    """

    CONVERGED = 0, "converged: the relative cost decrease and the predicted decrease fell below the tolerance"
    ITERATION_LIMIT = 1, "stopped at the iteration cap before the stopping test was met"
    DIVERGED = 2, "diverged: the cost, the trajectory or the gains are no longer finite"
    STALLED = 3, "stalled: no step lowered the cost even at the largest regularisation"
    INFEASIBLE = 4, "not solved: the design model cannot hover (payload above the thrust limit's hover limit)"
    INVALID_INPUT = 5, ("not solved: an input is not finite, a weight is not symmetric positive "
                        "semi-definite (R: definite) or a control limit is NaN or not below its upper limit "
                        "(found where the values are traced; concrete ones are refused with a ValueError)")
    UNVERIFIED = 6, ("converged, but the KKT residual after the Newton polish is above the tolerance of the "
                     "dtype (`kkt.kkt_tolerance`): not a verified optimum, no implicit gradient (NaN, or the "
                     "Gauss-Newton approximation under unverified='gauss_newton')")

    def __new__(cls, code: int, message: str):
        member = int.__new__(cls, code)
        member._value_ = code
        member.message = message
        return member

    @property
    def label(self) -> str:
        """The lowercase name ("converged", "iteration_limit", ...)."""
        return self.name.lower()

    def to_dict(self) -> dict:
        """{"status": label, "status_code": code, "status_message": message}, for JSON outputs."""
        return {"status": self.label, "status_code": int(self), "status_message": self.message}


def status_name(status) -> str:
    """The label of a status code (an int, a 0-d array or a `SolverStatus`)."""
    return SolverStatus(int(status)).label


class ILQRProblem(NamedTuple):
    """An optimal control problem of the form of Eq. (15)."""

    initial_state: jnp.ndarray  # X_1, (14,)
    reference: jnp.ndarray  # Xc_k, (N + 1, 14)
    control_ref: jnp.ndarray  # u_ref_k, (N, 4): hover control (default) or 0 (paper-literal)
    weights: CostWeights  # Q, R, F
    params: Params  # the design model's parameters (any pytree for custom `dynamics`)
    control_lower: jnp.ndarray  # (4,) control limits, N and rad (see `params.control_limits`); -inf: none
    control_upper: jnp.ndarray  # (4,); +inf: none
    ts: float | None = None  # the sampling time it was built for, s: static metadata, checked by `solve`


def _static_ts(ts):
    """`ILQRProblem.ts` as the pytree's metadata: a Python float (or None), never a traced leaf."""
    if ts is None:
        return None
    try:
        return float(ts)
    except (TypeError, jax.errors.ConcretizationTypeError) as error:
        raise TypeError(f"ILQRProblem.ts = {ts!r} must be a Python number or None: it is static metadata "
                        "(the horizon's sampling time, checked against the config's even under jit and grad)"
                        ) from error


# ts is metadata, not a leaf: under jit, vmap and grad it stays a number, so the check of the horizon's
# sampling time against the config's runs whatever is traced.
jax.tree_util.register_pytree_with_keys(
    ILQRProblem,
    lambda p: ([(jax.tree_util.GetAttrKey(f), getattr(p, f)) for f in ILQRProblem._fields[:-1]],
               _static_ts(p.ts)),
    lambda ts, children: ILQRProblem(*children, ts=ts),
    flatten_func=lambda p: (tuple(p)[:-1], _static_ts(p.ts)),
)


@dataclasses.dataclass(frozen=True)
class ILQRConfig:
    """Static solver settings (they shape the compiled code).

    Attributes:
        ts: sampling time Ts, s.
        integrator: "rk4" or "euler" (the paper's Eq. 13).
        variant: "robust" or "paper" (module doc).
        max_iterations: cap on backward/forward attempts.
        tolerance: stop when (J_old - J_new) / J_old < tolerance (Step 5).
        enforce_limits: box-constrained backward pass at the control limits.
        regularization_init, regularization_min, regularization_max: mu schedule.
        regularization_factor: mu is multiplied/divided by this on failure/success.
        line_search_steps: step sizes tried per iteration, halving: alpha0, alpha0 / 2, ...
        line_search_warm_start: alpha0 = the previous iteration's accepted
            alpha, doubled (at most 1) when it was accepted at the first
            trial; after a rejection, and when False, alpha0 = 1 (the
            classical schedule). On the hover problem the accepted alpha
            settles at 1/8, so the classical schedule spends four rollouts per
            iteration where the warm start spends one or two.
        armijo: accept when actual decrease >= armijo * expected decrease.
        dynamics: a custom discrete step `(state, control, t, params) -> next`
            with a `dt` attribute (e.g. a `Discretisation`); None means the
            DUH-SLS model at `ts` with `integrator`.
        differentiable: fixed-count loops throughout, so reverse-mode
            differentiation through `max_iterations` unrolled iterations works.
        control_curvature: add to Q_uu's diagonal the positive part of the
            dynamics' second derivatives along each control, weighted by the
            previous backward pass's V_x (`discretisation.control_curvature`,
            computed with the linearisation: `linearize(..., costates=...)`):
            the curvature that Gauss-Newton (the paper's iLQR) drops. On the
            hover problem it is the thrust angles' (about 3.8 at hover
            against R = 0.001): without it the full step overshoots and the
            accepted alpha settles at 1/8. It shapes the steps, never the
            optimality conditions. "robust" only, and not with `differentiable`
            (the unrolled solve for `jax.grad` is plain iLQR: the extra
            terms inside a reverse-mode graph would add to its long compile).
        curvature_after: the curvature is used from the iteration after the
            first accepted one that lowers J by less than this fraction (plain
            iLQR before; >= 1: from the second iteration, the first has no V_x).
            Far from the optimum V_x is large and the positive part alone
            over-damps the steps: from the hover or zero initial guess the
            solve then stalled at the iteration cap (J = 4.1e8 and 6.5e7
            against 3.04e6 at 10 s).
        stationarity_check: "converged" also needs the model's predicted
            decrease of the full step, relative to J, below `tolerance`: a
            small decrease from a short step (small alpha) is not taken for
            convergence. Without it (the paper's Step 5 alone, as in the
            "paper" variant) the Gauss-Newton solve of tracking condition 2
            (N = 5000) stops at 19 iterations 0.28 % above the cost it
            reaches later.
        active_set_polish: the Newton polish of `ilqr.design` ("implicit")
            also frees every clamped control whose limit's multiplier has the
            wrong sign by more than `active_set_margin` (relative to the
            largest |R (u - u_ref)|), so it ends on a KKT point of the
            box-limited problem rather than on the clamped set the solver's
            last rollout left, and the design is verified only where those
            multipliers have the right sign too (`kkt.newton_polish`,
            `kkt.kkt_residual(dual=True)`). It changes designs whose solve
            stopped with such a control (docs/solver.md, "Which optimum").
        active_set_margin: that margin; a multiplier within it is a tie, and
            the control stays clamped.
        polish_steps: the most Newton steps of `ilqr.design`'s polish
            ("implicit", `kkt.newton_polish`): at least two, more only while
            the KKT residual is above a tenth of its tolerance. None: 4
            (`kkt.NEWTON_STEPS`; 12 with `active_set_polish`); the smooth
            design takes at least `smooth.SMOOTH_POLISH_STEPS`.
        on_iteration: None, or a host function `f(attempt, cost, status)`
            called after every iteration (`jax.debug.callback`): progress of a
            long solve. It is part of the compiled code: a new function
            recompiles.
        linearize_chunk: time steps linearised together (vmapped) in one
            chunk of the horizon (`discretisation.linearize`). Larger chunks
            launch fewer kernels, smaller ones stay in cache: on the 2-core
            test machine 1024 (the default) is fastest for a solve that has
            both cores and 256 for one that has one core (each device of a
            sharded CPU sweep, which the Monte Carlo sets; docs/performance.md).
            It changes only the order of operations (round-off).
    """

    ts: float = 0.01
    integrator: str = "rk4"
    variant: str = "robust"
    max_iterations: int = 100
    tolerance: float = 1e-6
    enforce_limits: bool = True
    regularization_init: float = 0.0
    regularization_min: float = 1e-9
    regularization_max: float = 1e10
    regularization_factor: float = 10.0
    line_search_steps: int = 10
    line_search_warm_start: bool = True
    armijo: float = 1e-4
    dynamics: Discretisation | None = None
    differentiable: bool = False
    control_curvature: bool = True
    curvature_after: float = 1e-2
    stationarity_check: bool = True
    linearize_chunk: int = LINEARIZE_CHUNK
    active_set_polish: bool = False
    active_set_margin: float = 1e-8
    polish_steps: int | None = None
    on_iteration: Callable | None = None

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant {self.variant!r} is unknown: use one of {VARIANTS}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator {self.integrator!r} is unknown: use one of {INTEGRATORS}")
        for name in ("max_iterations", "line_search_steps", "linearize_chunk"):
            check_count(f"ILQRConfig.{name}", getattr(self, name))
        if self.polish_steps is not None:
            check_count("ILQRConfig.polish_steps", self.polish_steps)
        for name in ("ts", "tolerance", "curvature_after", "armijo", "regularization_min",
                     "regularization_max", "regularization_factor", "active_set_margin"):
            check_real_number(f"ILQRConfig.{name}", getattr(self, name), positive=True)
        check_real_number("ILQRConfig.regularization_init", self.regularization_init)
        if not self.regularization_factor > 1:
            raise ValueError(f"ILQRConfig.regularization_factor = {self.regularization_factor} must be > 1: "
                             "mu is multiplied by it after a failed step and divided after a good one")
        if not self.regularization_min <= self.regularization_max:
            raise ValueError(f"ILQRConfig.regularization_min = {self.regularization_min} must be <= "
                             f"regularization_max = {self.regularization_max}")
        if not 0 <= self.regularization_init <= self.regularization_max:
            raise ValueError(f"ILQRConfig.regularization_init = {self.regularization_init} must lie in "
                             f"[0, regularization_max = {self.regularization_max}]")
        if not self.armijo < 1:
            raise ValueError(f"ILQRConfig.armijo = {self.armijo} must lie in (0, 1)")

    @property
    def step(self) -> Discretisation:
        """The design model's discrete dynamics F_d (no wind)."""
        return self.dynamics or model_step(self.ts, self.integrator)

    @classmethod
    def gauss_newton(cls, **settings) -> ILQRConfig:
        """The paper's Gauss-Newton iLQR and Step 5 stop: no `control_curvature`, no `stationarity_check`.

        `settings` are the other fields (ts, tolerance, ...). Examples:
            >>> ILQRConfig.gauss_newton(ts=0.01).control_curvature
            False
        """
        return cls(control_curvature=False, stationarity_check=False, **settings)


class ILQRSolution(NamedTuple):
    """The result of `solve`; `status` is never hidden: check it."""

    states: jnp.ndarray  # X_opt, (N + 1, 14)
    controls: jnp.ndarray  # u_opt, (N, 4)
    gains: jnp.ndarray  # K_k, (N, 4, 14): du = K (x - x_opt), online law (the guess's before a backward pass)
    feedforward: jnp.ndarray  # k_k of the last backward pass, (N, 4)
    cost: jnp.ndarray  # J at the solution
    cost_history: jnp.ndarray  # (max_iterations + 1,): J after each attempt, padded with the last value
    iterations: jnp.ndarray  # accepted updates
    rollouts: jnp.ndarray  # nonlinear line-search rollouts tried, all iterations together (0 for "paper")
    status: jnp.ndarray  # a `SolverStatus` code
    regularization: jnp.ndarray  # final mu
    defect: jnp.ndarray  # max |X_{k+1} - F_d(X_k, u_k)|: > 0 for "paper", 0 for "robust" (a rollout)

    @property
    def solver_status(self) -> SolverStatus:
        """`status` as a `SolverStatus` (concrete solutions only, not under `jit`)."""
        return SolverStatus(int(self.status))


class InitialGuess(NamedTuple):
    """Where `solve` starts: the policy u_k = clip(controls_k + gains_k (x_k - states_k)), rolled out.

    The solver's first trajectory is this law flown on the design model from
    the problem's initial state. With zero gains it is the open-loop replay of
    `controls` (what `solve` does with a bare (N, 4) array). The open-loop
    DUH-SLS is unstable: replaying a closed loop's controls open-loop amplifies
    round-off (a relative 1e-15 change of the LQR controls takes the 50 s
    hover start from J = 3.27e6 to 8e8, the load tumbling), so a closed-loop
    guess keeps its gains and the replay stays on its trajectory.
    """

    controls: jnp.ndarray  # (N, 4) N and rad
    states: jnp.ndarray  # (N + 1, 14) the trajectory the gains act around
    gains: jnp.ndarray  # (N, 4, 14) du/dx of the guess's law (zero: open loop)

    @classmethod
    def from_solution(cls, solution) -> InitialGuess:
        """A warm start from an earlier solve's law: its controls, states and gains.

        `solution`: an `ILQRSolution`, a `Design` or anything with those three fields.
        """
        return cls(solution.controls, solution.states, solution.gains)


def open_loop_guess(problem: ILQRProblem, controls) -> InitialGuess:
    """A bare (N, 4) control sequence as an `InitialGuess`: zero gains, replayed open-loop."""
    controls = jnp.asarray(controls)
    n = controls.shape[0]
    states = jnp.broadcast_to(problem.initial_state, (n + 1,) + problem.initial_state.shape)
    return InitialGuess(controls, states.astype(controls.dtype),
                        jnp.zeros(controls.shape + problem.initial_state.shape, controls.dtype))



class SolverLoop(NamedTuple):
    """The solver's state between iterations (`solver.iteration` maps one to the next)."""

    states: jnp.ndarray  # (N + 1, 14) the accepted trajectory
    controls: jnp.ndarray  # (N, 4)
    gains: jnp.ndarray  # (N, 4, 14) K of the last successful backward pass (the guess's before)
    feedforward: jnp.ndarray  # (N, 4) k of the last successful backward pass
    cost: jnp.ndarray  # J of the accepted trajectory
    history: jnp.ndarray  # (max_iterations + 1,) J after each attempt
    attempt: jnp.ndarray  # iterations attempted
    accepted: jnp.ndarray  # iterations whose update was accepted
    rollouts: jnp.ndarray  # line-search rollouts tried
    alpha0: jnp.ndarray  # the next line search's first step size
    status: jnp.ndarray  # a `SolverStatus` code
    done: jnp.ndarray  # the loop ends
    mu: jnp.ndarray  # Levenberg-Marquardt regularisation of Q_uu
    value_gradient: jnp.ndarray  # (N, 14) V_x at steps 1..N of the last good backward pass (zero before)
    curvature_on: jnp.ndarray  # an accepted iteration has decreased J by less than `curvature_after`
