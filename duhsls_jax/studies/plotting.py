"""Figures in the spirit of the paper's, one function per figure; inputs are NumPy arrays.

Every function writes a PNG and returns its path. Angles are plotted in
degrees, positions in m, thrusts in N, time in s.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..model.geometry import COORDINATE_NAMES, State  # noqa: E402

_LABELS = {
    "x_s": "x_s (m)", "y_s": "y_s (m)", "eps": "epsilon (deg)", "theta1": "theta1 (deg)",
    "theta2": "theta2 (deg)", "eta1": "eta1 (deg)", "eta2": "eta2 (deg)",
}
_ANGLE = {"eps", "theta1", "theta2", "eta1", "eta2"}
_INDEX = {name: i for i, name in enumerate(COORDINATE_NAMES)}


def _coordinate(states, name):
    values = states[:, _INDEX[name]]
    return np.degrees(values) if name in _ANGLE else values


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def open_loop_figure(times, states, path) -> Path:
    """Figure 5's layout: the seven coordinates and their rates against time."""
    fig, axes = plt.subplots(7, 2, figsize=(10, 14), sharex=True)
    for i, name in enumerate(COORDINATE_NAMES):
        scale = 180.0 / np.pi if name in _ANGLE else 1.0
        unit = "deg" if name in _ANGLE else "m"
        axes[i, 0].plot(times, scale * states[:, i])
        axes[i, 0].set_ylabel(f"{name} ({unit})")
        axes[i, 1].plot(times, scale * states[:, 7 + i])
        axes[i, 1].set_ylabel(f"d{name}/dt ({unit}/s)")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("Open-loop response from Table 4, constant hover thrust, lambda = 0")
    return _save(fig, path)


def compare_states_figure(runs: dict, names, path, title="", reference=None) -> Path:
    """One panel per coordinate in `names`, one line per controller in `runs`.

    Args:
        runs: {label: (times (N+1,), states (N+1, 14))}.
        names: coordinate names, e.g. ("x_s", "y_s", "theta1", "theta2").
        reference: optional (times, states) of the command, drawn dashed.
    """
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.4 * len(names)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names):
        for label, (times, states) in runs.items():
            ax.plot(times, _coordinate(states, name), label=label)
        if reference is not None:
            ax.plot(reference[0], _coordinate(reference[1], name), "k--", lw=1, label="command")
        ax.set_ylabel(_LABELS[name])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def controls_figure(runs: dict, path, title="") -> Path:
    """Figure 10's layout: P1, P2 (N) and lambda1, lambda2 (deg) per controller.

    Args:
        runs: {label: (times (N,), controls (N, 4))}.
    """
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    labels = ("P1 (N)", "P2 (N)", "lambda1 (deg)", "lambda2 (deg)")
    for j, ax in enumerate(axes.T.ravel()):
        for label, (times, controls) in runs.items():
            values = controls[:, j] if j < 2 else np.degrees(controls[:, j])
            ax.plot(times, values, label=label)
        ax.set_ylabel(labels[j])
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def trajectory_figure(runs: dict, reference, path, title="") -> Path:
    """Load-centroid path in the x-y plane (Figures 13a, 15a, 17a)."""
    fig, ax = plt.subplots(figsize=(6, 5))
    for label, (_, states) in runs.items():
        ax.plot(states[:, State.X_S], states[:, State.Y_S], label=label)
    ax.plot(reference[:, State.X_S], reference[:, State.Y_S], "k--", lw=1, label="command")
    ax.set_xlabel("x_s (m)")
    ax.set_ylabel("y_s (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def series_figure(series: dict, path, xlabel, ylabel, title="") -> Path:
    """Generic lines {label: (x, y)} (tracking errors, cost curves, Figure 12 panels)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, (x, y) in series.items():
        ax.plot(x, y, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return _save(fig, path)
