"""Model parameters of the DUH-SLS (paper Table 3), drag constants and control limits.

`Params` is an immutable pytree: every field is a leaf, so a sweep over payload
mass is `jax.vmap` over `m3` and the sensitivity to it is `jax.grad` with
respect to `m3`. Values are checked when they are concrete; traced leaves
(inside `jit`, `vmap`, `grad`) pass through unchecked.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..validation import is_concrete

DEG = math.pi / 180.0

_POSITIVE = ("m1", "m2", "m3", "I1", "I2", "I3", "a", "b", "L", "l1", "l2")
_NON_NEGATIVE = ("g", "Cd", "rho", "S1", "S2", "S3", "thrust_min")


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Params:
    """Physical parameters, SI units. Defaults: the paper's Tables 3 and 4.

    The drag constants are not given by the paper; the defaults are the ones
    used for the pinned reference cases (`Cd = 1`, `rho = 1.225 kg/m^3`,
    `S1 = S2 = 2 m^2`, `S3 = 1 m^2`).

    Raises:
        ValueError: a concrete field is not a finite real number, a mass, inertia or length is not
            positive, `g`, a drag constant or `thrust_min` is negative, a limit
            pair is out of order, or a thrust-angle limit is not inside
            (-90 deg, 90 deg). The message names the field, its value and the rule.
    """

    m1: float = 400.0  # UAH1 mass, kg
    m2: float = 400.0  # UAH2 mass, kg
    m3: float = 300.0  # payload (load) mass, kg
    I1: float = 250.0  # UAH1 pitch inertia, kg m^2
    I2: float = 250.0  # UAH2 pitch inertia, kg m^2
    I3: float = 200.0  # load pitch inertia, kg m^2
    a: float = 3.0  # rotor hub height above the helicopter centroid, m
    b: float = 2.0  # cable attachment depth below the helicopter centroid, m
    L: float = 5.0  # load (rod) length, m
    l1: float = 12.0  # cable 1 length, m
    l2: float = 12.0  # cable 2 length, m
    g: float = 9.8  # gravity, m/s^2
    Cd: float = 1.0  # drag coefficient, -
    rho: float = 1.225  # air density, kg/m^3
    S1: float = 2.0  # UAH1 drag reference area, m^2
    S2: float = 2.0  # UAH2 drag reference area, m^2
    S3: float = 1.0  # load drag reference area, m^2
    thrust_min: float = 0.0  # P_min, N
    thrust_max: float = 6500.0  # P_max, N
    thrust_angle_min: float = -25.0 * DEG  # lambda_min, rad
    thrust_angle_max: float = 25.0 * DEG  # lambda_max, rad

    def __post_init__(self):
        _validate(self)

    def tree_flatten(self):
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self)), None

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        # Bypass __init__: unflattening builds in_axes specs, tracers and
        # placeholders that are not physical values and must not be checked.
        obj = object.__new__(cls)
        for f, leaf in zip(dataclasses.fields(cls), leaves):
            object.__setattr__(obj, f.name, leaf)
        return obj

    def replace(self, **changes) -> Params:
        """A copy with some fields changed (checked like the constructor)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        """Concrete scalar fields as plain floats (for JSON reports)."""
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _concrete_values(value):
    """The value as a float array, None when traced; raises TypeError for what is not a real number."""
    if not is_concrete(value):
        return None
    array = np.asarray(value)
    if isinstance(value, bool) or array.dtype.kind not in "iuf":
        raise TypeError(value)
    return array.astype(float)


def _fail(name, value, rule):
    raise ValueError(f"Params.{name} = {value!r} is invalid: {rule}.")


def _validate(p: Params) -> None:
    values = {}
    for f in dataclasses.fields(p):
        try:
            values[f.name] = _concrete_values(getattr(p, f.name))
        except TypeError:
            _fail(f.name, getattr(p, f.name), "it must be a real number")
    for name, v in values.items():
        if v is not None and not np.all(np.isfinite(v)):
            _fail(name, getattr(p, name), "it must be finite")
    for name in _POSITIVE:
        v = values[name]
        if v is not None and np.any(v <= 0):
            _fail(name, getattr(p, name), "it must be > 0")
    for name in _NON_NEGATIVE:
        v = values[name]
        if v is not None and np.any(v < 0):
            _fail(name, getattr(p, name), "it must be >= 0")
    for low, high in (("thrust_min", "thrust_max"), ("thrust_angle_min", "thrust_angle_max")):
        lo, hi = values[low], values[high]
        if lo is not None and hi is not None and np.any(lo >= hi):
            _fail(high, getattr(p, high), f"it must be greater than {low} = {getattr(p, low)!r}")
    for name in ("thrust_angle_min", "thrust_angle_max"):
        v = values[name]
        if v is not None and np.any(np.abs(v) >= math.pi / 2):
            _fail(name, getattr(p, name), "it must lie inside (-pi/2, pi/2) rad")


def hover_thrusts(params: Params):
    """Rotor thrusts (P1, P2) in N that hold the level hover equilibrium.

    Each helicopter carries its own weight and half the load:
    P_i = (m_i + m3 / 2) g (all angles and thrust angles zero).
    """
    half_load = 0.5 * params.m3
    return (params.m1 + half_load) * params.g, (params.m2 + half_load) * params.g


def max_payload(params: Params):
    """Largest payload mass (kg) whose level hover the thrust limit can hold.

    m3_max = min_i 2 (P_max / g - m_i); 526.5 kg for Table 3.
    """
    heavier_helicopter = jnp.maximum(params.m1, params.m2)  # saturates first
    return 2.0 * (params.thrust_max / params.g - heavier_helicopter)


def require_feasible_payload(params: Params) -> None:
    """Raise ValueError if a concrete payload exceeds what the thrust limit can hold.

    Raises:
        ValueError: naming m3, the limit in kg and the thrust limit in N.
    """
    m3 = _concrete_values(params.m3)
    limit = _concrete_values(max_payload(params))
    if m3 is None or limit is None:
        return
    if np.any(m3 > limit):
        raise ValueError(
            f"payload m3 = {float(np.max(m3)):.1f} kg is infeasible: the thrust limit "
            f"thrust_max = {float(params.thrust_max):.0f} N holds at most "
            f"{float(np.min(limit)):.1f} kg in hover"
        )


def control_limits(params: Params, dtype=None):
    """Lower and upper control limits, each (4,) [P1, P2, lambda1, lambda2], N and rad."""
    low = jnp.stack([params.thrust_min, params.thrust_min, params.thrust_angle_min, params.thrust_angle_min])
    high = jnp.stack([params.thrust_max, params.thrust_max, params.thrust_angle_max, params.thrust_angle_max])
    return low.astype(dtype or low.dtype), high.astype(dtype or high.dtype)
