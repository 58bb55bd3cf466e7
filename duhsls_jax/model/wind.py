"""Wind (paper Appendix A and Eq. 40): drag against the airspeed, and wind profiles of time.

The wind blows from the right, towards -x, at speed V_air >= 0 (m/s). A body
moving with velocity v has airspeed V = (v_x + V_air, v_y) and feels the drag
f = -1/2 Cd rho S |V| V (N), opposite to its airspeed. The paper prints the
drag direction with arctan instead of atan2 (model.md), which only agrees
while v_x + V_air > 0; `paper_arctan_drag` keeps that literal form for
comparison, the model uses `drag_force`.

A wind profile is data: a small frozen dataclass registered as a pytree,
callable as t (s) -> V_air (m/s) on scalars and arrays. Its numbers are
traced leaves, not constants of the compiled code, so a second profile of
the same kind (another speed) reuses the compiled program, a batch of
profiles vmaps, and a result can be differentiated with respect to a
profile's numbers. Only the kind of profile (and the gust's reading) shapes
the trace. `TabulatedWind` holds any profile as samples; `tabulate` samples
one at the stage times of an RK4 horizon, exactly, so that a design model
knows any wind with one compiled solve.

The design model and the plant take a wind the same way: as part of the
model's parameters, `with_wind(params, wind)` (`WindyParams`), which the
vector field reads (`discretisation.ModelVectorField`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..validation import check_real_number, is_concrete

GUST_READINGS = ("literal", "smooth")


def airspeed(velocity, wind_speed):
    """Airspeed (shape (2,), m/s) of a body with `velocity` (2,) in a wind towards -x."""
    return velocity + jnp.stack([wind_speed, jnp.zeros_like(wind_speed)])


def _safe_norm(v):
    # |V| V is smooth at V = 0 (its derivative is 0 there); the plain norm's
    # derivative is NaN at 0, which would poison the hover Jacobians.
    squared = jnp.sum(v * v)
    positive = squared > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)


def drag_force(airspeed_vector, drag_coefficient, density, area):
    """Quadratic drag f = -1/2 Cd rho S |V| V (shape (2,), N)."""
    return -0.5 * drag_coefficient * density * area * _safe_norm(airspeed_vector) * airspeed_vector


def paper_arctan_drag(airspeed_vector, drag_coefficient, density, area):
    """Appendix A as printed: magnitude 1/2 Cd rho S |V|^2 along -(cos beta, sin beta),

    beta = arctan(V_y / V_x). It equals `drag_force` while V_x > 0 and points
    towards -x whatever the airspeed; undefined at V_x = 0. For comparison only.
    """
    beta = jnp.arctan(airspeed_vector[1] / airspeed_vector[0])
    magnitude = 0.5 * drag_coefficient * density * area * jnp.sum(airspeed_vector**2)
    return -magnitude * jnp.stack([jnp.cos(beta), jnp.sin(beta)])


def _time(t):
    # Follow a floating t's dtype (float32 rollouts stay float32); give
    # integers and Python numbers the default float dtype.
    t = jnp.asarray(t)
    return t if jnp.issubdtype(t.dtype, jnp.floating) else t.astype(jnp.result_type(float))


def _speed(name: str, value):
    """A wind setting, checked finite when concrete (traced ones pass: profiles stay differentiable)."""
    return check_real_number(name, value) if is_concrete(value) else value


def _profile(cls):
    """A frozen dataclass registered as a pytree: `static` fields shape the trace, the rest are data."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def _as(value, t):
    return jnp.asarray(value, t.dtype)


@_profile
class ConstantWind:
    """V_air(t) = speed (the paper uses 5 and 10 m/s)."""

    speed: jnp.ndarray  # m/s

    @property
    def onset(self):
        """When the disturbance starts, s (a constant wind blows from the start)."""
        return 0.0

    def __call__(self, t):
        t = _time(t)
        return jnp.full_like(t, 1.0) * _as(self.speed, t)


@_profile
class SineWind:
    """V_air(t) = mean + amplitude sin(frequency t) (Eq. 40a: 5 + 3 sin(0.5 t))."""

    mean: jnp.ndarray  # m/s
    amplitude: jnp.ndarray  # m/s
    frequency: jnp.ndarray  # rad/s

    @property
    def onset(self):
        return 0.0

    def __call__(self, t):
        t = _time(t)
        return _as(self.mean, t) + _as(self.amplitude, t) * jnp.sin(_as(self.frequency, t) * t)


@_profile
class StepWind:
    """V_air = before for t < step_time, after from step_time on (Eq. 40b: 5, then 10 m/s from 25 s)."""

    before: jnp.ndarray  # m/s
    after: jnp.ndarray  # m/s
    step_time: jnp.ndarray  # s

    @property
    def onset(self):
        return self.step_time

    def __call__(self, t):
        t = _time(t)
        return jnp.where(t < _as(self.step_time, t), _as(self.before, t), _as(self.after, t))


