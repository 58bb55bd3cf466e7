"""A Monte Carlo sweep's per-run metrics and verdict rules, each declared once, in a table.

`METRICS`: for each per-run metric, how a run computes it inside the batch
(`batch.run_batch`), its columns in montecarlo_runs.csv, how the runs of a
mass reduce it in montecarlo.json's "masses", and its columns in Table 6.
`RunMetrics`, the CSV columns, the per-mass keys and Table 6's columns are
derived from it (`report`), so a new metric is one entry here.

`RULES`: for each verdict rule, its verdict, what it means with a sweep's
settings and the runs it applies to (per-run metrics against
`config.VerdictThresholds`); a run
gets the first rule that applies (the last applies to every run). The
rule descriptions in montecarlo.json and the verdicts are derived from it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from ...control import ilqr
from ...model.geometry import ANGLES, THRUSTS, State
from ...model.params import Params
from ...model.uncertainty import PHYSICAL_PARAMETERS
from .. import metrics
from .config import SweepConfig, VerdictThresholds


class FlownRun(NamedTuple):
    """What a metric is computed from: one run inside the batch (a pytree)."""

    states: jnp.ndarray  # (N + 1, 14) the flown trajectory
    controls: jnp.ndarray  # (N, 4) the applied controls, N and rad
    params: Params  # the plant
    command_xy: jnp.ndarray  # (2,) the terminal command of (x_s, y_s), m
    window: jnp.ndarray  # samples of the saturation window (`batch.window_steps`), traced
    solution: ilqr.ILQRSolution  # the run's iLQR design (the law of the "ilqr" controller)
    wind: Any = None  # the run's wind profile (`wind.TabulatedWind`), or None: still air
    dt: float = 0.01  # the sampling time, s
    tensions: Any = None  # (N, 2) the flight's cable tensions, N (`simulate(..., tensions=True)`)
    controller_outputs: Any = ()  # the controller's record per sample (`SimulationResult.controller_outputs`)


class Table6Columns(NamedTuple):
    """A metric's four columns in Table 6: ours (its per-mass statistics) and the paper's, as printed."""

    headers: tuple[str, str, str, str]  # ours (mean ± std), our 95 % CI, the paper's, the paper's CI
    scale: float  # the table prints value / scale
    paper_spec: str  # format of the paper's numbers (ours: 3 significant digits)
    paper: dict  # {payload kg: (mean, std, (ci95 low, ci95 high))}, the paper's Table 6


def _real(value) -> str:
    return repr(float(value))


def _whole(value) -> str:
    return str(int(value))


def _status_label(value) -> str:
    return ilqr.status_name(value)


class Metric(NamedTuple):
    """One per-run metric, declared once: what it is, how a run computes it, where it is reported."""

    name: str  # the `RunMetrics` field, the chunk files' array and the montecarlo.json key
    unit: str
    description: str
    compute: Callable[[FlownRun], jnp.ndarray]  # the run's value (traced, inside the batch)
    csv: tuple[str, ...] = ()  # montecarlo_runs.csv columns: one, or one per entry of the last axis
    csv_format: Callable[[Any], str] = _real  # one entry as CSV text (default: a float's repr)
    per_mass: Callable[[np.ndarray], Any] | None = None  # the runs of a mass -> montecarlo.json's value
    json_key: tuple[str, ...] = ()  # where per_mass goes in the mass's record; () = (name,)
    table6: Table6Columns | None = None  # needs per_mass = statistics


QUANTILES = (0.05, 0.5, 0.95)


def _statistics(values) -> dict:
    """Mean, std, 95 % CI, count and excluded (non-finite) of a mass's runs (`metrics.summary_statistics`),
    and the smallest, the largest and the `QUANTILES` (q05, q50, q95) of the finite ones (None if none)."""
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    spread = dict.fromkeys(["min", *(f"q{round(100 * q):02d}" for q in QUANTILES), "max"])
    if finite.size:
        spread = dict(zip(spread, [float(v) for v in np.quantile(finite, (0.0, *QUANTILES, 1.0))]))
    return metrics.summary_statistics(values)._asdict() | spread


def _finite_max(values) -> float:
    """The largest finite value (NaN when none is finite)."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(values.max()) if values.size else float("nan")


def _thrust_maxima(values) -> dict:
    return {"P1": _finite_max(values[:, 0]), "P2": _finite_max(values[:, 1])}


def _count(values) -> int:
    return int(np.sum(values))


def _thrusts(run: FlownRun) -> jnp.ndarray:
    return run.controls[:, THRUSTS]


def _saturation_fraction(run: FlownRun) -> jnp.ndarray:
    thrusts = _thrusts(run)
    at_max = jnp.any(thrusts >= run.params.thrust_max, axis=1)
    in_window = jnp.arange(thrusts.shape[0]) >= thrusts.shape[0] - run.window
    late_at_max = (at_max & in_window).astype(thrusts.dtype)
    return jnp.sum(late_at_max) / jnp.asarray(run.window, thrusts.dtype)


