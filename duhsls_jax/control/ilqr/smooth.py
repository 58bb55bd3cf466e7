"""Control limits as a smooth squashing: a design that is a differentiable function of its problem everywhere.

The box-limited design (`ilqr.design`) is piecewise smooth: where a control
meets its limit the active set changes, and the map from the problem's data
to the design has a kink there (its derivative jumps). With
`design(..., smooth_limits=sharpness)` the controls are squashed instead,
u = s(v), and the solver optimises the unconstrained v:

    s(v) = v - softplus_b(v - upper) + softplus_b(lower - v),   b = sharpness / (upper - lower),
    softplus_b(z) = log(1 + exp(b z)) / b

per channel: smooth, strictly increasing, onto the open interval (lower,
upper), within log(2) / b of v inside the box, and the clip of v to the box as
the sharpness grows. The cost is charged on v, (v - u_ref)' R (v - u_ref), the
dynamics fly s(v): a v beyond a limit costs more and moves the plant no
further, so with s the clip the optimum v is inside the box and is the
box-limited optimum; for finite sharpness it is a nearby smooth problem with
no limits at all, whose optimum depends smoothly on the data wherever it is
a strict local minimum (the implicit function theorem with no active set).
A channel with an infinite limit is not squashed on that side (and where
one limit is infinite, b = sharpness per unit of the control).

The squashing lives in the vector field (`SquashedField`), so the
discretisation's chain rule through its stages and the KKT gradients run as
for any model; the limits and the sharpness are part of the params
(`SquashedParams`, traced: a continuation in the sharpness compiles once).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ...model.discretisation import Discretisation
from .kkt import polish_steps
from .types import ILQRConfig, ILQRProblem, InitialGuess

_INVERSE_BISECTIONS = 60  # `squash_inverse`: halves of the bracket, to round-off in float64
_INVERSE_REACH = 10.0  # `squash_inverse`'s bracket: the box widened by this many corner widths 1 / b
# The squashed problem's Newton polish: its corners bend the KKT system more than the box does. On the
# 3 s hover (Ts = 0.01 s), from the solve at tolerance 1e-9: b = 10, 4 steps leave a residual of 4.2e-7,
# 8 reach 4.5e-11; b = 30 warm-started from b = 10, 4 leave 1.2e-3, 16 reach 6.0e-11.
SMOOTH_POLISH_STEPS = 16


class SquashedParams(NamedTuple):
    """The params of a `SquashedField`: the model's own, the limits and the sharpness."""

    params: Any  # the model's params (`Params`, `WindyParams`, ...)
    lower: jnp.ndarray  # (m,) control limits, N and rad (-inf: none)
    upper: jnp.ndarray  # (m,) (+inf: none)
    sharpness: jnp.ndarray  # () b x (upper - lower): the squashing's corner, in units of the range


def _limits_like(v, lower, upper):
    """The limits (m,) with v's leading axes (..., m) (strict rank promotion)."""
    lower, upper = jnp.asarray(lower), jnp.asarray(upper)
    lead = (None,) * (jnp.ndim(v) - lower.ndim)
    return lower[lead], upper[lead]


def _rates(lower, upper, sharpness):
    span = upper - lower
    return sharpness / jnp.where(jnp.isfinite(span), span, 1.0)


def squash_and_slope(v, lower, upper, sharpness):
    """(s(v), ds/dv) elementwise (module doc); v (..., m), limits (m,).

    Beyond a limit s is written from that limit (softplus(z) - softplus(-z) = z),
    so it stays within the limits to round-off instead of losing digits to
    the cancellation of v against softplus(b (v - limit)) / b.
    """
    lower, upper = _limits_like(v, lower, upper)
    b = _rates(lower, upper, sharpness)
    has_lower, has_upper = jnp.isfinite(lower), jnp.isfinite(upper)
    low, high = jnp.where(has_lower, lower, 0.0), jnp.where(has_upper, upper, 0.0)  # finite in every branch
    from_upper = jnp.where(has_upper, jax.nn.softplus(b * (v - high)) / b, 0.0)
    from_lower = jnp.where(has_lower, jax.nn.softplus(b * (low - v)) / b, 0.0)
    beyond_upper = has_upper & (v > high)
    beyond_lower = has_lower & (v < low) & ~beyond_upper
    u = jnp.where(beyond_upper, high - jax.nn.softplus(b * (high - v)) / b + from_lower,
                  jnp.where(beyond_lower, low + jax.nn.softplus(b * (v - low)) / b - from_upper,
                            v - from_upper + from_lower))
    slope = (1.0 - jnp.where(has_upper, jax.nn.sigmoid(b * (v - high)), 0.0)
             - jnp.where(has_lower, jax.nn.sigmoid(b * (low - v)), 0.0))
    return u, slope


