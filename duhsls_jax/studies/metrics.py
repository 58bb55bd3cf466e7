"""Performance metrics: Table 5 peaks, Eq. (44) tracking errors, Monte Carlo statistics (Eq. 37-38).

Inputs are arrays (NumPy or JAX). Histories follow `simulate`: times (N + 1,)
in s, states (N + 1, 14) in m, rad, m/s, rad/s, controls (N, 4) in N and rad.
The element-wise errors (`tracking_error`, `terminal_position_error`,
`terminal_angle_error`) are `jax.numpy` maths, so they work under `jit` and
`vmap` over a batch of runs; the rest search or filter data and return Python
floats from NumPy.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..model.geometry import STATE_NAMES, Control, State

CI95_Z = 1.96  # normal quantile of the paper's 95 % confidence interval


def _floating(array):
    """A JAX array of `array`, in its own floating dtype (integers become the default float)."""
    array = jnp.asarray(array)
    return array if jnp.issubdtype(array.dtype, jnp.floating) else array.astype(float)


def _vector(name, value):
    array = np.asarray(value, dtype=float)
    if array.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {array.shape}")
    return array


def _times_and_signal(times, signal):
    times, signal = _vector("times", times), _vector("signal", signal)
    if times.shape != signal.shape:
        raise ValueError(f"times {times.shape} and signal {signal.shape} must have the same shape")
    if times.size == 0:
        raise ValueError("times and signal must not be empty")
    return times, signal


class Table5Peak(NamedTuple):
    """Table 5's kappa of one signal (see `table5_peaks`)."""

    kappa: float  # |signal| at the chosen peak (|final| without oscillation), units of the signal
    value: float  # the signal there, signed (`final` without oscillation)
    time: float  # when, s (the last sample without oscillation)
    index: int  # sample index (the last sample without oscillation)
    oscillatory: bool  # False: no significant half-cycle after the first crossing
    significant: int  # number of significant half-cycles after the first crossing


def _half_cycles(deviation):
    """(start, stop) index pairs of the runs where `deviation` keeps one sign.

    Exact zeros join the half-cycle before them (leading zeros the first one),
    so a sample that lands on the final value does not split a half-cycle.
    """
    sign = np.sign(deviation)
    nonzero = np.flatnonzero(sign)
    if nonzero.size == 0:
        return [(0, deviation.size)]
    last_nonzero = np.maximum.accumulate(np.where(sign != 0, np.arange(sign.size), nonzero[0]))
    filled = sign[last_nonzero]
    edges = np.flatnonzero(np.diff(filled)) + 1
    bounds = np.concatenate([[0], edges, [deviation.size]])
    return list(zip(bounds[:-1], bounds[1:]))


