"""Wind (paper Appendix A and Eq. 40): drag against the airspeed, and wind profiles of time.

The wind blows from the right, towards -x, at speed V_air >= 0 (m/s). A body
moving with velocity v has airspeed V = (v_x + V_air, v_y) and feels the drag
f = -1/2 Cd rho S |V| V (N), opposite to its airspeed. The paper prints the
drag direction with arctan instead of atan2 (model.md), which only agrees
while v_x + V_air > 0; `paper_arctan_drag` keeps that literal form for
comparison, the model uses `drag_force`.

A wind profile is a function t (s) -> V_air (m/s) that works on scalars and
arrays and under `jit`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp

from ..validation import check_real_number, is_concrete

WindProfile = Callable[[jnp.ndarray], jnp.ndarray]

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


def constant_wind(speed: float) -> WindProfile:
    """V_air(t) = speed (the paper uses 5 and 10 m/s)."""
    speed = _speed("constant_wind speed", speed)
    return lambda t: jnp.full_like(_time(t), speed)


def sinusoidal_wind(mean: float = 5.0, amplitude: float = 3.0, frequency: float = 0.5) -> WindProfile:
    """V_air(t) = 5 + 3 sin(0.5 t) (Eq. 40a)."""
    mean, amplitude, frequency = (_speed(f"sinusoidal_wind {n}", v) for n, v in
                                  (("mean", mean), ("amplitude", amplitude), ("frequency", frequency)))
    return lambda t: mean + amplitude * jnp.sin(frequency * _time(t))


def step_wind(before: float = 5.0, after: float = 10.0, step_time: float = 25.0) -> WindProfile:
    """V_air = 5 for t < 25 s, 10 from t = 25 s on (Eq. 40b)."""
    before, after, step_time = (_speed(f"step_wind {n}", v) for n, v in
                                (("before", before), ("after", after), ("step_time", step_time)))
    return lambda t: jnp.where(_time(t) < step_time, before, after) + 0.0 * _time(t)


def gust_wind(reading: str = "literal", base: float = 3.0) -> WindProfile:
    """The gust of Eq. (40c), 3 m/s outside 20 <= t <= 25 s.

    The printed formula lost its minus signs (model.md). Readings:
      - "literal" (default): 3 + 8 exp(20 - t) - exp(10 - 0.5 t), a jump to
        10 m/s at t = 20 s that decays to about 3 m/s by t = 25 s;
      - "smooth": 3 + 8 (exp(10 - 0.5 t) - exp(20 - t)), which rises from 3 to a
        5 m/s peak and ends at 3.6 m/s (dropping to 3 at t = 25 s).

    Raises:
        ValueError: for an unknown reading.
    """
    if reading not in GUST_READINGS:
        raise ValueError(f"gust reading {reading!r} is unknown: use one of {GUST_READINGS}")

    def profile(t):
        t = _time(t)
        if reading == "literal":
            gust = base + 8.0 * jnp.exp(20.0 - t) - jnp.exp(10.0 - 0.5 * t)
        else:
            gust = base + 8.0 * (jnp.exp(10.0 - 0.5 * t) - jnp.exp(20.0 - t))
        return jnp.where((t >= 20.0) & (t <= 25.0), gust, base)

    return profile


def paper_wind_profiles(gust_reading: str = "literal") -> dict[str, WindProfile]:
    """The five wind cases of Section 4.1, keyed as in `results.json`."""
    return {
        "constant5": constant_wind(5.0),
        "constant10": constant_wind(10.0),
        "sine": sinusoidal_wind(),
        "step": step_wind(),
        "gust": gust_wind(gust_reading),
    }
