"""Input checks for the user-facing functions: they run on concrete values only.

Inside `jit`, `vmap` or `grad` the values are tracers and the checks are
skipped, so checked functions stay composable.
"""

from __future__ import annotations

import jax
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


def check_finite(name: str, value) -> None:
    """Raise ValueError naming the first non-finite entry of a concrete array."""
    if not is_concrete(value):
        return
    array = np.asarray(value)
    bad = ~np.isfinite(array)
    if np.any(bad):
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}{list(index)} = {array[index]!r} is not finite")