def table5_peaks(times, signal, *, final=None, fraction: float = 0.1, floor: float = 0.0) -> Table5Peak:
    """The peak "in the last significant oscillation before convergence" (Table 5's kappa).

    Definition. Let d = signal - final. Split the run into half-cycles, the
    runs of samples between crossings of the final value (sign changes of d;
    a sample exactly at the final value joins the half-cycle before it), and
    give each its peak, the sample of largest |d| in it. Let A be the largest
    peak of the whole run (the initial transient included). The oscillation
    is the half-cycles after the first crossing; one of them is significant
    when its peak |d| >= max(fraction * A, floor). kappa is |signal| at the
    peak of the last significant one.

    Measuring the threshold against the whole run's largest peak keeps the
    result from depending on whether the initial offset happens to cross the
    final value first (a short opposite-signed blip at t = 0 would otherwise
    make the first big swing the reference).

    Without a significant oscillation (d never crosses zero, as in a
    monotone decay, or every later half-cycle is below the threshold) there
    is no oscillation peak: kappa is |final|, i.e. 0 for a signal that
    converges to 0, `oscillatory` is False, and index and time are the last
    sample's. A constant signal gives |signal|.

    Args:
        times: (N,) sample times, s.
        signal: (N,) e.g. a swing or pitch angle (any unit; the result has it).
        final: the converged value; default the last sample. Pass the command
            (0 in the hover case) when the run ends still oscillating.
        fraction: significance threshold relative to A (default 10 %).
        floor: absolute significance threshold, units of the signal.

    Returns:
        Table5Peak.

    Raises:
        ValueError: wrong shapes or an empty signal.
    """
    times, signal = _times_and_signal(times, signal)
    final = float(signal[-1] if final is None else final)
    deviation = signal - final
    cycles = _half_cycles(deviation)
    peaks = np.array([start + int(np.argmax(np.abs(deviation[start:stop]))) for start, stop in cycles])
    size = np.abs(deviation[peaks])
    threshold = max(fraction * size.max(), floor)
    significant = 1 + np.flatnonzero(size[1:] >= threshold)
    if significant.size == 0 or size[significant[-1]] == 0:
        last = times.size - 1
        return Table5Peak(abs(final), final, float(times[last]), last, False, 0)
    index = int(peaks[significant[-1]])
    return Table5Peak(
        kappa=float(abs(signal[index])),
        value=float(signal[index]),
        time=float(times[index]),
        index=index,
        oscillatory=True,
        significant=int(significant.size),
    )


class ControlPeaks(NamedTuple):
    """Table 5's u_sigma."""

    P1: float  # largest thrust P1, N
    P2: float  # largest thrust P2, N
    lambda1: float  # lambda1 of largest magnitude, signed, deg
    lambda2: float  # lambda2 of largest magnitude, signed, deg


def _signed_extreme(values):
    return float(values[int(np.argmax(np.abs(values)))])


def peak_controls(controls) -> ControlPeaks:
    """Table 5's u_sigma from a control history (N, 4) [P1 (N), P2 (N), lambda1 (rad), lambda2 (rad)].

    Returns the largest P1 and P2 (N) and, for each thrust angle, the signed
    value of largest magnitude (deg). Pass the applied (saturated) controls.
    """
    controls = np.asarray(controls, dtype=float)
    if controls.ndim != 2 or controls.shape[1] != 4 or controls.shape[0] == 0:
        raise ValueError(f"controls must have shape (N, 4) with N >= 1, got {controls.shape}")
    return ControlPeaks(
        P1=float(controls[:, Control.P1].max()),
        P2=float(controls[:, Control.P2].max()),
        lambda1=math.degrees(_signed_extreme(controls[:, Control.LAMBDA1])),
        lambda2=math.degrees(_signed_extreme(controls[:, Control.LAMBDA2])),
    )


def tracking_error(states, reference):
    """Eq. (44): e(t_i) = sqrt((x_s - x_s^c)^2 + (y_s - y_s^c)^2), m.

    Args:
        states: (..., 14) (or any last axis starting x_s, y_s), m.
        reference: (..., >= 2) commanded states or positions, broadcast with
            `states`; only its first two entries (x_s^c, y_s^c) are used.

    Returns:
        (...,) load position error, m.
    """
    states = _floating(states)
    reference = jnp.asarray(reference, states.dtype)
    return jnp.hypot(states[..., State.X_S] - reference[..., State.X_S],
                     states[..., State.Y_S] - reference[..., State.Y_S])


class SteadyStateStats(NamedTuple):
    """e_ss and sigma_ss^2 of Eq. (44)."""

    mean: float  # e_ss, units of the error (m)
    variance: float  # sigma_ss^2, population variance, units squared (m^2)
    t_steady: float  # start of the averaging window, s
    count: int  # samples averaged


