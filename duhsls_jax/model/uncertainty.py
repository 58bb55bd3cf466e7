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
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..validation import check_real_number, is_concrete
from .geometry import NUM_STATES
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
