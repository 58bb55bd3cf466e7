"""Result files written whole and strict: a temporary file renamed over the target, JSON without NaN tokens.

An interrupted write leaves the previous file (or none), never half a file
that could pass for a result. JSON is standard: a non-finite number is
written as null (the surrounding record says why, e.g. a solver status).
"""

from __future__ import annotations

import io
import json
import math
import os
import secrets
from pathlib import Path

import numpy as np


def strict_json(value):
    """`value` as plain JSON data: NumPy scalars and arrays converted, non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    if isinstance(value, np.generic) or hasattr(value, "__array__"):  # NumPy and JAX arrays and scalars
        value = np.asarray(value)
        return strict_json(value.tolist()) if value.ndim else strict_json(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _replace_with(path: Path, data: bytes) -> None:
    """Write `data` to a temporary file beside `path` named for this process, then rename it over `path`.

    The temporary name (`<name>.<pid>.<random>.partial`) is this write's
    alone, so two writers never write into one temporary file; a failed
    write removes it.
    """
    path = Path(path)
    partial = path.with_name(f"{path.name}.{os.getpid()}.{secrets.token_hex(4)}.partial")
    try:
        with open(partial, "xb") as file:
            file.write(data)
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def write_bytes(path, data: bytes) -> None:
    """Write `data` whole (temporary file, then rename)."""
    _replace_with(Path(path), data)


def write_text(path, text: str) -> None:
    """Write `text` whole (temporary file, then rename)."""
    _replace_with(Path(path), text.encode())


def write_json(path, data) -> None:
    """Strict JSON (`strict_json`), indented, written whole."""
    write_text(path, json.dumps(strict_json(data), indent=2, allow_nan=False) + "\n")


def save_npz(path, **arrays) -> None:
    """`numpy.savez` written whole."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    _replace_with(Path(path), buffer.getvalue())


def load_json(path, what: str, advice: str = "") -> dict:
    """Read a JSON file; a missing, truncated or corrupt one raises ValueError naming `what` and its path.

    `advice` (e.g. "delete it, or rerun with --overwrite") ends the message
    of a corrupt file, where the caller has a remedy to offer.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{what} {path} does not exist") from None
    except UnicodeDecodeError as error:
        raise ValueError(f"{what} {path} is not a text file ({error})" + (f": {advice}" if advice else "")) \
            from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{what} {path} is corrupt ({error})" + (f": {advice}" if advice else "")) from None