def steady_state_stats(times, error, t_steady=None) -> SteadyStateStats:
    """Steady-state mean e_ss and population variance sigma_ss^2 of an error history (Eq. 44).

    Eq. (44) averages over t_i in [0, 50] s, the whole trajectory-tracking run,
    although the text calls t_s "the time when the system enters the steady
    state". The default follows the printed formula; pass `t_steady` for the
    window t >= t_steady, e.g. a settling time
    `settling_time(times, error, 0.0, band)`.

    Args:
        times: (N,) s.
        error: (N,) e.g. `tracking_error`, m.
        t_steady: None (default: every sample) or the window start, s.

    Returns:
        SteadyStateStats.

    Raises:
        ValueError: wrong shapes, or no sample at t >= t_steady (an infinite
            settling time, say).
    """
    times, error = _times_and_signal(times, error)
    start = times[0] if t_steady is None else float(t_steady)
    window = error[times >= start]
    if window.size == 0:
        raise ValueError(f"no samples at t >= t_steady = {start!r} s (run ends at {times[-1]!r} s)")
    mean = window.mean()
    return SteadyStateStats(float(mean), float(np.mean((window - mean) ** 2)), float(start), int(window.size))


def terminal_position_error(states, command_xy):
    """Eq. (36): sqrt((x_s,N - x_s^c)^2 + (y_s,N - y_s^c)^2), m, at the last state.

    Args:
        states: (..., N + 1, 14); a batch of runs gives a batch of errors.
        command_xy: (2,) or (..., 2) commanded load position (x_s^c, y_s^c), m.
    """
    return tracking_error(_floating(states)[..., -1, :], command_xy)


def terminal_angle_error(states, index, command=0.0):
    """|state_index,N - command| at the last state (the paper's e_theta1 with `State.THETA1`), rad.

    Args:
        states: (..., N + 1, 14).
        index: state index (`State.THETA1` for theta1) or name from `STATE_NAMES` ("theta1").
        command: commanded value, rad (0 in the paper).
    """
    if isinstance(index, str):
        index = STATE_NAMES.index(index)
    states = _floating(states)
    return jnp.abs(states[..., -1, index] - jnp.asarray(command, states.dtype))


class SteadyStateError(NamedTuple):
    """Mean deviation from the command over the last window."""

    mean: float  # mean(signal - command), signed, units of the signal
    relative_percent: float  # 100 mean / scale, %
    scale: float  # the reference for `relative_percent`, units of the signal


def steady_state_error(times, signal, command, window_s: float, *, scale=None) -> SteadyStateError:
    """Steady-state error of one state under a persistent disturbance (the wind cases).

    The mean of signal - command over the last `window_s` seconds
    (t >= t_end - window_s), signed, and the same in % of `scale`.

    Args:
        times: (N,) s.
        signal: (N,) e.g. x_s (m) or theta1 (rad).
        command: the commanded value, units of the signal.
        window_s: averaging window at the end of the run, s.
        scale: reference for the relative error; default the initial
            deviation |signal[0] - command| (10 m for x_s and 10 deg for
            theta1 in the Table 4 hover case), so that the relative error
            says how much of the manoeuvre is left undone. Zero gives NaN.

    Returns:
        SteadyStateError.

    Raises:
        ValueError: wrong shapes or a non-positive window.
    """
    times, signal = _times_and_signal(times, signal)
    if not window_s > 0:
        raise ValueError(f"window_s = {window_s!r} must be > 0")
    window = signal[times >= times[-1] - window_s] - command
    mean = float(window.mean())
    scale = float(abs(signal[0] - command)) if scale is None else float(scale)
    relative = 100.0 * mean / scale if scale != 0 else math.nan
    return SteadyStateError(mean, relative, scale)


class SummaryStatistics(NamedTuple):
    """Monte Carlo statistics of Eq. (37)-(38) and the 95 % confidence interval."""

    mean: float  # mu, units of the samples
    std: float  # sigma, population standard deviation (1/N)
    ci95_low: float  # mu - 1.96 sigma / sqrt(N)
    ci95_high: float  # mu + 1.96 sigma / sqrt(N)
    count: int  # N, finite samples used
    excluded: int  # samples left out because they are NaN or infinite (diverged runs)


