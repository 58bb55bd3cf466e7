"""The LMC comparison controller: its law, its Lyapunov function, and its closed loop."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import count_traces

import duhsls_jax as dj
from duhsls_jax.control import lyapunov
from duhsls_jax.control.cost import paper_weights, total_cost
from duhsls_jax.model.dynamics import thrust_vectors
from duhsls_jax.model.params import control_limits
from duhsls_jax.model.simulation import simulate
from duhsls_jax.studies import lmc_gains, metrics, scenarios

HOVER_STEPS = 3000  # 30 s at Ts = 0.01 s, the tuning run
GAINS = lyapunov.LMCGains()


@pytest.fixture(scope="module")
def hover_run(params):
    reference = scenarios.hover_reference(HOVER_STEPS)
    policy = lyapunov.lmc_policy(GAINS, reference, params)
    return simulate(policy, scenarios.table4_state(), params, steps=HOVER_STEPS), reference


def _some_states(random_batch, n=8):
    # Angles within +-0.6 rad keep the hub force pointing up, as in flight.
    return jnp.asarray(random_batch.states[:n])


def test_hover_equilibrium_is_held(params):
    start = dj.hover_state(15.0, 5.0)
    reference = scenarios.hover_reference(HOVER_STEPS)  # the hover run's shapes: compiled once
    run = simulate(lyapunov.lmc_policy(GAINS, reference, params), start, params, steps=HOVER_STEPS)
    assert float(jnp.max(jnp.abs(run.states - start[None]))) < 1e-9  # over 30 s
    np.testing.assert_allclose(run.controls, jnp.tile(dj.hover_control(params), (HOVER_STEPS, 1)), atol=1e-9)


def test_thrust_vector_equals_commanded_force(params, random_batch):
    command = lyapunov.hub_command(scenarios.hover_reference(0)[0], params)

    def both(state):
        forces = lyapunov.commanded_forces(state, GAINS, command, params)
        control = lyapunov.lmc_control(state, GAINS, command, params)
        return jnp.concatenate(thrust_vectors(control, state[5], state[6])), forces

    thrusts, forces = jax.jit(jax.vmap(both))(_some_states(random_batch))
    np.testing.assert_allclose(thrusts, forces, rtol=1e-12, atol=1e-9)


def test_hub_command_is_the_level_configuration_at_the_command(params):
    reference = scenarios.ellipse_reference(10, 0.01, condition=2)[3]
    expected_q = jnp.zeros(7).at[0].set(reference[0]).at[1].set(reference[1])
    expected_q = expected_q.at[3].set(reference[3]).at[4].set(reference[4])
    np.testing.assert_allclose(lyapunov.hub_command(reference, params), dj.rotor_hubs(expected_q, params))
    # The hub command velocity is the derivative of the hub command along the reference.
    h = 1e-6
    state_ahead = reference.at[:7].add(h * reference[7:])
    here, ahead = lyapunov.hub_command(reference, params), lyapunov.hub_command(state_ahead, params)
    finite_difference = (ahead - here) / h
    np.testing.assert_allclose(lyapunov.hub_command_velocity(reference, params), finite_difference, atol=1e-5)


def test_lyapunov_rate_is_the_derivative_of_V_along_the_closed_loop(params, random_batch):
    """dV/dt by forward-mode AD along the unsaturated closed loop equals Eq. (30)."""
    command = lyapunov.hub_command(jnp.zeros(14).at[0].set(3.0).at[1].set(4.0), params)

    def rates(state):
        control = lyapunov.lmc_control(state, GAINS, command, params)
        rate = dj.state_derivative(state, control, params)
        dV = jax.jvp(lambda x: lyapunov.lyapunov_function(x, GAINS, command, params), (state,), (rate,))[1]
        return dV, lyapunov.lyapunov_rate(state, GAINS, params)

    dV, expected = jax.jit(jax.vmap(rates))(_some_states(random_batch))
    assert bool(jnp.all(expected < 0.0))
    np.testing.assert_allclose(dV, expected, rtol=1e-9, atol=1e-6)


def test_lyapunov_function_closed_form(params, random_batch):
    """V - T - springs is the shaped potential of the module doc, >= 0, and V = 0 at the command."""
    p = params
    command = lyapunov.hub_command(jnp.zeros(14), p)

    def both(state):
        th1, th2, eta1, eta2 = state[3], state[4], state[5], state[6]
        kinetic, _ = dj.energy(state, p)
        springs = 0.5 * jnp.sum(GAINS.stiffness() * (dj.rotor_hubs(state[:7], p) - command) ** 2)
        shaped = (p.m1 * p.g * p.a * (1 - jnp.cos(eta1)) + p.m2 * p.g * p.a * (1 - jnp.cos(eta2))
                  + 0.5 * p.m3 * p.g * (p.l1 * (1 - jnp.cos(th1)) + p.l2 * (1 - jnp.cos(th2))
                                        + (p.a + p.b) * (2 - jnp.cos(eta1) - jnp.cos(eta2))))
        return lyapunov.lyapunov_function(state, GAINS, command, p), kinetic + springs + shaped

    V, expected = jax.jit(jax.vmap(both))(_some_states(random_batch))
    np.testing.assert_allclose(V, expected, rtol=1e-12, atol=1e-8)
    assert bool(jnp.all(V > 0.0))
    assert abs(float(lyapunov.lyapunov_function(jnp.zeros(14), GAINS, command, p))) < 1e-9


def test_lyapunov_function_decreases_along_the_hover_run(hover_run, params):
    run, reference = hover_run
    command = lyapunov.hub_command(reference[0], params)
    V = np.asarray(jax.vmap(lambda x: lyapunov.lyapunov_function(x, GAINS, command, params))(run.states))
    increase = np.diff(V)
    # The law is unsaturated on this run, so V can only rise through the
    # zero-order hold over Ts and RK4's error. It rises once, by 7.7e-3 J in
    # the first step (from rest, where dV/dt = 0), on V(0) = 14232 J; every
    # later step decreases it (by up to 35 J), to 0.041 J at 30 s.
    assert V[0] == pytest.approx(14232.34, abs=0.01)
    assert V[-1] < 0.05
    assert increase.max() < 1e-6 * V[0]
    assert int(np.sum(increase > 0)) <= 1
    low, high = control_limits(params)
    assert bool(jnp.all((run.controls > low[None]) & (run.controls < high[None])))  # never saturated


def test_hover_closed_loop_converges(hover_run, params):
    run, reference = hover_run
    states = np.asarray(run.states)
    assert metrics.terminal_position_error(states, (15.0, 5.0)) < 0.02  # 0.012 m after 30 s
    assert float(jnp.max(jnp.abs(run.states[-1, 2:7]))) < 1e-3  # rad; 0.045 deg at most
    times = np.asarray(run.times)
    assert metrics.settling_time(times, states[:, 0], 15.0, 0.2) == pytest.approx(13.70, abs=0.02)
    weights = paper_weights()
    J = total_cost(run.states, run.controls, reference, dj.hover_control(params), weights)
    assert float(J) == pytest.approx(3.371029e6, rel=1e-6)  # the figure quoted in LMCGains


@pytest.mark.slow
def test_ellipse_tracking_is_stable(params):
    steps = 5000
    reference = scenarios.ellipse_reference(steps, 0.01, condition=1)
    start = scenarios.table7_state()
    run = simulate(lyapunov.lmc_policy(GAINS, reference, params), start, params, steps=steps)
    error = np.asarray(metrics.tracking_error(run.states, reference))
    assert np.all(np.isfinite(run.states))
    stats = metrics.steady_state_stats(np.asarray(run.times), error)
    # The paper's law damps the absolute hub velocity, so it lags the moving
    # command by metres (paper: e_ss 3.86 m, variance 2.02 for its LMC).
    assert stats.mean == pytest.approx(4.267, abs=0.01)
    assert error[2500:].max() < 6.5
    assert float(jnp.max(jnp.abs(run.states[:, 3:5]))) < 12.0 * math.pi / 180
    relative = simulate(lyapunov.lmc_policy(GAINS, reference, params, damp_relative_velocity=True),
                        start, params, steps=steps)
    assert np.asarray(metrics.tracking_error(relative.states, reference))[2500:].max() < 1.5


def test_changing_gains_does_not_recompile(params):
    reference = scenarios.hover_reference(HOVER_STEPS)
    start = scenarios.table4_state()
    simulate(lyapunov.lmc_policy(GAINS, reference, params), start, params, steps=HOVER_STEPS)
    other = lyapunov.LMCGains(*(2.0 * g for g in GAINS))
    with count_traces() as traces:
        simulate(lyapunov.lmc_policy(other, reference, params), start, params, steps=HOVER_STEPS)
    assert traces() == 0


def test_float32_follows_the_input_dtype(hover_run, params):
    reference = scenarios.hover_reference(HOVER_STEPS, dtype=jnp.float32)
    start = scenarios.table4_state(jnp.float32)
    run32 = simulate(lyapunov.lmc_policy(GAINS, reference, params), start, params, steps=HOVER_STEPS)
    assert run32.states.dtype == jnp.float32 and run32.controls.dtype == jnp.float32
    run64, _ = hover_run
    difference = np.abs(np.asarray(run32.states, float) - np.asarray(run64.states))
    assert difference.max() < 1e-4  # 1.2e-5 (m, rad, m/s, rad/s) over the 30 s run
    command = lyapunov.hub_command(reference[0], params)
    assert lyapunov.lyapunov_function(start, GAINS, command, params).dtype == jnp.float32


def test_policy_rejects_a_bad_reference(params):
    with pytest.raises(ValueError, match="reference"):
        lyapunov.lmc_policy(GAINS, jnp.zeros((10, 7)), params)


@pytest.mark.slow
def test_tuning_does_not_worsen_the_start(params):
    start = (99.0, 131.0, 414.0, 387.0, 51.4)
    result = lmc_gains.tune_lmc_gains(params, grid=tuple((g,) for g in start), steps=2, duration_s=2.0)
    assert result.history.shape == (3,)
    assert float(result.cost) <= float(result.history[0])
    assert all(float(g) > 0 for g in result.gains)
