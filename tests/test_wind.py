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
    from duhsls_jax.model.discretisation import ModelVectorField, TabulatedWindField, wind_table

    profile, dt, steps = dj.gust_wind(), 0.5, 60  # 0..30 s: the gust's jump at 20 s included
    table = wind_table(params, profile, steps, dt)
    for t in (0.0, 0.25, 19.75, 20.0, 20.25, 24.5, 29.75, 30.0):
        tabulated = TabulatedWindField()(jnp.asarray(moving_state), jnp.asarray(generic_control), t, table)
        exact = ModelVectorField(wind=profile)(jnp.asarray(moving_state), jnp.asarray(generic_control), t,
                                               params)
        np.testing.assert_allclose(tabulated, exact, rtol=1e-13, atol=1e-13)
    # Between the stage times the table interpolates linearly; a different wind changes the result.
    calm = wind_table(params, dj.constant_wind(0.0), steps, dt)
    x, u = jnp.asarray(moving_state), jnp.asarray(generic_control)
    assert not np.allclose(TabulatedWindField()(x, u, 20.0, calm), TabulatedWindField()(x, u, 20.0, table))


def test_tabulated_wind_step_and_jacobians_equal_the_profile_models(moving_state, generic_control, params):
    # The discretised step with a WindTable as its params (arrays of the horizon's length among the leaves):
    # its value and its chain-rule Jacobians equal those of the step with the profile in the model.
    from duhsls_jax.model.discretisation import (
        Discretisation,
        ModelVectorField,
        TabulatedWindField,
        wind_table,
    )

    profile, dt, steps = dj.gust_wind(), 0.5, 60
    table = wind_table(params, profile, steps, dt)
    tabulated = Discretisation(TabulatedWindField(), dt)
    exact = Discretisation(ModelVectorField(wind=profile), dt)
    x, u = jnp.asarray(moving_state), jnp.asarray(generic_control)
    for t in (0.0, 19.5, 20.0, 24.5):
        np.testing.assert_allclose(tabulated(x, u, t, table), exact(x, u, t, params), rtol=1e-13, atol=1e-13)
        for a, b in zip(tabulated.jacobians(x, u, t, table), exact.jacobians(x, u, t, params)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
