"""What a plant may be: distributions of its parameters, wind, turbulence and sensor noise, as data.

A `PlantUncertainty` is a pytree: its spreads are traced numbers (a sweep
over spread levels is one compiled program; only the kind of each
distribution, uniform or normal, shapes the trace). `sample_plant` draws
one plant from a JAX key; `run_key` derives a run's key from the sweep's
seed, the payload and the run's index alone, so a run's draw does not
depend on the chunking, the device count or the number of processes.

Every spread is about a nominal value x0 with one standard draw u (uniform
on [-1, 1] or standard normal):

    x = x0 (1 + relative u) + absolute u.

The wind of a run is its mean (a `Spread` about 0 m/s) plus Dryden
longitudinal turbulence, a first-order Gauss-Markov process of standard
deviation `intensity` and correlation time `length_scale / airspeed` (the
frozen-turbulence hypothesis), stationary from the start, sampled on the
RK4 stage times of the horizon (a `wind.TabulatedWind`, exact there).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..validation import check_real_number, is_concrete
from .geometry import NUM_STATES, STATE_NAMES
from .params import Params
from .simulation import SensorNoise
from .wind import TabulatedWind

DISTRIBUTIONS = ("uniform", "normal")
# The physical parameters a plant draw may change: masses, inertias, lengths and attachment geometry, drag.
PHYSICAL_PARAMETERS = ("m1", "m2", "m3", "I1", "I2", "I3", "a", "b", "L", "l1", "l2", "Cd", "S1", "S2", "S3")


def _pytree(cls):
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


def _check_spread_number(name: str, value) -> None:
    if is_concrete(value) and not check_real_number(name, value) >= 0.0:
        raise ValueError(f"{name} = {value!r} must be >= 0")


@_pytree
class Spread:
    """A distribution about a nominal value: x0 (1 + relative u) + absolute u, u uniform or normal."""

    relative: float = 0.0  # half-width (uniform) or standard deviation (normal), a fraction of x0
    absolute: float = 0.0  # the same in the quantity's unit
    distribution: str = dataclasses.field(default="uniform", metadata={"static": True})

    def __post_init__(self):
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(f"distribution {self.distribution!r} is unknown: use one of {DISTRIBUTIONS}")

    def check(self, name: str) -> None:
        """Raise ValueError naming `name` unless both spreads are finite and >= 0 (concrete values only)."""
        _check_spread_number(f"{name}.relative", self.relative)
        _check_spread_number(f"{name}.absolute", self.absolute)

    def draw(self, key, nominal):
        """One value about `nominal` (a scalar), in its dtype."""
        nominal = jnp.asarray(nominal)
        dtype = nominal.dtype if jnp.issubdtype(nominal.dtype, jnp.floating) else jnp.result_type(float)
        if self.distribution == "uniform":
            u = jax.random.uniform(key, (), dtype, -1.0, 1.0)
        else:
            u = jax.random.normal(key, (), dtype)
        return nominal * (1.0 + self.relative * u) + self.absolute * u


@_pytree
class Turbulence:
    """Dryden longitudinal turbulence, first order: a Gauss-Markov process added to the mean wind."""

    intensity: float = 0.0  # sigma_u, m/s (0: none)
    length_scale: float = 200.0  # L_u, m
    airspeed: float = 10.0  # the speed that carries the frozen turbulence past the system, m/s


@_pytree
class PlantUncertainty:
    """The distributions of one Monte Carlo run's plant, wind and sensors (all spreads traced).

    Attributes:
        parameters: {`Params` field: Spread} for fields in `PHYSICAL_PARAMETERS`
            (the payload m3 spreads about the run's payload condition).
        mean_wind: the run's mean V_air, a Spread about 0 m/s (its `absolute`).
        turbulence: added to the mean wind.
        sensor_noise: (14,) standard deviations of white Gaussian noise on each
            state entry the controller sees, SI units.
        thrust_lag: time constant of a first-order lag between commanded and
            applied thrust, s (0: none).
        delay: the controller sees the measurement of the previous sample
            (1) or the current one (0).
    """

    parameters: dict = dataclasses.field(default_factory=dict)
    mean_wind: Spread = Spread()
    turbulence: Turbulence = Turbulence()
    sensor_noise: tuple = (0.0,) * NUM_STATES
    thrust_lag: float = 0.0
    delay: int = dataclasses.field(default=0, metadata={"static": True})

    def __post_init__(self):
        if not is_concrete(jax.tree.leaves(self.parameters) + [self.thrust_lag]):
            return  # traced (inside jit or vmap): checked where it was built
        unknown = sorted(set(self.parameters) - set(PHYSICAL_PARAMETERS))
        if unknown:
            raise ValueError(f"uncertainty parameters {unknown} are unknown: use fields of "
                             f"{PHYSICAL_PARAMETERS}")
        for name, spread in self.parameters.items():
            if not isinstance(spread, Spread):
                raise ValueError(f"uncertainty parameters[{name!r}] = {spread!r} must be a Spread")
            spread.check(f"parameters[{name!r}]")
        self.mean_wind.check("mean_wind")
        for name in ("intensity", "length_scale", "airspeed"):
            _check_spread_number(f"turbulence.{name}", getattr(self.turbulence, name))
        for name in ("length_scale", "airspeed"):
            if is_concrete(getattr(self.turbulence, name)) and not getattr(self.turbulence, name) > 0:
                raise ValueError(f"turbulence.{name} = {getattr(self.turbulence, name)!r} must be > 0")
        if np.shape(self.sensor_noise) != (NUM_STATES,):
            raise ValueError(f"sensor_noise must hold {NUM_STATES} standard deviations, got shape "
                             f"{np.shape(self.sensor_noise)}")
        if is_concrete(self.sensor_noise):
            noise = np.asarray(self.sensor_noise, dtype=float)
            if not np.all(np.isfinite(noise) & (noise >= 0)):
                bad = int(np.argmax(~(np.isfinite(noise) & (noise >= 0))))
                raise ValueError(f"sensor_noise[{bad}] = {float(noise[bad])!r} must be finite and >= 0")
        _check_spread_number("thrust_lag", self.thrust_lag)
        if self.delay not in (0, 1):
            raise ValueError(f"delay = {self.delay!r} must be 0 or 1 (samples)")

    @property
    def has_wind(self) -> bool:
        """Whether a draw carries a wind at all (decided by structure and concrete values)."""
        values = [self.mean_wind.relative, self.mean_wind.absolute, self.turbulence.intensity]
        return not is_concrete(values) or any(float(v) != 0.0 for v in values)


def parameter_spread(relative: float) -> PlantUncertainty:
    """Uniform +-`relative` (a fraction) on every physical parameter of the plant, nothing else."""
    spread = Spread(relative=relative)
    return PlantUncertainty(parameters={name: spread for name in PHYSICAL_PARAMETERS})


def run_key(seed: int, payload_mass, run: int):
    """The key of run `run` of payload `payload_mass` (kg): fold_in of the seed, the mass in g, the run."""
    key = jax.random.fold_in(jax.random.key(seed), jnp.round(jnp.asarray(payload_mass) * 1000.0).astype(int))
    return jax.random.fold_in(key, run)


class PlantDraw(NamedTuple):
    """One run's plant: what `simulate` flies (its params, wind, noise and thrust_lag arguments)."""

    params: Params  # the drawn parameters
    wind: TabulatedWind | None  # mean wind plus turbulence on the RK4 stage times, or None (no wind)
    noise: SensorNoise  # the sensors' noise of this run
    thrust_lag: jnp.ndarray  # s


def _turbulence(turbulence: Turbulence, key, times):
    """A stationary first-order Gauss-Markov sample path (len(times),) on an even grid, m/s."""
    dtype = times.dtype
    step = times[1] - times[0]
    correlation_time = jnp.asarray(turbulence.length_scale, dtype) / jnp.asarray(turbulence.airspeed, dtype)
    decay = jnp.exp(-step / correlation_time)
    sigma = jnp.asarray(turbulence.intensity, dtype)
    white = jax.random.normal(key, times.shape, dtype)

    def body(value, w):
        value = decay * value + sigma * jnp.sqrt(1.0 - decay**2) * w
        return value, value

    first = sigma * white[0]
    _, rest = jax.lax.scan(body, first, white[1:])
    return jnp.concatenate([first[None], rest])


def sample_plant(uncertainty: PlantUncertainty, key, params: Params, *, steps: int, dt: float) -> PlantDraw:
    """One plant drawn about `params` (its m3 the run's payload condition), for a run of `steps` of `dt` s.

    Each parameter's draw has its own key (folded with its index in
    `PHYSICAL_PARAMETERS`), so adding a spread to one parameter leaves the
    others' draws as they were.
    """
    parameter_key, wind_key, turbulence_key, noise_key = jax.random.split(key, 4)
    drawn = {name: spread.draw(jax.random.fold_in(parameter_key, PHYSICAL_PARAMETERS.index(name)),
                               getattr(params, name))
             for name, spread in uncertainty.parameters.items()}
    plant = params.replace(**drawn) if drawn else params
    wind = None
    if uncertainty.has_wind:
        dtype = jnp.result_type(params.m3, float)
        times = 0.5 * dt * jnp.arange(2 * steps + 1, dtype=dtype)
        mean = uncertainty.mean_wind.draw(wind_key, jnp.zeros((), dtype))
        wind = TabulatedWind(times, mean + _turbulence(uncertainty.turbulence, turbulence_key, times))
    noise = SensorNoise(jnp.asarray(uncertainty.sensor_noise), noise_key)
    return PlantDraw(plant, wind, noise, jnp.asarray(uncertainty.thrust_lag))


# A model for robustness studies (docs/montecarlo.md, "The uncertainty model"): every physical parameter
# +-5 % (uniform), a mean wind up to 2 m/s either way (a light breeze), light Dryden turbulence (0.5 m/s,
# 200 m), navigation-grade sensor noise and a 0.05 s rotor thrust lag.
_STANDARD_NOISE = {"x_s": 0.02, "y_s": 0.02, **dict.fromkeys(("eps", "theta1", "theta2", "eta1", "eta2"),
                                                              0.2 * np.pi / 180),
                   "x_s_dot": 0.05, "y_s_dot": 0.05,
                   **dict.fromkeys(("eps_dot", "theta1_dot", "theta2_dot", "eta1_dot", "eta2_dot"),
                                   0.5 * np.pi / 180)}
PRESETS = {
    "none": {},
    "standard": {
        "parameters": {name: {"relative": 0.05} for name in PHYSICAL_PARAMETERS},
        "mean_wind": {"absolute": 2.0},
        "turbulence": {"intensity": 0.5, "length_scale": 200.0, "airspeed": 10.0},
        "sensor_noise": [_STANDARD_NOISE[name] for name in STATE_NAMES],
        "thrust_lag": 0.05,
    },
}

_SPREAD_KEYS = ("relative", "absolute", "distribution")
_TURBULENCE_KEYS = ("intensity", "length_scale", "airspeed")
_TOP_KEYS = ("parameters", "mean_wind", "turbulence", "sensor_noise", "thrust_lag", "delay")


def uncertainty_to_dict(uncertainty: PlantUncertainty) -> dict:
    """The model as plain JSON data, in the file format (`uncertainty_from_dict` reads it back)."""
    def spread(s: Spread) -> dict:
        return {"relative": float(s.relative), "absolute": float(s.absolute), "distribution": s.distribution}

    return {"parameters": {name: spread(uncertainty.parameters[name])
                           for name in PHYSICAL_PARAMETERS if name in uncertainty.parameters},
            "mean_wind": spread(uncertainty.mean_wind),
            "turbulence": {name: float(getattr(uncertainty.turbulence, name)) for name in _TURBULENCE_KEYS},
            "sensor_noise": [float(v) for v in np.asarray(uncertainty.sensor_noise, dtype=float)],
            "thrust_lag": float(uncertainty.thrust_lag), "delay": int(uncertainty.delay)}


def _fields(data, allowed, where: str) -> dict:
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be an object {{...}}, got {data!r}")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}: use {list(allowed)}")
    return data


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{where} = {value!r} must be a number")
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{where} = {value!r} must be finite and >= 0")
    return float(value)