def summary_statistics(samples) -> SummaryStatistics:
    """Mean, population standard deviation and 95 % CI of Monte Carlo samples (Eq. 37-38).

    mu = 1/N sum e_i, sigma = sqrt(1/N sum (e_i - mu)^2), CI = mu -+ 1.96 sigma / sqrt(N).
    Non-finite samples (NaN or +-inf, e.g. diverged runs) are left out and
    counted in `excluded`, never dropped silently; with no finite sample every
    statistic is NaN.

    Args:
        samples: (N,) e.g. terminal errors of N runs.

    Raises:
        ValueError: samples not one-dimensional.
    """
    samples = _vector("samples", samples)
    finite = samples[np.isfinite(samples)]
    excluded = int(samples.size - finite.size)
    if finite.size == 0:
        return SummaryStatistics(math.nan, math.nan, math.nan, math.nan, 0, excluded)
    mean = float(finite.mean())
    std = float(np.sqrt(np.mean((finite - mean) ** 2)))
    half_width = CI95_Z * std / math.sqrt(finite.size)
    return SummaryStatistics(mean, std, mean - half_width, mean + half_width, int(finite.size), excluded)


def settling_time(times, signal, final, band) -> float:
    """The first time after which the signal stays within `band` of `final` (s).

    t_s = min t_i such that |signal_j - final| <= band for every j >= i.

    Args:
        times: (N,) s.
        signal: (N,).
        final: target value, units of the signal.
        band: absolute half-width, units of the signal (e.g. 2 % of a 10 m
            step is 0.2 m).

    Returns:
        t_s in s: times[0] if always inside, inf if the last sample is outside.
    """
    times, signal = _times_and_signal(times, signal)
    outside = np.flatnonzero(np.abs(signal - final) > band)
    if outside.size == 0:
        return float(times[0])
    if outside[-1] == times.size - 1:
        return math.inf
    return float(times[outside[-1] + 1])


def _binomial_cdf(failures: int, runs: int, probability: float) -> float:
    """P(X <= failures) for X ~ Binomial(runs, probability), summed in logs (stable for large `runs`)."""
    if probability <= 0.0:
        return 1.0
    if probability >= 1.0:
        return 1.0 if failures >= runs else 0.0
    log_p, log_q = math.log(probability), math.log1p(-probability)
    terms = [math.lgamma(runs + 1) - math.lgamma(k + 1) - math.lgamma(runs - k + 1) + k * log_p
             + (runs - k) * log_q for k in range(failures + 1)]
    top = max(terms)
    return min(1.0, math.exp(top) * math.fsum(math.exp(t - top) for t in terms))


def failure_upper_bound(failures: int, runs: int, confidence: float = 0.95) -> float:
    """The exact (Clopper-Pearson) one-sided upper confidence bound on a failure probability.

    The largest p with P(X <= failures | runs, p) >= 1 - confidence: with 0
    failures it is 1 - (1 - confidence)^(1 / runs), 0.139 for 20 runs and
    0.0043 for 700 at 95 %. Found by bisection on the binomial distribution
    function (to 1e-12).

    Raises:
        ValueError: counts that are not whole numbers with 0 <= failures <= runs and runs >= 1, or a
            confidence outside (0, 1).
    """
    for name, value in (("failures", failures), ("runs", runs)):
        if isinstance(value, bool) or int(value) != value:
            raise ValueError(f"{name} = {value!r} must be a whole number")
    failures, runs = int(failures), int(runs)
    if runs < 1 or not 0 <= failures <= runs:
        raise ValueError(f"failures = {failures} of runs = {runs}: need runs >= 1 and 0 <= failures <= runs")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r} must lie in (0, 1)")
    if failures == runs:
        return 1.0
    alpha, low, high = 1.0 - confidence, failures / runs, 1.0
    while high - low > 1e-12:
        middle = 0.5 * (low + high)
        low, high = (middle, high) if _binomial_cdf(failures, runs, middle) > alpha else (low, middle)
    return high
