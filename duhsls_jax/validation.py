"""Input checks for the user-facing functions.

What the shapes and the static settings decide (shapes, the horizon's
sampling time, memory) is checked always, at trace time too. What depends
on values is checked on concrete values here; inside `jit`, `vmap` or
`grad` those are tracers, and the traced entry points (`ilqr.design`) turn
the same rules into a status instead (`all_finite`), so checked functions
stay composable and a traced invalid input never gives a silent number.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(value) -> bool:
    """True when `value` holds numbers now (not a tracer, not a placeholder)."""
    leaves = jax.tree_util.tree_leaves(value)
    return bool(leaves) and not any(isinstance(x, jax.core.Tracer) for x in leaves)


def check_shape(name: str, value, shape: tuple) -> None:
    """Raise ValueError unless `value` has exactly `shape` (static: always checked)."""
    actual = np.shape(value)
    if actual != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {actual}")


def check_count(name: str, value) -> None:
    """Raise ValueError unless `value` is a whole number >= 1 (a static setting: always checked)."""
    if int(value) != value or value < 1:
        raise ValueError(f"{name} = {value!r} must be a whole number >= 1")


def horizon_steps(duration: float, ts: float, at_least: int = 1) -> int:
    """The sampling steps N = round(duration / ts) of a horizon of `duration` s sampled every `ts` s.

    The one check of a study's horizon (scenarios, Monte Carlo, tuning,
    reproduce): a positive sampling time and at least `at_least` steps.

    Raises:
        ValueError: ts is not > 0, or the horizon holds fewer than `at_least` steps.
    """
    if not ts > 0:
        raise ValueError(f"time step ts = {ts!r} s must be > 0")
    ratio = duration / ts
    if not (np.isfinite(ratio) and round(ratio) >= at_least):
        raise ValueError(f"duration = {duration} s and ts = {ts} s must give at least {at_least} whole "
                         f"step(s): duration / ts = {ratio:g}")
    return int(round(ratio))


def check_finite(name: str, value) -> None:
    """Raise ValueError naming the first non-finite entry of a concrete array."""
    if not is_concrete(value):
        return
    array = np.asarray(value)
    bad = ~np.isfinite(array)
    if np.any(bad):
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}{list(index)} = {array[index].item()!r} is not finite")


def all_finite(tree):
    """Whether every entry of every float leaf of `tree` is finite: a bool array, traced or not."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(jnp.result_type(x), jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def check_sampling_time(problem_ts: float | None, dt: float, steps: int) -> None:
    """Raise ValueError unless a horizon of `steps` steps built for `problem_ts` s is stepped at `dt` s.

    `problem_ts` is the problem's static sampling time (None: not recorded,
    nothing to check); the message gives both horizons in seconds.
    """
    if problem_ts is not None and abs(problem_ts - dt) > 1e-12 * dt:
        raise ValueError(f"the problem was built for ts = {problem_ts} s but the config steps dt = {dt} s: "
                         f"its horizon of {steps} steps would be {steps * dt:g} s instead of "
                         f"{steps * problem_ts:g} s")


def check_real_number(name: str, value, *, positive: bool = False) -> float:
    """A finite real scalar as a float (ints converted); ValueError naming `name`, the value and the rule."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        array = np.asarray(value) if not isinstance(value, str) else None
        if array is None or array.shape != () or array.dtype.kind not in "iuf":
            raise ValueError(f"{name} = {value!r} must be a real number")
        value = array.item()
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{name} = {value!r} must be finite")
    if positive and not value > 0:
        raise ValueError(f"{name} = {value!r} must be > 0")
    return value


def check_float_array(name: str, value) -> None:
    """Raise ValueError unless a concrete array holds real floats (ints, bools, complex, objects refused)."""
    if not is_concrete(value):
        return
    kind = np.asarray(value).dtype.kind
    if kind != "f":
        raise ValueError(f"{name} has dtype {np.asarray(value).dtype}: it must be a real float array "
                         "(convert with numpy.asarray(..., dtype=float))")


MEMORY_FRACTION = 0.5  # of the device's memory (where JAX reports it) or of the machine's


def total_memory_bytes() -> float:
    """Memory of JAX's default device where it reports one (a GPU's), else the machine's physical memory."""
    stats = jax.local_devices()[0].memory_stats() or {}  # under jax.distributed, a device of this process
    if stats.get("bytes_limit"):
        return float(stats["bytes_limit"])
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def memory_limit_gb(limit_gb: float | None = None) -> float:
    """The most memory one call may ask for, GB: `limit_gb`, else `MEMORY_FRACTION` of the total memory."""
    if limit_gb is None:
        return MEMORY_FRACTION * total_memory_bytes() / 1e9
    return check_real_number("memory_limit_gb", limit_gb, positive=True)


def check_memory(what: str, estimate_bytes: float, limit_gb: float | None = None) -> None:
    """Refuse work whose arrays would need more than `memory_limit_gb(limit_gb)`, naming both figures.

    Called with the shapes alone, before anything is traced or compiled.
    """
    limit = memory_limit_gb(limit_gb)
    if estimate_bytes > limit * 1e9:
        raise ValueError(f"{what} would need about {estimate_bytes / 1e9:.3g} GB of arrays, above the "
                         f"limit of {limit:.3g} GB (raise it with memory_limit_gb= or the CLI's "
                         "--memory-limit-gb, or use fewer steps)")


# Numbers held per horizon step by an iLQR solve, an estimate from its arrays: A, B, K, k (about 310), the
# trajectory and its line-search copy, and the RK4 stage Jacobians of the linearisation (about 1000).
SOLVE_NUMBERS_PER_STEP = 1500


def solve_memory_bytes(steps: int, dtype=np.float64) -> float:
    """The bytes of arrays an iLQR solve of `steps` horizon steps in `dtype` holds (an estimate)."""
    return float(SOLVE_NUMBERS_PER_STEP) * steps * np.dtype(dtype).itemsize


def check_solve_memory(steps: int, dtype=np.float64, limit_gb: float | None = None, what: str = "") -> None:
    """`check_memory` of an iLQR solve of `steps` steps, from the horizon alone (nothing built yet).

    Every entry point that solves calls it before it builds a problem, a
    guess or a trace; `what` (e.g. the flags the horizon came from) leads
    the message.
    """
    check_memory(f"{what}an iLQR solve of {steps} steps", solve_memory_bytes(steps, dtype), limit_gb)