def _spread(data, where: str) -> Spread:
    data = _fields(data, _SPREAD_KEYS, where)
    distribution = data.get("distribution", "uniform")
    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"{where}.distribution = {distribution!r} is unknown: use one of {DISTRIBUTIONS}")
    values = {key: _number(data[key], f"{where}.{key}") for key in ("relative", "absolute") if key in data}
    return Spread(**values, distribution=distribution)


def _sensor_noise(data, where: str) -> tuple:
    if isinstance(data, dict):
        _fields(data, STATE_NAMES, where)
        return tuple(_number(data.get(name, 0.0), f"{where}.{name}") for name in STATE_NAMES)
    if not isinstance(data, list) or len(data) != NUM_STATES:
        raise ValueError(f"{where} must be a list of {NUM_STATES} standard deviations or an object "
                         f"{{state name: std}}, got {data!r}")
    return tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(data))


def uncertainty_from_dict(data, source: str = "the uncertainty model") -> PlantUncertainty:
    """A `PlantUncertainty` from plain data in the file format (docs/montecarlo.md), checked key by key.

    Every key is optional (absent: no spread). `sensor_noise` is a list of 14
    standard deviations (SI units, in `STATE_NAMES` order) or an object
    {state name: std}.

    Raises:
        ValueError: an unknown key, a value that is not a finite number
            >= 0, an unknown distribution, a bad delay; the message names the
            field and `source` (the file).
    """
    try:
        data = _fields(data, _TOP_KEYS, "the model")
        parameters = _fields(data.get("parameters", {}), PHYSICAL_PARAMETERS, "parameters")
        turbulence = _fields(data.get("turbulence", {}), _TURBULENCE_KEYS, "turbulence")
        delay = data.get("delay", 0)
        if isinstance(delay, bool) or delay not in (0, 1):
            raise ValueError(f"delay = {delay!r} must be 0 or 1 (samples)")
        return PlantUncertainty(
            parameters={name: _spread(spread, f"parameters.{name}") for name, spread in parameters.items()},
            mean_wind=_spread(data.get("mean_wind", {}), "mean_wind"),
            turbulence=Turbulence(**{key: _number(value, f"turbulence.{key}")
                                     for key, value in turbulence.items()}),
            sensor_noise=_sensor_noise(data.get("sensor_noise", [0.0] * NUM_STATES), "sensor_noise"),
            thrust_lag=_number(data.get("thrust_lag", 0.0), "thrust_lag"), delay=int(delay))
    except ValueError as error:
        raise ValueError(f"{source}: {error}") from None


def load_uncertainty(name_or_path) -> PlantUncertainty:
    """A preset by name (`PRESETS`: "none", "standard") or a JSON file (the `uncertainty_from_dict` format).

    Raises:
        ValueError: neither a preset nor an existing file, a file that is not
            JSON, or a model refused by `uncertainty_from_dict` (naming the file).
    """
    text = str(name_or_path)
    if text in PRESETS:
        return uncertainty_from_dict(PRESETS[text], f"preset {text!r}")
    path = Path(text)
    if not path.is_file():
        raise ValueError(f"uncertainty {text!r} is neither a preset ({', '.join(PRESETS)}) nor a file")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a readable JSON file ({error})") from None
    return uncertainty_from_dict(data, str(path))
