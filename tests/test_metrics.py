"""Metrics on hand-made signals with hand-computed values."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duhsls_jax.studies import metrics


def test_table5_peak_of_hand_made_half_cycles():
    # Half-cycles about 0: +10 (transient), -5, +2.5, -0.6, +0.04, -0.01.
    # A = 10, threshold 1: the last significant peak is +2.5.
    signal = np.array([10.0, 4.0, 0.0, -5.0, -1.0, 2.5, 0.0, -0.6, 0.04, 0.0, -0.01, 0.0])
    times = 0.5 * np.arange(signal.size)
    peak = metrics.table5_peaks(times, signal)
    assert peak.kappa == 2.5 and peak.value == 2.5
    assert peak.index == 5 and peak.time == 2.5
    assert peak.oscillatory and peak.significant == 2
    # A 5 % threshold (0.5) reaches -0.6; a floor of 3 leaves only -5.
    five_percent = metrics.table5_peaks(times, signal, fraction=0.05)
    assert (five_percent.kappa, five_percent.value, five_percent.index) == (0.6, -0.6, 7)
    assert metrics.table5_peaks(times, signal, floor=3.0).value == -5.0


def test_table5_peak_does_not_depend_on_an_initial_blip():
    # The same swing, once starting on its own side, once after a short blip across zero.
    swing = [-8.0, -4.0, 0.5, 3.8, 1.0, -0.7, -0.2, 0.6, 0.0]
    blip = metrics.table5_peaks(np.arange(10.0), np.array([5.0] + swing), final=0.0)
    plain = metrics.table5_peaks(np.arange(9.0), np.array(swing), final=0.0)
    assert blip.kappa == plain.kappa == 3.8


def test_table5_peak_of_a_damped_cosine():
    """s = exp(-0.2 t) cos(2 t): extrema at t_n = (n pi - atan 0.1) / 2, |s| = exp(-0.2 t_n) / sqrt(1.01).

    A = s(0) = 1; the last peak above 0.1 is n = 7 (0.111; n = 8 gives 0.081),
    a minimum.
    """
    times = np.linspace(0.0, 40.0, 40001)
    signal = np.exp(-0.2 * times) * np.cos(2.0 * times)
    peak = metrics.table5_peaks(times, signal, final=0.0)
    t7 = (7 * math.pi - math.atan(0.1)) / 2
    assert peak.time == pytest.approx(t7, abs=1e-3)
    assert peak.kappa == pytest.approx(math.exp(-0.2 * t7) / math.sqrt(1.01), rel=1e-5)
    assert peak.value < 0
    assert peak.oscillatory and peak.significant == 7


def test_table5_peak_without_oscillation():
    times = np.linspace(0.0, 10.0, 101)
    decay = metrics.table5_peaks(times, 10.0 * np.exp(-times), final=0.0)
    assert not decay.oscillatory and decay.kappa == 0.0 and decay.index == 100 and decay.significant == 0
    rise = metrics.table5_peaks(times, -3.0 * (1.0 - np.exp(-times)))  # final: the last sample
    assert not rise.oscillatory and rise.kappa == pytest.approx(3.0 * (1.0 - math.exp(-10.0)))
    constant = metrics.table5_peaks(times, np.full(101, 2.0))
    assert not constant.oscillatory and constant.kappa == 2.0
    # An overshoot below 10 % of the initial offset is no significant oscillation.
    small = np.array([10.0, 5.0, 1.0, -0.3, -0.1, 0.0])
    assert metrics.table5_peaks(np.arange(6.0), small).kappa == 0.0
    assert metrics.table5_peaks(np.arange(6.0), small, fraction=0.01).kappa == 0.3


def test_table5_peak_rejects_bad_shapes():
    with pytest.raises(ValueError, match="same shape"):
        metrics.table5_peaks(np.arange(3.0), np.arange(4.0))


def test_peak_controls():
    controls = np.array([[5000.0, 5100.0, 0.1, -0.2], [5500.0, 5050.0, -0.3, 0.1]])
    peaks = metrics.peak_controls(controls)
    assert peaks.P1 == 5500.0 and peaks.P2 == 5100.0
    assert peaks.lambda1 == pytest.approx(-0.3 * 180 / math.pi)
    assert peaks.lambda2 == pytest.approx(-0.2 * 180 / math.pi)
    with pytest.raises(ValueError):
        metrics.peak_controls(np.zeros((3, 2)))


def test_tracking_and_terminal_errors():
    states = np.zeros((3, 14))
    states[:, 0] = [0.0, 3.0, 18.0]
    states[:, 1] = [0.0, 4.0, 1.0]
    states[-1, 3] = -0.02
    reference = np.zeros((3, 14))
    reference[:, 0] = 15.0
    reference[:, 1] = 5.0
    expected = [math.hypot(15, 5), math.hypot(12, 1), 5.0]
    np.testing.assert_allclose(metrics.tracking_error(states, reference), expected)
    assert float(metrics.terminal_position_error(states, (15.0, 5.0))) == pytest.approx(5.0)
    assert float(metrics.terminal_angle_error(states, 3)) == pytest.approx(0.02)
    assert float(metrics.terminal_angle_error(states, "theta1", command=0.01)) == pytest.approx(0.03)
    # A batch of runs under vmap gives one error each.
    batch = jnp.stack([jnp.asarray(states), jnp.asarray(states) + 1.0])
    errors = jax.vmap(lambda s: metrics.terminal_position_error(s, jnp.array([15.0, 5.0])))(batch)
    np.testing.assert_allclose(errors, [5.0, math.hypot(4.0, 3.0)])


def test_steady_state_stats():
    times = np.arange(4.0)
    error = np.array([1.0, 2.0, 3.0, 4.0])
    whole = metrics.steady_state_stats(times, error)
    assert (whole.mean, whole.variance, whole.t_steady, whole.count) == (2.5, 1.25, 0.0, 4)
    tail = metrics.steady_state_stats(times, error, t_steady=2.0)
    assert (tail.mean, tail.variance, tail.count) == (3.5, 0.25, 2)
    constant = metrics.steady_state_stats(times, np.full(4, 0.7))
    assert constant.mean == pytest.approx(0.7) and constant.variance == pytest.approx(0.0, abs=1e-30)
    with pytest.raises(ValueError, match="no samples"):
        metrics.steady_state_stats(times, error, t_steady=math.inf)


def test_steady_state_error():
    times = np.arange(11.0)
    signal = np.array([5.0] + [14.0] * 5 + [14.5, 14.5, 14.6, 14.6, 14.6])
    result = metrics.steady_state_error(times, signal, 15.0, 4.0)  # t >= 6: 14.5, 14.5, 14.6 x3
    assert result.mean == pytest.approx(-0.44)
    assert result.scale == 10.0 and result.relative_percent == pytest.approx(-4.4)
    assert metrics.steady_state_error(times, signal, 15.0, 4.0, scale=15.0).relative_percent == pytest.approx(
        -0.44 / 15.0 * 100
    )
    assert math.isnan(metrics.steady_state_error(times, np.full(11, 1.0), 1.0, 2.0).relative_percent)


def test_summary_statistics():
    stats = metrics.summary_statistics([1.0, 2.0, 3.0])
    sigma = math.sqrt(2.0 / 3.0)
    half = 1.96 * sigma / math.sqrt(3.0)
    assert stats.mean == 2.0 and stats.std == pytest.approx(sigma)
    assert stats.ci95_low == pytest.approx(2.0 - half) and stats.ci95_high == pytest.approx(2.0 + half)
    assert (stats.count, stats.excluded) == (3, 0)
    with_nan = metrics.summary_statistics([1.0, math.nan, 2.0, 3.0, math.inf])
    assert with_nan[:5] == pytest.approx(stats[:5]) and with_nan.excluded == 2
    empty = metrics.summary_statistics([math.nan])
    assert math.isnan(empty.mean) and (empty.count, empty.excluded) == (0, 1)


def test_settling_time():
    times = np.arange(7.0)
    signal = np.array([5.0, 3.0, 1.5, 0.5, -0.2, 0.1, 0.05])
    assert metrics.settling_time(times, signal, 0.0, 0.5) == 3.0  # the band is closed
    assert metrics.settling_time(times, signal, 0.0, 10.0) == 0.0
    assert metrics.settling_time(times, signal, 0.0, 0.01) == math.inf


@pytest.mark.parametrize("runs, bound", [(20, 0.139), (700, 0.0043)])
def test_failure_bound_with_no_failures(runs, bound):
    upper = metrics.failure_upper_bound(0, runs)
    assert upper == pytest.approx(bound, abs=5e-4)
    assert upper == pytest.approx(1.0 - 0.05 ** (1.0 / runs), rel=1e-9)  # the closed form at 0 failures


@pytest.mark.parametrize("failures, runs", [(3, 20), (1, 700), (19, 20), (40, 20000)])
def test_failure_bound_leaves_exactly_the_tail_probability(failures, runs):
    # At the bound p the chance of seeing at most `failures` is 5 % (exact binomial sum, math.comb).
    p = metrics.failure_upper_bound(failures, runs)
    tail = sum(math.comb(runs, k) * p**k * (1 - p) ** (runs - k) for k in range(failures + 1))
    assert tail == pytest.approx(0.05, rel=1e-6)
    assert failures / runs < p < 1.0
    assert metrics.failure_upper_bound(runs, runs) == 1.0


@pytest.mark.parametrize("args, match", [
    ((-1, 20), r"failures = -1 of runs = 20"), ((21, 20), r"failures = 21 of runs = 20"),
    ((0, 0), r"need runs >= 1"), ((1.5, 20), r"failures = 1.5 must be a whole number"),
    ((0, 20, 1.0), r"confidence = 1.0 must lie in \(0, 1\)"),
])
def test_failure_bound_refuses_bad_counts(args, match):
    with pytest.raises(ValueError, match=match):
        metrics.failure_upper_bound(*args)