def _min_tension(run: FlownRun) -> jnp.ndarray:
    return jnp.min(run.tensions)


def _plant(run: FlownRun) -> jnp.ndarray:
    dtype = run.states.dtype
    return jnp.stack([jnp.asarray(getattr(run.params, name), dtype) for name in PHYSICAL_PARAMETERS])


def _mean_wind(run: FlownRun) -> jnp.ndarray:
    if run.wind is None:
        return jnp.zeros((), run.states.dtype)
    times = run.dt * jnp.arange(run.controls.shape[0], dtype=run.states.dtype)
    return jnp.mean(run.wind(times)).astype(run.states.dtype)


def _fallbacks(run: FlownRun) -> jnp.ndarray:
    fallback = getattr(run.controller_outputs, "fallback", None)
    return jnp.zeros((), jnp.int32) if fallback is None else jnp.sum(fallback.astype(jnp.int32))


def _saturated(run: FlownRun) -> jnp.ndarray:
    thrusts = _thrusts(run)
    return jnp.any((thrusts >= run.params.thrust_max) | (thrusts <= run.params.thrust_min))


# Paper Table 6 (mean, sigma, CI) per payload, kg.
_PAPER_POSITION_ERROR = {  # m
    200.0: (0.031, 0.005, (0.029, 0.033)), 300.0: (0.042, 0.007, (0.039, 0.045)),
    400.0: (0.055, 0.009, (0.051, 0.059)), 500.0: (0.064, 0.012, (0.059, 0.069)),
    510.0: (0.068, 0.018, (0.060, 0.076)),
}
_PAPER_THETA1_ERROR = {  # deg
    200.0: (5.20e-4, 0.80e-4, (4.85e-4, 5.55e-4)), 300.0: (6.00e-4, 1.00e-4, (5.56e-4, 6.44e-4)),
    400.0: (7.20e-4, 1.30e-4, (6.63e-4, 7.77e-4)), 500.0: (8.60e-4, 1.80e-4, (7.81e-4, 9.39e-4)),
    510.0: (1.00e-3, 0.25e-3, (8.90e-4, 11.1e-4)),
}

METRICS = (
    Metric("position_error_m", "m", "e_p = |(x_s, y_s)_N - command| (Eq. 36)",
           lambda run: metrics.terminal_position_error(run.states, run.command_xy),
           csv=("position_error_m",), per_mass=_statistics,
           table6=Table6Columns(("e_p ours (m)", "95 % CI ours", "e_p paper", "CI paper"), 1.0, ".3f",
                                _PAPER_POSITION_ERROR)),
    Metric("theta1_error_deg", "deg", "|theta1_N|",
           lambda run: jnp.degrees(metrics.terminal_angle_error(run.states, State.THETA1)),
           csv=("theta1_error_deg",), per_mass=_statistics,
           table6=Table6Columns(("theta1 ours (1e-4 deg)", "CI ours", "theta1 paper", "CI paper"), 1e-4,
                                ".2f", _PAPER_THETA1_ERROR)),
    Metric("max_thrust_N", "N", "(.., 2) largest applied P1, P2", lambda run: jnp.max(_thrusts(run), axis=0),
           csv=("max_P1_N", "max_P2_N"), per_mass=_thrust_maxima),
    Metric("max_angle_deg", "deg", "largest |eps|, |theta_i|, |eta_i| over the run",
           lambda run: jnp.degrees(jnp.max(jnp.abs(run.states[:, ANGLES]))),
           csv=("max_angle_deg",)),
    Metric("saturation_fraction", "1", "share of the last window's samples with a thrust at P_max",
           _saturation_fraction, csv=("saturation_fraction",)),
    Metric("saturated", "bool", "a thrust at P_min or P_max at some sample", _saturated,
           csv=("saturated",), csv_format=_whole, per_mass=_count),
    Metric("diverged", "bool", "a non-finite state", lambda run: ~jnp.all(jnp.isfinite(run.states)),
           csv=("diverged",), csv_format=_whole, per_mass=_count, json_key=("counts", "diverged")),
    Metric("converged", "bool", "the iLQR behind the run's law converged",
           lambda run: run.solution.status == ilqr.SolverStatus.CONVERGED,
           csv=("converged",), csv_format=_whole, per_mass=_count),
    Metric("solver_status", "code", "ilqr status code of that design", lambda run: run.solution.status,
           csv=("solver_status",), csv_format=_status_label),
    Metric("solver_iterations", "1", "its accepted iterations", lambda run: run.solution.iterations,
           csv=("solver_iterations",), csv_format=_whole),
    Metric("min_tension_N", "N", "smallest tension of either cable over the run (`model.tension`)",
           _min_tension, csv=("min_tension_N",), per_mass=_statistics),
    Metric("plant", "SI", f"(.., {len(PHYSICAL_PARAMETERS)}) the flown plant's physical parameters",
           _plant, csv=tuple(f"plant_{name}" for name in PHYSICAL_PARAMETERS)),
    Metric("mean_wind_m_s", "m/s", "mean V_air over the run (drawn mean wind plus turbulence)", _mean_wind,
           csv=("mean_wind_m_s",)),
    Metric("replan_fallbacks", "1", "failed re-plans of a receding-horizon law, each flown on with the "
           "previous plan's law (0 for a law that never re-plans)", _fallbacks, csv=("replan_fallbacks",),
           csv_format=_whole, per_mass=_count),
)

