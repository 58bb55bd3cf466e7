"""The plant sampler (parameter spreads, turbulence, sensor noise); the simulator's sensors and actuators."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax.model import uncertainty as U
from duhsls_jax.model.simulation import SensorNoise


def _draws(uncertainty, runs, steps=4, dt=0.05):
    @jax.jit
    def one(run):
        return U.sample_plant(uncertainty, U.run_key(7, 300.0, run), dj.Params(), steps=steps, dt=dt)

    return jax.vmap(one)(jnp.asarray(runs))


def test_spreads_have_their_moments():
    uncertainty = U.PlantUncertainty(parameters={"m1": U.Spread(relative=0.1),
                                                 "l2": U.Spread(absolute=0.5, distribution="normal")})
    draws = _draws(uncertainty, np.arange(4000))
    m1, l2 = np.asarray(draws.params.m1), np.asarray(draws.params.l2)
    n = m1.size
    assert abs(m1.mean() - 400.0) < 4 * 40.0 / math.sqrt(3 * n)
    assert m1.std() == pytest.approx(40.0 / math.sqrt(3), rel=0.05)  # uniform +-40 kg
    assert m1.min() >= 360.0 and m1.max() <= 440.0
    assert abs(l2.mean() - 12.0) < 4 * 0.5 / math.sqrt(n)
    assert l2.std() == pytest.approx(0.5, rel=0.05)
    np.testing.assert_array_equal(draws.params.m2, np.full(n, 400.0))  # no spread: untouched
    assert np.corrcoef(m1, l2)[0, 1] == pytest.approx(0.0, abs=0.06)  # independent draws


def test_a_runs_draw_depends_on_its_seed_mass_and_index_only():
    uncertainty = U.parameter_spread(0.05)
    whole = _draws(uncertainty, np.arange(12))
    part = _draws(uncertainty, np.arange(6, 12))  # another chunking
    for a, b in zip(jax.tree.leaves(whole.params), jax.tree.leaves(part.params)):
        np.testing.assert_array_equal(np.asarray(a)[6:], b)
    other_mass = U.sample_plant(uncertainty, U.run_key(7, 310.0, 6), dj.Params(), steps=4, dt=0.05)
    assert float(other_mass.params.m1) != float(whole.params.m1[6])


def test_turbulence_is_stationary_with_the_dryden_correlation():
    turbulence = U.Turbulence(intensity=1.5, length_scale=20.0, airspeed=10.0)  # correlation time 2 s
    draws = _draws(U.PlantUncertainty(turbulence=turbulence), np.arange(400), steps=200, dt=0.1)
    gusts = np.asarray(draws.wind.speeds)  # (runs, 401) on the 0.05 s stage grid, mean 0
    assert gusts.mean() == pytest.approx(0.0, abs=0.15)  # about 4 sigma of the mean of correlated samples
    assert gusts[:, 0].std() == pytest.approx(1.5, rel=0.1)  # stationary from the start
    assert gusts[:, -1].std() == pytest.approx(1.5, rel=0.1)
    lag = np.mean(gusts[:, 1:] * gusts[:, :-1]) / np.mean(gusts**2)
    assert lag == pytest.approx(math.exp(-0.05 / 2.0), abs=0.005)
    means = _draws(U.PlantUncertainty(mean_wind=U.Spread(absolute=2.0)), np.arange(2000)).wind.speeds
    assert np.ptp(np.asarray(means), axis=1).max() == 0.0  # a mean wind alone is constant in a run
    assert np.asarray(means)[:, 0].std() == pytest.approx(2.0 / math.sqrt(3.0), rel=0.05)
    assert U.PlantUncertainty().has_wind is False


def _probe_policy(k, t, state):
    # P1 reveals the x_s the policy saw; the rest hovers
    return dj.hover_control(dj.Params()) + jnp.stack([100.0 * state[0], 0.0, 0.0, 0.0])


def test_the_policy_sees_the_noisy_and_the_delayed_measurement():
    x0, steps = dj.hover_state(1.0, 0.0), 6
    policy = jax.tree_util.Partial(_probe_policy)
    noise = SensorNoise(jnp.full(14, 0.01), jax.random.key(3))
    hover_p1 = float(dj.hover_control(dj.Params())[0])
    clean = dj.simulate(policy, x0, dj.Params(), steps=steps, dt=0.05)
    noisy = dj.simulate(policy, x0, dj.Params(), steps=steps, dt=0.05, noise=noise)
    seen = (np.asarray(noisy.controls[:, 0]) - hover_p1) / 100.0
    expected = np.asarray(noisy.states[:steps, 0]) + [float(noise(k, jnp.float64)[0]) for k in range(steps)]
    np.testing.assert_allclose(seen, expected, rtol=0, atol=1e-9)
    delayed = dj.simulate(policy, x0, dj.Params(), steps=steps, dt=0.05, delay=1)
    seen = (np.asarray(delayed.controls[:, 0]) - hover_p1) / 100.0
    np.testing.assert_allclose(seen[1:], np.asarray(delayed.states[:steps - 1, 0]), rtol=0, atol=1e-9)
    assert seen[0] == pytest.approx(1.0)  # the first sample sees its own measurement
    assert not np.allclose(clean.states[-1], noisy.states[-1], rtol=0, atol=1e-12)


def test_a_thrust_lag_is_first_order():
    steps, dt, tau = 8, 0.05, 0.2
    commands = jnp.tile(dj.hover_control(dj.Params()), (steps, 1)).at[1:, 0].add(500.0)
    run = dj.simulate(dj.simulation.zero_order_hold_policy(commands), dj.hover_state(), dj.Params(),
                      steps=steps, dt=dt, thrust_lag=tau)
    applied = np.asarray(run.controls[:, 0]) - float(commands[0, 0])
    expected = 500.0 * (1.0 - np.exp(-dt * np.arange(steps) / tau))  # applied_0 = its command
    np.testing.assert_allclose(applied, expected, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(run.controls[:, 2:], commands[:, 2:])  # the thrust angles are not lagged
    unlagged = dj.simulate(dj.simulation.zero_order_hold_policy(commands), dj.hover_state(), dj.Params(),
                           steps=steps, dt=dt, thrust_lag=0.0)
    np.testing.assert_array_equal(unlagged.controls, commands)


@pytest.mark.parametrize("build, match", [
    (lambda: U.PlantUncertainty(parameters={"m1": U.Spread(relative=-0.1)}),
     r"parameters\['m1'\].relative = -0.1 must be >= 0"),
    (lambda: U.PlantUncertainty(parameters={"m1": U.Spread(absolute=math.nan)}),
     r"parameters\['m1'\].absolute = nan must be finite"),
    (lambda: U.PlantUncertainty(parameters={"mass": U.Spread(0.1)}), r"\['mass'\] are unknown"),
    (lambda: U.Spread(0.1, distribution="cauchy"), r"distribution 'cauchy' is unknown"),
    (lambda: U.PlantUncertainty(sensor_noise=(0.1,) * 3), r"sensor_noise must hold 14"),
    (lambda: U.PlantUncertainty(sensor_noise=(-0.1,) + (0.0,) * 13), r"sensor_noise\[0\] = -0.1"),
    (lambda: U.PlantUncertainty(turbulence=U.Turbulence(1.0, 0.0)), r"turbulence.length_scale = 0.0"),
    (lambda: U.PlantUncertainty(delay=2), r"delay = 2 must be 0 or 1"),
    (lambda: dj.simulate(jax.tree_util.Partial(_probe_policy), dj.hover_state(), dj.Params(), steps=2,
                         thrust_lag=-1.0), r"thrust_lag = -1.0 s must be >= 0"),
])
def test_bad_uncertainty_is_refused_naming_the_field(build, match):
    with pytest.raises(ValueError, match=match):
        build()