@_profile
class GustWind:
    """The gust of Eq. (40c): `base` outside start <= t <= start + 5 s, a gust of `amplitude` inside.

    The printed formula lost its minus signs (model.md). With s = t - start:
      - reading "literal" (default): base + amplitude e^(-s) - e^(-s/2), a
        jump to 10 m/s at t = 20 s that decays to about 3 m/s by t = 25 s;
      - reading "smooth": base + amplitude (e^(-s/2) - e^(-s)), which rises
        from 3 to a 5 m/s peak and ends at 3.6 m/s (dropping to 3 at 25 s).
    At start = 20 s these are the paper's 3 + 8 exp(20 - t) - exp(10 - 0.5 t)
    and 3 + 8 (exp(10 - 0.5 t) - exp(20 - t)).
    """

    base: jnp.ndarray = 3.0  # m/s
    amplitude: jnp.ndarray = 8.0  # m/s
    start: jnp.ndarray = 20.0  # s
    reading: str = dataclasses.field(default="literal", metadata={"static": True})

    DURATION = 5.0  # s, the gust window's length

    def __post_init__(self):
        if self.reading not in GUST_READINGS:
            raise ValueError(f"gust reading {self.reading!r} is unknown: use one of {GUST_READINGS}")

    @property
    def onset(self):
        return self.start

    def __call__(self, t):
        t = _time(t)
        base, amplitude, start = _as(self.base, t), _as(self.amplitude, t), _as(self.start, t)
        s = t - start
        if self.reading == "literal":
            gust = base + amplitude * jnp.exp(-s) - jnp.exp(-0.5 * s)
        else:
            gust = base + amplitude * (jnp.exp(-0.5 * s) - jnp.exp(-s))
        return jnp.where((s >= 0.0) & (s <= self.DURATION), gust, base)


@_profile
class TabulatedWind:
    """V_air(t) interpolated linearly in a table (held constant outside it): any profile as data."""

    times: jnp.ndarray  # (M,) increasing sample times, s
    speeds: jnp.ndarray  # (M,) V_air at those times, m/s

    @property
    def onset(self):
        return self.times[0]

    def __call__(self, t):
        t = _time(t)
        return jnp.interp(t, _as(self.times, t), _as(self.speeds, t))


WindProfile = ConstantWind | SineWind | StepWind | GustWind | TabulatedWind
WIND_PROFILE_KINDS = (ConstantWind, SineWind, StepWind, GustWind, TabulatedWind)


def check_wind(wind) -> None:
    """Raise TypeError unless `wind` is None or a wind profile (a plain function cannot be traced)."""
    if wind is not None and not isinstance(wind, WIND_PROFILE_KINDS):
        names = ", ".join(kind.__name__ for kind in WIND_PROFILE_KINDS)
        raise TypeError(f"wind = {wind!r} is not a wind profile: use one of {names} (an arbitrary "
                        "function of time as samples: TabulatedWind(times, speeds))")


def tabulate(wind: WindProfile, steps: int, dt: float, dtype=None) -> TabulatedWind:
    """`wind` sampled at every RK4 stage time of a horizon (steps of dt, halves included): exact there."""
    times = 0.5 * dt * jnp.arange(2 * steps + 1, dtype=dtype or jnp.result_type(float))
    return TabulatedWind(times, jnp.asarray(wind(times), times.dtype))


class WindyParams(NamedTuple):
    """A model's parameters with the wind it flies in: the vector field reads V_air(t) from `wind`."""

    params: object  # the model's `Params`
    wind: WindProfile


def with_wind(params, wind: WindProfile | None):
    """`params` with `wind` attached (`WindyParams`), or `params` itself when `wind` is None."""
    check_wind(wind)
    return params if wind is None else WindyParams(params, wind)


def constant_wind(speed: float) -> ConstantWind:
    """V_air(t) = speed (the paper uses 5 and 10 m/s); a concrete speed is checked finite."""
    return ConstantWind(_speed("constant_wind speed", speed))


def sinusoidal_wind(mean: float = 5.0, amplitude: float = 3.0, frequency: float = 0.5) -> SineWind:
    """V_air(t) = 5 + 3 sin(0.5 t) (Eq. 40a); concrete settings are checked finite."""
    return SineWind(*(_speed(f"sinusoidal_wind {n}", v) for n, v in
                      (("mean", mean), ("amplitude", amplitude), ("frequency", frequency))))


def step_wind(before: float = 5.0, after: float = 10.0, step_time: float = 25.0) -> StepWind:
    """V_air = 5 for t < 25 s, 10 from t = 25 s on (Eq. 40b); concrete settings are checked finite."""
    return StepWind(*(_speed(f"step_wind {n}", v) for n, v in
                      (("before", before), ("after", after), ("step_time", step_time))))


def gust_wind(reading: str = "literal", base: float = 3.0) -> GustWind:
    """The gust of Eq. (40c), `base` = 3 m/s outside 20 <= t <= 25 s (`GustWind` has the readings).

    Raises:
        ValueError: for an unknown reading.
    """
    return GustWind(_speed("gust_wind base", base), reading=reading)


PAPER_WIND_CASES = ("constant5", "constant10", "sine", "step", "gust")


def paper_wind_profiles(gust_reading: str = "literal") -> dict[str, WindProfile]:
    """The five wind cases of Section 4.1, keyed as in `results.json` (`PAPER_WIND_CASES`)."""
    profiles = (constant_wind(5.0), constant_wind(10.0), sinusoidal_wind(), step_wind(),
                gust_wind(gust_reading))
    return dict(zip(PAPER_WIND_CASES, profiles))