RunMetrics = NamedTuple("RunMetrics", [(metric.name, jnp.ndarray) for metric in METRICS])
RunMetrics.__doc__ = ("Per-run results (leading axis: runs), computed in the batch, a field per `METRICS` "
                      "entry:\n\n" + "\n".join(f"- {m.name} ({m.unit}): {m.description}" for m in METRICS))


def run_metrics(run: FlownRun) -> RunMetrics:
    """Every metric of one run (inside the batch)."""
    return RunMetrics(*(metric.compute(run) for metric in METRICS))


VERDICTS = ("stable", "offset", "marginally stable", "unstable", "model invalid")  # in order of severity
STABLE, OFFSET, MARGINAL, UNSTABLE, INVALID = range(5)


class Rule(NamedTuple):
    """A verdict rule: a run gets the verdict of the first rule in `RULES` that applies to it."""

    name: str  # as written in the outputs (verdict_rule, rules, montecarlo_runs.csv)
    verdict: int  # STABLE, OFFSET, MARGINAL, UNSTABLE or INVALID
    describe: Callable[[SweepConfig], str]  # what the rule means with a sweep's thresholds
    applies: Callable[[dict, VerdictThresholds], np.ndarray]  # (per-run metrics, NumPy; thresholds) -> bool


def _above(name: str, verdict: int, metric: str, threshold: str, text: str, nan_applies=False) -> Rule:
    """The rule of the runs whose `metric` is above the `threshold` field of `VerdictThresholds`.

    `text` says what that means, "{}" standing for the threshold; with
    `nan_applies` a NaN value counts as above it.
    """
    def describe(config: SweepConfig) -> str:
        return f"{VERDICTS[verdict]}: " + text.format(f"{getattr(config.verdict, threshold):g}")

    def applies(runs: dict, thresholds: VerdictThresholds) -> np.ndarray:
        value, limit = runs[metric], getattr(thresholds, threshold)
        return ~(value <= limit) if nan_applies else value > limit

    return Rule(name, verdict, describe, applies)


def _saturated_text(config: SweepConfig) -> str:
    return (f"marginally stable: a thrust at P_max for more than "
            f"{100 * config.verdict.marginal_saturation_fraction:g} % of the last "
            f"{config.marginal_window_s:g} s")


def _settled_text(config: SweepConfig) -> str:
    return (f"stable: settled within {config.verdict.settled_position_error_m:g} m and "
            f"{config.verdict.settled_angle_error_deg:g} deg")


def _every_run(runs: dict, _) -> np.ndarray:
    return np.ones(np.shape(runs["diverged"]), bool)


_TERMINAL_ERROR = "terminal position error above {} m"

def _slack_text(config: SweepConfig) -> str:
    return (f"model invalid: a cable tension below {config.verdict.slack_tension_N:g} N at some sample "
            "(a real cable goes slack; the rigid-cable model does not hold)")


RULES = (
    Rule("slack", INVALID, _slack_text, lambda r, t: r["min_tension_N"] < t.slack_tension_N),
    Rule("diverged", UNSTABLE, lambda c: "unstable: a non-finite state",
         lambda r, t: r["diverged"] | ~np.isfinite(r["position_error_m"])),
    _above("tumbled", UNSTABLE, "max_angle_deg", "unstable_angle_deg",
           "an angle (eps, theta_i, eta_i) above {} deg at some time", nan_applies=True),
    _above("lost", UNSTABLE, "position_error_m", "unstable_position_error_m", _TERMINAL_ERROR),
    Rule("saturated", MARGINAL, _saturated_text,
         lambda r, t: r["saturation_fraction"] > t.marginal_saturation_fraction),
    _above("swung", MARGINAL, "max_angle_deg", "marginal_angle_deg", "an angle above {} deg at some time"),
    _above("far", MARGINAL, "position_error_m", "marginal_position_error_m", _TERMINAL_ERROR),
    _above("position_offset", OFFSET, "position_error_m", "settled_position_error_m", _TERMINAL_ERROR),
    _above("angle_offset", OFFSET, "theta1_error_deg", "settled_angle_error_deg",
           "terminal |theta1| above {} deg", nan_applies=True),
    Rule("settled", STABLE, _settled_text, _every_run),
)
