"""Drag against the airspeed (Appendix A) and the wind profiles of Eq. (40)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax.model.wind import airspeed, drag_force, paper_arctan_drag

CD, RHO, AREA = 1.0, 1.225, 2.0


@pytest.fixture(scope="module")
def airspeeds():
    rng = np.random.default_rng(7)
    return rng.uniform(-15.0, 15.0, (64, 2))


def test_airspeed_adds_the_wind_towards_minus_x():
    np.testing.assert_array_equal(airspeed(jnp.array([1.0, -2.0]), 5.0), [6.0, -2.0])
    np.testing.assert_array_equal(airspeed(jnp.array([-5.0, 0.0]), 5.0), [0.0, 0.0])


def test_drag_opposes_airspeed_with_quadratic_magnitude(airspeeds):
    forces = np.asarray(jax.vmap(lambda v: drag_force(v, CD, RHO, AREA))(jnp.asarray(airspeeds)))
    speed = np.linalg.norm(airspeeds, axis=1)
    magnitude = np.linalg.norm(forces, axis=1)
    np.testing.assert_allclose(magnitude, 0.5 * CD * RHO * AREA * speed**2, rtol=1e-13)
    # antiparallel: f . V = -|f||V|
    np.testing.assert_allclose(np.sum(forces * airspeeds, axis=1), -magnitude * speed, rtol=1e-13)
    # and linear in each constant
    np.testing.assert_allclose(
        drag_force(jnp.asarray(airspeeds[0]), 2 * CD, RHO, 3 * AREA), 6 * forces[0], rtol=1e-14
    )


def test_drag_is_zero_and_smooth_at_zero_airspeed():
    zero = jnp.zeros(2)
    assert np.array_equal(drag_force(zero, CD, RHO, AREA), [0.0, 0.0])
    jacobian = jax.jacfwd(drag_force)(zero, CD, RHO, AREA)
    assert np.array_equal(jacobian, np.zeros((2, 2)))
    np.testing.assert_array_equal(jax.jacrev(drag_force)(zero, CD, RHO, AREA), np.zeros((2, 2)))


def test_model_jacobian_is_finite_at_hover_in_still_air(params):
    state, control = dj.hover_state(), dj.hover_control(params)

    def jacobians(x, u):
        still_air = jax.jacfwd(lambda x_, u_: dj.state_derivative(x_, u_, params, 0.0), argnums=(0, 1))(x, u)
        return still_air, jax.jacfwd(lambda x_: dj.state_derivative(x_, u, params))(x)

    (A, B), A_no_wind = jax.jit(jacobians)(state, control)
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(B))
    # in still air the drag is quadratic, so at rest it adds nothing to the linearisation
    np.testing.assert_allclose(A, A_no_wind, rtol=0, atol=1e-13)
    assert np.max(np.abs(np.asarray(A))) > 1.0  # a real Jacobian (gravity couples the angles)


def test_paper_arctan_drag(airspeeds):
    v = jnp.asarray(airspeeds)
    ours = np.asarray(jax.vmap(lambda x: drag_force(x, CD, RHO, AREA))(v))
    papers = np.asarray(jax.vmap(lambda x: paper_arctan_drag(x, CD, RHO, AREA))(v))
    forward = airspeeds[:, 0] > 0
    assert forward.any() and (~forward).any()
    np.testing.assert_allclose(papers[forward], ours[forward], rtol=1e-12, atol=1e-12)
    # with V_x < 0 the printed form still pushes towards -x, with the right magnitude
    assert np.all(papers[~forward, 0] < 0) and np.all(ours[~forward, 0] > 0)
    np.testing.assert_allclose(np.linalg.norm(papers, axis=1), np.linalg.norm(ours, axis=1), rtol=1e-12)


def test_constant_profile():
    profile = dj.constant_wind(5.0)
    np.testing.assert_array_equal(profile(jnp.array([0.0, 12.5, 60.0])), [5.0, 5.0, 5.0])
    assert float(dj.constant_wind(10.0)(3.0)) == 10.0


def test_sinusoidal_profile():
    t = np.linspace(0.0, 50.0, 11)
    np.testing.assert_allclose(dj.sinusoidal_wind()(jnp.asarray(t)), 5.0 + 3.0 * np.sin(0.5 * t), rtol=1e-14)


def test_step_profile():
    profile = dj.step_wind()
    np.testing.assert_array_equal(profile(jnp.array([0.0, 24.999, 25.0, 40.0, 50.0])), [5, 5, 10, 10, 10])
    assert float(profile(jnp.arange(30)[-1])) == 10.0  # integer times work too


def test_gust_literal_reading():
    profile = dj.gust_wind()
    values = profile(jnp.array([0.0, 19.999, 20.0, 25.0, 25.001, 60.0]))
    np.testing.assert_allclose(
        values, [3.0, 3.0, 10.0, 3 + 8 * math.exp(-5) - math.exp(-2.5), 3.0, 3.0], rtol=1e-14
    )
    assert float(values[3]) == pytest.approx(2.97, abs=5e-3)
    # the jump at 20 s decays monotonically through the gust
    inside = np.asarray(profile(jnp.linspace(20.0, 25.0, 101)))
    assert np.all(np.diff(inside) < 0)


def test_gust_smooth_reading():
    profile = dj.gust_wind("smooth")
    t = jnp.linspace(20.0, 25.0, 5001)
    inside = np.asarray(profile(t))
    assert float(profile(20.0)) == pytest.approx(3.0, abs=1e-14)
    assert np.max(inside) == pytest.approx(5.0, abs=1e-6)  # peak 3 + 8/4 at t = 20 + 2 ln 2
    assert float(t[np.argmax(inside)]) == pytest.approx(20 + 2 * math.log(2), abs=1e-3)
    assert float(profile(25.0)) == pytest.approx(3 + 8 * (math.exp(-2.5) - math.exp(-5)), rel=1e-14)
    np.testing.assert_array_equal(profile(jnp.array([10.0, 25.001, 40.0])), [3.0, 3.0, 3.0])


def test_unknown_gust_reading_raises():
    with pytest.raises(ValueError, match="'printed' is unknown"):
        dj.gust_wind("printed")


def test_paper_profiles_and_dtypes():
    profiles = dj.paper_wind_profiles()
    assert set(profiles) == {"constant5", "constant10", "sine", "step", "gust"}
    assert float(profiles["gust"](20.0)) == pytest.approx(10.0)
    assert float(dj.paper_wind_profiles("smooth")["gust"](20.0)) == pytest.approx(3.0)
    t32 = jnp.linspace(0.0, 50.0, 7, dtype=jnp.float32)
    for name, profile in profiles.items():
        out = jax.jit(profile)(t32)
        assert out.dtype == jnp.float32, name  # follows the time's dtype
        np.testing.assert_allclose(out, profile(jnp.asarray(t32, jnp.float64)), rtol=1e-5, err_msg=name)
        assert profile(jnp.arange(3)).dtype == jnp.float64, name  # integer times get the default float


def test_tabulated_wind_equals_the_profile_at_every_rk4_stage(moving_state, generic_control, params):
    from duhsls_jax.model.discretisation import ModelVectorField

    profile, dt, steps = dj.gust_wind(), 0.5, 60  # 0..30 s: the gust's jump at 20 s included
    table = dj.tabulate_wind(profile, steps, dt)
    x, u, field = jnp.asarray(moving_state), jnp.asarray(generic_control), ModelVectorField()
    for t in (0.0, 0.25, 19.75, 20.0, 20.25, 24.5, 29.75, 30.0):
        tabulated = field(x, u, t, dj.with_wind(params, table))
        exact = field(x, u, t, dj.with_wind(params, profile))
        np.testing.assert_allclose(tabulated, exact, rtol=1e-13, atol=1e-13)
    # Between the stage times the table interpolates linearly; a different wind changes the result.
    calm = dj.with_wind(params, dj.tabulate_wind(dj.constant_wind(0.0), steps, dt))
    assert not np.allclose(field(x, u, 20.0, calm), field(x, u, 20.0, dj.with_wind(params, table)))
    assert dj.with_wind(params, None) is params


def test_tabulated_wind_step_and_jacobians_equal_the_profile_models(moving_state, generic_control, params):
    # The discretised step with a tabulated wind (arrays of the horizon's length among the params' leaves):
    # its value and its chain-rule Jacobians equal those of the step in the profile itself.
    profile, dt, steps = dj.gust_wind(), 0.5, 60
    tabulated = dj.with_wind(params, dj.tabulate_wind(profile, steps, dt))
    exact = dj.with_wind(params, profile)
    step = dj.model_step(dt)
    x, u = jnp.asarray(moving_state), jnp.asarray(generic_control)
    value_and_jacobians = jax.jit(lambda t, params: (step(x, u, t, params), step.jacobians(x, u, t, params)))
    for t in (0.0, 19.5, 20.0, 24.5):
        value, jacobians = value_and_jacobians(t, tabulated)
        exact_value, exact_jacobians = value_and_jacobians(t, exact)
        np.testing.assert_allclose(value, exact_value, rtol=1e-13, atol=1e-13)
        for a, b in zip(jacobians, exact_jacobians):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_profiles_are_pytrees_of_their_numbers():
    leaves = {name: jax.tree.leaves(p) for name, p in dj.paper_wind_profiles().items()}
    assert leaves == {"constant5": [5.0], "constant10": [10.0], "sine": [5.0, 3.0, 0.5],
                      "step": [5.0, 10.0, 25.0], "gust": [3.0, 8.0, 20.0]}
    # the gust's reading shapes the trace (a static field), its numbers do not
    literal, smooth = jax.tree.structure(dj.gust_wind()), jax.tree.structure(dj.gust_wind("smooth"))
    assert literal != smooth
    assert jax.tree.structure(dj.constant_wind(5.0)) == jax.tree.structure(dj.constant_wind(7.0))
    onsets = {name: float(p.onset) for name, p in dj.paper_wind_profiles().items()}
    assert onsets == {"constant5": 0.0, "constant10": 0.0, "sine": 0.0, "step": 25.0, "gust": 20.0}


def _hover_replay(steps):
    return dj.simulation.zero_order_hold_policy(jnp.tile(dj.hover_control(dj.Params()), (steps, 1)))


def test_a_new_wind_speed_compiles_nothing():
    x0, steps = dj.hover_state(), 20
    policy = _hover_replay(steps)
    first = dj.simulate(policy, x0, dj.Params(), steps=steps, dt=0.05, wind=dj.constant_wind(5.0))
    compiled = dj.simulation.simulate_unchecked._cache_size()
    second = dj.simulate(policy, x0, dj.Params(), steps=steps, dt=0.05, wind=dj.constant_wind(7.0))
    assert dj.simulation.simulate_unchecked._cache_size() == compiled
    np.testing.assert_array_equal(second.wind_speed, np.full(steps, 7.0))
    assert not np.allclose(first.states[-1], second.states[-1])  # the wind reached the plant


def test_a_batch_of_wind_speeds_vmaps_and_equals_a_loop():
    x0, steps = dj.hover_state(), 20
    policy, speeds = _hover_replay(steps), jnp.linspace(0.0, 14.0, 8)

    def final_state(speed):
        wind = dj.ConstantWind(speed)
        return dj.simulate(policy, x0, dj.Params(), steps=steps, dt=0.05, wind=wind).states[-1]

    batched = jax.jit(jax.vmap(final_state))(speeds)
    looped = np.stack([final_state(float(v)) for v in speeds])
    np.testing.assert_allclose(batched, looped, rtol=1e-12, atol=1e-12)
    assert len(np.unique(np.asarray(batched[:, 0]).round(9))) == 8


def test_the_gradient_with_respect_to_a_wind_speed_matches_central_differences():
    # A closed loop (the LQR law at hover) in a step wind: d/dV of the load's squared drift.
    params, steps, x_eq = dj.Params(), 40, dj.hover_state()
    u_eq = dj.hover_control(params)
    controller = dj.lqr.design_lqr(dj.model_step(0.05), jnp.tile(x_eq, (steps + 1, 1)),
                                   jnp.tile(u_eq, (steps, 1)), dj.paper_weights(), params, x_eq, u_eq)
    policy = dj.lqr.lqr_policy(controller)

    def drift(after):
        wind = dj.StepWind(5.0, after, 0.5)
        run = dj.simulate(policy, dj.hover_state(), params, steps=steps, dt=0.05, wind=wind)
        return jnp.sum((run.states[:, 0] - dj.hover_state()[0]) ** 2)

    gradient = jax.grad(drift)(10.0)
    h = 1e-3
    central = (drift(10.0 + h) - drift(10.0 - h)) / (2 * h)
    assert abs(float(gradient)) > 1e-3
    np.testing.assert_allclose(gradient, central, rtol=1e-6)


def test_a_plain_function_is_refused_as_wind():
    with pytest.raises(TypeError, match=r"is not a wind profile: use one of ConstantWind.*TabulatedWind"):
        dj.simulate(_hover_replay(2), dj.hover_state(), dj.Params(), steps=2, dt=0.05,
                    wind=lambda t: 5.0 + 0 * t)
