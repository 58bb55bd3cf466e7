"""Closed-loop simulation: equilibria held, open-loop agreement, robustness of the iLQR law."""

import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax.control import ilqr
from duhsls_jax.control.lqr import design_lqr, lqr_policy
from duhsls_jax.model.simulation import saturate, simulate, zero_order_hold_policy
from duhsls_jax.studies import scenarios

TS = 0.05


def _hover_at_command(steps):
    problem = scenarios.scenario_problem("hover", duration=steps * TS, ts=TS)
    return problem._replace(initial_state=dj.hover_state(*scenarios.HOVER_COMMAND))


def test_ilqr_and_lqr_hold_the_hover_equilibrium():
    params = dj.Params()
    problem = _hover_at_command(40)
    config = ilqr.ILQRConfig(ts=TS)
    solution = ilqr.solve(problem, ilqr.initial_guess(problem, "hover", config), config)
    controller = design_lqr(
        config.step,
        problem.reference,
        problem.control_ref,
        problem.weights,
        params,
        dj.hover_state(),
        dj.hover_control(params),
    )
    for policy in (ilqr.ilqr_policy(solution), lqr_policy(controller)):
        run = simulate(policy, problem.initial_state, params, steps=40, dt=TS)
        np.testing.assert_allclose(run.states, np.tile(problem.initial_state, (41, 1)), atol=1e-9)
        np.testing.assert_allclose(run.controls, np.tile(dj.hover_control(params), (40, 1)), atol=1e-6)


def test_zero_gain_policy_reproduces_the_open_loop_rollout():
    params = dj.Params()
    x0 = scenarios.table4_state()
    controls = jnp.tile(dj.hover_control(params), (30, 1)).at[:, 2].set(0.05)
    run = simulate(zero_order_hold_policy(controls), x0, params, steps=30, dt=TS)
    states = dj.rollout(dj.model_step(TS), x0, controls, params)
    np.testing.assert_allclose(run.states, states, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(run.controls, controls)


def test_actuators_saturate_at_the_limits():
    params = dj.Params()
    wild = jnp.array([9000.0, -50.0, 1.0, -1.0])
    np.testing.assert_allclose(saturate(wild, params), [6500.0, 0.0, 25 * np.pi / 180, -25 * np.pi / 180])


@pytest.mark.slow
def test_ilqr_law_stays_stable_on_240_and_380_kg_plants():
    # Design for 300 kg on a 20 s hover problem, then fly other payloads with the online law.
    problem = scenarios.scenario_problem("hover", duration=20.0, ts=TS)
    config = ilqr.ILQRConfig(ts=TS, max_iterations=60)
    solution = ilqr.solve(problem, ilqr.initial_guess(problem, "lqr", config), config)
    mid = 300  # t = 15 s: before the finite-horizon gains taper off towards t = 20 s
    for mass in (240.0, 380.0):
        run = simulate(
            ilqr.ilqr_policy(solution), problem.initial_state, dj.Params(m3=mass), steps=400, dt=TS
        )
        states = np.asarray(run.states)
        assert np.all(np.isfinite(states))
        assert np.max(np.abs(np.degrees(states[:, 2:7]))) < 30.0  # no tumbling (measured: 16 deg)
        # The feed-forward is the 300 kg hover thrust and the law has no integral action: the height
        # settles with an offset (measured 2.4 m at 240 kg, 3.4 m at 380 kg), at rest.
        offset = np.hypot(*(states[mid, :2] - scenarios.HOVER_COMMAND))
        assert 1.0 < offset < 5.0, offset
        assert np.max(np.abs(states[mid - 20 : mid, 7:9])) < 0.1
