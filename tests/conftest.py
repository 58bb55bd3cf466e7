"""Shared test set-up: float64 and strict dtype promotion, reference data, seeded random inputs.

The library never enables x64 itself (house style); the tests do, before any
array is made, so every comparison below runs in float64 unless a test asks
for float32 explicitly.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import NamedTuple

# The suite is mostly XLA compiles of small problems, and LLVM's optimisation passes are most of each
# compile: without them the tuning gradient test took 311 s instead of 407 s. The flag changes how fast
# the compiled code runs, not what it computes; subprocesses (CLI, examples, benchmarks) inherit it.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

import contextlib  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import duhsls_jax as dj  # noqa: E402

DATA = Path(__file__).parent / "data"
DEG = math.pi / 180.0

_TRACES = [0]


def _count_trace(event: str, duration: float, **kwargs) -> None:
    if event == "/jax/core/compile/jaxpr_trace_duration":
        _TRACES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_count_trace)


@contextlib.contextmanager
def count_traces():
    """Count the functions JAX traces (a `jit` cache miss is one) in the block: `with ... as n: n()`."""
    start = _TRACES[0]
    yield lambda: _TRACES[0] - start


class RandomInputs(NamedTuple):
    """Seeded random states, controls and wind speeds (NumPy, float64)."""

    states: np.ndarray  # (n, 14): positions +-20 m, angles +-0.6 rad, rates +-1
    controls: np.ndarray  # (n, 4): thrusts 0..6500 N, thrust angles +-25 deg
    wind_speeds: np.ndarray  # (n,): 0..12 m/s


def random_inputs(n: int, seed: int) -> RandomInputs:
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-20.0, 20.0, (n, 2))
    angles = rng.uniform(-0.6, 0.6, (n, 5))
    rates = rng.uniform(-1.0, 1.0, (n, 7))
    thrusts = rng.uniform(0.0, 6500.0, (n, 2))
    thrust_angles = rng.uniform(-25.0 * DEG, 25.0 * DEG, (n, 2))
    return RandomInputs(
        states=np.concatenate([positions, angles, rates], axis=1),
        controls=np.concatenate([thrusts, thrust_angles], axis=1),
        wind_speeds=rng.uniform(0.0, 12.0, n),
    )


class Crash(Exception):
    """A writer ended between two result files (`crash_after`)."""


@contextlib.contextmanager
def crash_after(writes: int):
    """Let the first `writes` result files be written whole (`studies.files`), then end the writer (raise
    `Crash`) as it starts the next, as a kill between two writes would: `with ... as n: n()` counts them."""
    from duhsls_jax.studies import files

    real, written = files._replace_with, [0]

    def replace_with(path, data):
        if written[0] == writes:
            raise Crash(path)
        real(path, data)
        written[0] += 1

    files._replace_with = replace_with
    try:
        yield lambda: written[0]
    finally:
        files._replace_with = real


@pytest.fixture(scope="session")
def params() -> dj.Params:
    return dj.Params()


@pytest.fixture(scope="session")
def reference_data() -> dict:
    with open(DATA / "reference_cases.json") as f:
        return json.load(f)


@pytest.fixture(scope="session")
def random_batch() -> RandomInputs:
    return random_inputs(200, seed=20260214)


@pytest.fixture(scope="session")
def table4_state() -> np.ndarray:
    """Table 4's initial state (x_s, y_s) = (5, 10) m, eps = 10, th = +-10, eta = +-5 deg, at rest."""
    q = [5.0, 10.0, 10 * DEG, 10 * DEG, -10 * DEG, 5 * DEG, -5 * DEG]
    return np.array(q + [0.0] * 7)


@pytest.fixture(scope="session")
def moving_state() -> np.ndarray:
    """A generic state with every coordinate and rate non-zero."""
    return np.array([1.5, 8.0, 0.2, 0.3, -0.25, 0.1, -0.15, 0.4, -0.3, 0.05, 0.2, -0.1, 0.15, -0.2])


@pytest.fixture(scope="session")
def generic_control() -> np.ndarray:
    return np.array([5600.0, 5200.0, 0.1, -0.05])


# The files that take longest (minutes of compiling), collected first and longest first, so that the two
# xdist workers (pyproject `addopts`) start on them and the short files fill the rest of the time: the
# order of their measured times in a cold run (about 170 s down to 25 s each).
_LONGEST_FIRST = ("test_gradient.py", "test_reproduce.py", "test_ilqr.py", "test_tuning.py", "test_mpc.py",
                  "test_uncertain_sweep.py", "test_fast_path.py", "test_examples.py", "test_permass.py",
                  "test_discretisation.py", "test_cli.py", "test_benchmarks_smoke.py", "test_wind.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
