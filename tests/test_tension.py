"""Cable tensions (the rigid cables' constraint forces) against Newton's law for the load."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax.model.tension import cable_tensions, tension_history
from duhsls_jax.model.wind import airspeed, drag_force


def test_each_cable_carries_half_the_load_in_hover(params):
    tensions = jax.jit(cable_tensions)(dj.hover_state(), dj.hover_control(params), params)
    np.testing.assert_allclose(tensions, [0.5 * params.m3 * params.g] * 2, rtol=1e-13)


def _load_residual(state, control, params, wind_speed, tensions):
    """Newton's law for the load (the rod): force (2,) and moment about its centroid, from the tensions."""
    derivative = dj.model.dynamics.autodiff_state_derivative(state, control, params, wind_speed)
    eps, theta1, theta2 = state[2], state[3], state[4]
    load_velocity = state[7:9]
    drag = jnp.zeros(2) if wind_speed is None else \
        drag_force(airspeed(load_velocity, wind_speed), params.Cd, params.rho, params.S3)
    # a cable pulls its rod end towards its helicopter: along (-sin theta_i, cos theta_i)
    pull1 = tensions[0] * jnp.stack([-jnp.sin(theta1), jnp.cos(theta1)])
    pull2 = tensions[1] * jnp.stack([-jnp.sin(theta2), jnp.cos(theta2)])
    force = pull1 + pull2 + drag + jnp.stack([0.0, -params.m3 * params.g])
    half_rod = 0.5 * params.L * jnp.stack([jnp.cos(eps), jnp.sin(eps)])

    def cross(r, f):
        return r[0] * f[1] - r[1] * f[0]

    moment = cross(-half_rod, pull1) + cross(half_rod, pull2)
    return (params.m3 * derivative[7:9] - force, params.I3 * derivative[9] - moment)


@pytest.mark.parametrize("windy", [False, True])
def test_tensions_satisfy_newtons_law_for_the_load(random_batch, params, windy):
    # The tensions come from the helicopters' side (Lagrange's equation for each cable's length); the load's
    # own equations of motion, with the model's accelerations, must balance with them.
    states, controls = jnp.asarray(random_batch.states[:16]), jnp.asarray(random_batch.controls[:16])
    speeds = jnp.asarray(random_batch.wind_speeds[:16])

    @jax.jit
    def residuals(state, control, wind_speed):
        wind_speed = wind_speed if windy else None
        tensions = cable_tensions(state, control, params, wind_speed)
        return tensions, *_load_residual(state, control, params, wind_speed, tensions)

    tensions, force, moment = jax.vmap(residuals)(states, controls, speeds)
    scale = params.m3 * params.g + np.max(np.abs(np.asarray(tensions)), axis=1)
    assert np.all(np.max(np.abs(np.asarray(force)), axis=1) < 1e-9 * scale)
    assert np.all(np.abs(np.asarray(moment)) < 1e-9 * scale * params.L)
    assert np.ptp(np.asarray(tensions)) > 100.0  # the random states load the cables differently


def test_a_falling_system_unloads_its_cables_and_drag_makes_them_push(params):
    # No thrust from rest: everything falls at g, the cables carry nothing. Thrown upwards in still air with
    # drag, the helicopters (more area per kg than the load) decelerate faster than the load: the rigid-cable
    # model needs the cables to push, a negative tension, where a real cable goes slack.
    at_rest, thrown = dj.hover_state(), dj.hover_state().at[8].set(20.0)
    np.testing.assert_allclose(cable_tensions(at_rest, jnp.zeros(4), params), [0.0, 0.0], atol=1e-9)
    pushing = cable_tensions(thrown, jnp.zeros(4), params, 0.0)
    assert np.all(np.asarray(pushing) < -10.0)


def test_tension_history_is_the_tension_at_each_sample(random_batch, params):
    states, controls = jnp.asarray(random_batch.states[:5]), jnp.asarray(random_batch.controls[:4])
    wind = dj.constant_wind(6.0)
    history = jax.jit(tension_history, static_argnames=("dt",))(states, controls, params, wind, dt=0.1)
    assert history.shape == (4, 2)
    for k in range(4):
        expected = cable_tensions(states[k], controls[k], params, 6.0)
        np.testing.assert_allclose(history[k], expected, rtol=1e-12)
    still = tension_history(states, controls, params)
    np.testing.assert_allclose(still[1], cable_tensions(states[1], controls[1], params), rtol=1e-12)