def squash(v, lower, upper, sharpness):
    """s(v): the controls the model flies for the optimised v (module doc)."""
    return squash_and_slope(v, lower, upper, sharpness)[0]


def squash_inverse(u, lower, upper, sharpness):
    """v with s(v) = u, by bisection (s is strictly increasing), within `_INVERSE_REACH` / b of the box.

    A u at or beyond a limit (a saturated guess) maps to that edge of the
    bracket, where ds/dv = e^-10: the solver's gradient there is small but
    not zero, so the control can still come off its limit.
    """
    lower, upper = _limits_like(u, lower, upper)
    b = _rates(lower, upper, sharpness)
    reach = _INVERSE_REACH / b
    low = jnp.broadcast_to(jnp.where(jnp.isfinite(lower), lower - reach, u - 1.0), u.shape)
    high = jnp.broadcast_to(jnp.where(jnp.isfinite(upper), upper + reach, u + 1.0), u.shape)

    def halve(_, bracket):
        a, c = bracket
        mid = 0.5 * (a + c)
        below = squash(mid, lower, upper, sharpness) < u
        return jnp.where(below, mid, a), jnp.where(below, c, mid)

    a, c = jax.lax.fori_loop(0, _INVERSE_BISECTIONS, halve, (low, high))
    return 0.5 * (a + c)


@dataclasses.dataclass(frozen=True)
class SquashedField:
    """A vector field flown with squashed controls: f(x, s(v), t, params) (params: `SquashedParams`)."""

    field: Any  # the model's vector field, `(state, control, t, params) -> d state/dt`

    def __call__(self, state, control, t, params: SquashedParams):
        return self.field(state, squash(control, params.lower, params.upper, params.sharpness), t,
                          params.params)

    def jacobians(self, state, control, t, params: SquashedParams):
        """(f, df/dstate, df/dv) at one point: the field's own Jacobians, df/du scaled by ds/dv."""
        u, slope = squash_and_slope(control, params.lower, params.upper, params.sharpness)
        if hasattr(self.field, "jacobians"):
            f, A, B = self.field.jacobians(state, u, t, params.params)
        else:
            f = self.field(state, u, t, params.params)
            A, B = jax.jacfwd(self.field, argnums=(0, 1))(state, u, t, params.params)
        return f, A, B * slope[None]


def smooth_problem(problem: ILQRProblem, config: ILQRConfig, sharpness) -> tuple[ILQRProblem, ILQRConfig]:
    """The squashed problem in v (no limits; the limits and sharpness in its params) and its config.

    Raises:
        ValueError: a config with a custom `dynamics` that is not a `Discretisation`.
    """
    step = config.step
    if not isinstance(step, Discretisation):
        raise ValueError(f"smooth_limits needs a Discretisation as the config's dynamics, not "
                         f"{type(step).__name__}: the squashing wraps its vector field")
    dtype = problem.initial_state.dtype
    lower, upper = (b.astype(dtype) for b in (problem.control_lower, problem.control_upper))
    params = SquashedParams(problem.params, lower, upper, jnp.asarray(sharpness, dtype))
    inf = jnp.full_like(lower, jnp.inf)
    squashed = dataclasses.replace(step, vector_field=SquashedField(step.vector_field))
    return (problem._replace(params=params, control_lower=-inf, control_upper=inf),
            dataclasses.replace(config, dynamics=squashed, enforce_limits=False,
                                polish_steps=max(polish_steps(config), SMOOTH_POLISH_STEPS)))


def smooth_guess(problem: ILQRProblem, sharpness, guess: InitialGuess) -> InitialGuess:
    """A guess in u (a design, the LQR guess) as one in v: v = s^-1(u), the gains kept (closed loop)."""
    dtype = problem.initial_state.dtype
    lower, upper = (b.astype(dtype) for b in (problem.control_lower, problem.control_upper))
    v = squash_inverse(guess.controls.astype(dtype), lower, upper, jnp.asarray(sharpness, dtype))
    return InitialGuess(v, guess.states, guess.gains)


def squashed_controls_and_gains(problem: ILQRProblem, sharpness, controls, gains):
    """(u = s(v) (N, m), du/dx = ds/dv K_v (N, m, n)) of a design in v: what the online law flies."""
    dtype = controls.dtype
    lower, upper = (b.astype(dtype) for b in (problem.control_lower, problem.control_upper))
    u, slope = squash_and_slope(controls, lower, upper, jnp.asarray(sharpness, dtype))
    return u, gains * slope[..., None]
