"""Progress of long work (sweeps, tuning, reproduce stages), reported to a callback, never printed.

The library calls `progress(ProgressEvent(...))` when a caller passes a
callback; the CLI renders the events as progress bars on stderr.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple


class ProgressEvent(NamedTuple):
    """One step of a long task."""

    task: str  # what is running: "montecarlo", "tune", "reproduce", ...
    done: float  # units finished so far
    total: float  # units in all; 0: a message of its own (a warning, a note), no progress
    unit: str  # what a unit is: "chunk", "step", "stage"
    message: str  # one line for people about the unit just finished or started


ProgressCallback = Callable[[ProgressEvent], None]


def notify(progress: ProgressCallback | None, task: str, done: float, total: float, unit: str,
           message: str) -> None:
    """Send one event to `progress` (nothing when it is None)."""
    if progress is not None:
        progress(ProgressEvent(task, float(done), float(total), unit, message))
