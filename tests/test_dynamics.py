"""The equations of motion: pinned values, the hand-expanded Eq. (10), structure and invariants."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax.model import geometry
from duhsls_jax.model import paper_equations as pe
from duhsls_jax.model.wind import airspeed, drag_force

# --- helpers -------------------------------------------------------------------------------------


def body_velocities(state, params):
    """Velocities (BodyPositions of (2,) arrays, m/s) of every point, by jvp of the geometry."""
    return jax.jvp(lambda q: geometry.body_positions(q, params), (state[:7],), (state[7:],))[1]


def relative_error(actual, expected):
    """Per-component error scaled by that component's largest magnitude over the batch."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    scale = np.maximum(np.max(np.abs(expected), axis=0), 1e-300)
    return np.max(np.abs(actual - expected) / scale)


# Reflection x -> -x with the helicopters swapped (derived in test_mirror_geometry):
# q' = [-x_s, y_s, -eps, -theta2, -theta1, -eta2, -eta1], u' = [P2, P1, -lambda2, -lambda1].
_Q_PERMUTATION = np.array([0, 1, 2, 4, 3, 6, 5])
_Q_SIGN = np.array([-1.0, 1.0, -1.0, -1.0, -1.0, -1.0, -1.0])
_STATE_PERMUTATION = np.concatenate([_Q_PERMUTATION, _Q_PERMUTATION + 7])
_STATE_SIGN = np.concatenate([_Q_SIGN, _Q_SIGN])
_CONTROL_PERMUTATION = np.array([1, 0, 3, 2])
_CONTROL_SIGN = np.array([1.0, 1.0, -1.0, -1.0])


def mirror_state(state):
    return _STATE_SIGN * state[..., _STATE_PERMUTATION]


def mirror_control(control):
    return _CONTROL_SIGN * control[..., _CONTROL_PERMUTATION]


def reflect(point):
    return point * jnp.array([-1.0, 1.0])


# --- 1. pinned reference cases -------------------------------------------------------------------


@pytest.mark.parametrize(
    "implementation", [dj.state_derivative, pe.state_derivative], ids=["autodiff", "eq10"]
)
def test_reference_cases(reference_data, implementation):
    params = dj.Params(**reference_data["params"])
    assert reference_data["cases"], "no reference cases"
    for name, case in reference_data["cases"].items():
        expected = np.array(case["state_derivative"])
        actual = implementation(
            jnp.array(case["state"]), jnp.array(case["control"]), params, case["wind_speed"]
        )
        np.testing.assert_allclose(
            actual, expected, rtol=1e-12, atol=1e-12 * np.max(np.abs(expected)), err_msg=name
        )


# --- 2, 3. autodiff model against the hand-expanded Eq. (10); M symmetric positive definite --------


@pytest.fixture(scope="module")
def both_models(random_batch, params):
    """Both implementations over the random batch: wind off, and wind 0, 5 and random (one vmap each)."""
    states, controls = jnp.asarray(random_batch.states), jnp.asarray(random_batch.controls)
    n = states.shape[0]
    winds = jnp.concatenate([jnp.zeros(n), jnp.full(n, 5.0), jnp.asarray(random_batch.wind_speeds)])
    tiled_states, tiled_controls = jnp.tile(states, (3, 1)), jnp.tile(controls, (3, 1))

    def derivatives(f, mass_matrix):
        def no_wind(x, u):
            return f(x, u, params), mass_matrix(x, u)

        no_wind_derivative, mass = jax.jit(jax.vmap(no_wind))(states, controls)
        wind = jax.jit(jax.vmap(lambda x, u, w: f(x, u, params, w)))(tiled_states, tiled_controls, winds)
        return np.asarray(no_wind_derivative), np.asarray(wind), np.asarray(mass)

    autodiff = derivatives(dj.state_derivative, lambda x, u: dj.mechanics(x, u, params).mass_matrix)
    eq10 = derivatives(pe.state_derivative, lambda x, u: pe.mass_matrix(x[:7], params))
    return {"autodiff": autodiff[:2], "eq10": eq10[:2], "mass_autodiff": autodiff[2], "mass_eq10": eq10[2]}


@pytest.mark.slow  # shares a fixture that compiles both models four times
def test_autodiff_matches_eq10_without_wind(both_models):
    # measured: 6e-14
    assert relative_error(both_models["autodiff"][0], both_models["eq10"][0]) < 1e-10


@pytest.mark.slow  # shares a fixture that compiles both models four times
def test_autodiff_matches_eq10_with_wind(both_models):
    # wind 0, 5 m/s and random 0..12 m/s; measured: 6e-14
    assert relative_error(both_models["autodiff"][1], both_models["eq10"][1]) < 1e-10
    # the drag matters at these states: the wind changes the accelerations well above the tolerance
    n = both_models["autodiff"][0].shape[0]
    with_wind = both_models["autodiff"][1][n : 2 * n]
    assert relative_error(with_wind, both_models["autodiff"][0]) > 1e-3


@pytest.mark.slow  # shares a fixture that compiles both models four times
def test_mass_matrices_agree(both_models):
    autodiff, eq10 = both_models["mass_autodiff"], both_models["mass_eq10"]
    assert np.max(np.abs(autodiff - eq10)) <= 1e-12 * np.max(np.abs(eq10))  # measured 4e-16


@pytest.mark.slow  # shares a fixture that compiles both models four times
def test_mass_matrix_symmetric_positive_definite(both_models):
    mass = both_models["mass_autodiff"]
    scale = np.max(np.abs(mass))
    assert np.max(np.abs(mass - np.swapaxes(mass, 1, 2))) <= 1e-14 * scale
    eigenvalues = np.linalg.eigvalsh(mass)
    # measured: smallest eigenvalue 221, largest 6.3e4 (condition number below 300)
    assert np.min(eigenvalues) > 1e-3 * np.max(eigenvalues)
    np.linalg.cholesky(mass)  # raises unless positive definite


# --- 4. hover equilibrium ------------------------------------------------------------------------

HOVER_PARAMS = [
    dj.Params(),
    dj.Params(m3=240.0),
    dj.Params(m3=380.0),
    dj.Params(m1=350.0, m2=450.0),
    dj.Params(m1=450.0, m2=380.0, m3=240.0, I1=200.0, l2=10.0),
]


@pytest.mark.parametrize("wind_speed", [None, 0.0], ids=["no-wind", "wind0"])
def test_hover_is_an_equilibrium(wind_speed):
    derivative = jax.jit(lambda x, u, p: dj.state_derivative(x, u, p, wind_speed))
    for p in HOVER_PARAMS:
        for position in [(0.0, 0.0), (15.0, 5.0)]:
            out = derivative(dj.hover_state(*position), dj.hover_control(p), p)
            np.testing.assert_allclose(out, 0.0, atol=1e-12 * p.g, err_msg=str(p))
    assert np.array_equal(
        dj.hover_control(dj.Params(m1=350.0, m2=450.0)), [(350 + 150) * 9.8, (450 + 150) * 9.8, 0, 0]
    )


def test_extra_hover_thrust_lifts_the_whole_system(params):
    # Equal extra thrust dP on both rotors, all angles zero: every point accelerates
    # upwards together at 2 dP / (m1 + m2 + m3) and nothing rotates.
    extra = 55.0
    control = dj.hover_control(params) + jnp.array([extra, extra, 0.0, 0.0])
    out = dj.state_derivative(dj.hover_state(3.0, 4.0), control, params)
    expected = np.zeros(14)
    expected[8] = 2 * extra / (params.m1 + params.m2 + params.m3)
    np.testing.assert_allclose(out, expected, atol=1e-13)


def test_hover_in_wind_drifts_downwind(params):
    out = dj.state_derivative(dj.hover_state(), dj.hover_control(params), params, 5.0)
    assert out[7] < 0  # the wind blows towards -x


def test_newtons_second_law(random_batch, params):
    # d/dt of the total linear momentum is the sum of the external forces: both thrusts,
    # the drag on the three bodies and the weight (an independent check of M, h and Q together).
    def momentum_rate_and_force(state, control, wind_speed):
        derivative = dj.state_derivative(state, control, params, wind_speed)
        rate = jax.jvp(lambda x: linear_momentum(x, params), (state,), (derivative,))[1]
        v = body_velocities(state, params)
        P1, P2, lam1, lam2 = control
        eta1, eta2 = state[5], state[6]
        force = P1 * jnp.stack([-jnp.sin(lam1 + eta1), jnp.cos(lam1 + eta1)])
        force = force + P2 * jnp.stack([-jnp.sin(lam2 + eta2), jnp.cos(lam2 + eta2)])
        for vi, area in zip((v.uah1, v.uah2, v.load), (params.S1, params.S2, params.S3)):
            force = force + drag_force(airspeed(vi, wind_speed), params.Cd, params.rho, area)
        weight = (params.m1 + params.m2 + params.m3) * params.g
        return rate, force - jnp.stack([0.0, weight])

    rate, force = jax.jit(jax.vmap(momentum_rate_and_force))(
        jnp.asarray(random_batch.states),
        jnp.asarray(random_batch.controls),
        jnp.asarray(random_batch.wind_speeds),
    )
    np.testing.assert_allclose(rate, force, rtol=0, atol=1e-11 * np.max(np.abs(np.asarray(force))))


# --- 5. conservation laws with no thrust ---------------------------------------------------------

# Every coordinate and rate non-zero; under gravity alone the helicopters tumble (rates up to 15 rad/s).
_FREE_STATE = jnp.array([5.0, 10.0, 0.2, 0.3, -0.25, 0.1, -0.15, 0.4, -0.3, 0.5, 0.8, -0.6, 0.9, -0.7])


@pytest.fixture(scope="module")
def free_flights(params):
    """RK4 at dt = 1e-3 s over 10 s, zero thrust, no wind: with g = 9.8 and with g = 0 (one compilation)."""
    step = dj.model_step(1e-3)
    controls = jnp.zeros((10_000, 4))
    rollout = jax.jit(dj.rollout, static_argnums=0)
    return {g: rollout(step, _FREE_STATE, controls, params.replace(g=g)) for g in (9.8, 0.0)}


def linear_momentum(state, params):
    v = body_velocities(state, params)
    return params.m1 * v.uah1 + params.m2 * v.uah2 + params.m3 * v.load


def test_energy_is_conserved_without_thrust(free_flights, params):
    states = free_flights[9.8]
    kinetic, potential = jax.vmap(lambda x: dj.energy(x, params))(states)
    total = np.asarray(kinetic + potential)
    drift = np.max(np.abs(total - total[0]))
    # measured: 5.2e-3 J, while 5.5e6 J pass from U into T during the fall
    assert drift < 2e-2
    assert np.ptp(np.asarray(potential)) > 5e6


def test_linear_momentum_is_conserved_without_gravity(free_flights, params):
    p0 = params.replace(g=0.0)
    momentum = np.asarray(jax.vmap(lambda x: linear_momentum(x, p0))(free_flights[0.0]))
    # measured: 4.9e-5 kg m/s drift on a momentum of 2.4e3 kg m/s
    assert np.max(np.abs(momentum - momentum[0])) < 2e-4
    assert np.linalg.norm(momentum[0]) > 1e3


def test_momentum_falls_at_the_weight_under_gravity(free_flights, params):
    momentum = np.asarray(jax.vmap(lambda x: linear_momentum(x, params))(free_flights[9.8]))
    times = 1e-3 * np.arange(momentum.shape[0])
    weight = (params.m1 + params.m2 + params.m3) * params.g
    np.testing.assert_allclose(momentum[:, 0], momentum[0, 0], atol=2e-4)
    np.testing.assert_allclose(momentum[:, 1], momentum[0, 1] - weight * times, atol=2e-4)


def test_energy_matches_point_masses(moving_state, params):
    state = jnp.asarray(moving_state)
    kinetic, potential = dj.energy(state, params)
    v = body_velocities(state, params)
    r = geometry.body_positions(state[:7], params)
    rates = state[7:]
    expected_kinetic = 0.5 * (
        params.m1 * v.uah1 @ v.uah1
        + params.m2 * v.uah2 @ v.uah2
        + params.m3 * v.load @ v.load
        + params.I1 * rates[5] ** 2
        + params.I2 * rates[6] ** 2
        + params.I3 * rates[2] ** 2
    )
    expected_potential = params.g * (params.m1 * r.uah1[1] + params.m2 * r.uah2[1] + params.m3 * r.load[1])
    np.testing.assert_allclose(kinetic, expected_kinetic, rtol=1e-13)
    np.testing.assert_allclose(potential, expected_potential, rtol=1e-13)


# --- 6. virtual power of thrust and drag ---------------------------------------------------------


def test_virtual_power_of_thrust_and_drag(random_batch, params):
    def powers(state, control, wind_speed):
        m = dj.mechanics(state, control, params, wind_speed)
        v = body_velocities(state, params)
        P1, P2, lam1, lam2 = control
        eta1, eta2 = state[5], state[6]
        thrust1 = P1 * jnp.stack([-jnp.sin(lam1 + eta1), jnp.cos(lam1 + eta1)])
        thrust2 = P2 * jnp.stack([-jnp.sin(lam2 + eta2), jnp.cos(lam2 + eta2)])
        hub_power = thrust1 @ v.hub1 + thrust2 @ v.hub2
        areas = (params.S1, params.S2, params.S3)
        drag_power = sum(
            drag_force(airspeed(vi, wind_speed), params.Cd, params.rho, s) @ vi
            for vi, s in zip((v.uah1, v.uah2, v.load), areas)
        )
        qdot = state[7:]
        return m.thrust_force @ qdot, hub_power, m.drag_force @ qdot, drag_power

    out = jax.jit(jax.vmap(powers))(
        jnp.asarray(random_batch.states),
        jnp.asarray(random_batch.controls),
        jnp.asarray(random_batch.wind_speeds),
    )
    generalized_thrust, hub_thrust, generalized_drag, point_drag = (np.asarray(o) for o in out)
    np.testing.assert_allclose(
        generalized_thrust, hub_thrust, rtol=0, atol=1e-11 * np.max(np.abs(hub_thrust))
    )
    np.testing.assert_allclose(generalized_drag, point_drag, rtol=0, atol=1e-11 * np.max(np.abs(point_drag)))
    assert np.max(np.abs(hub_thrust)) > 1e3 and np.max(np.abs(point_drag)) > 1e2


def test_no_drag_without_wind_argument(moving_state, generic_control, params):
    m = dj.mechanics(jnp.asarray(moving_state), jnp.asarray(generic_control), params)
    assert np.array_equal(m.drag_force, np.zeros(7))


# --- 7. mirror symmetry --------------------------------------------------------------------------


def test_mirror_geometry(moving_state, params):
    # Reflecting x -> -x turns UAH1's left end into the right end, so UAH1's points land on UAH2's
    # in the mirrored configuration; this is what fixes the map of q used below (eps -> -eps).
    q = jnp.asarray(moving_state[:7])
    original = geometry.body_positions(q, params)
    mirrored = geometry.body_positions(jnp.asarray(mirror_state(moving_state)[:7]), params)
    for a, b in [("uah1", "uah2"), ("uah2", "uah1"), ("load", "load"), ("hub1", "hub2"), ("hub2", "hub1")]:
        np.testing.assert_allclose(getattr(mirrored, b), reflect(getattr(original, a)), atol=1e-13, err_msg=a)


@pytest.mark.parametrize("wind_speed", [None, 0.0], ids=["no-wind", "wind0"])
def test_mirror_symmetry(random_batch, params, wind_speed):
    f = jax.jit(jax.vmap(lambda x, u: dj.state_derivative(x, u, params, wind_speed)))
    states, controls = random_batch.states, random_batch.controls
    direct = np.asarray(f(jnp.asarray(states), jnp.asarray(controls)))
    mirrored = np.asarray(f(jnp.asarray(mirror_state(states)), jnp.asarray(mirror_control(controls))))
    assert relative_error(mirrored, mirror_state(direct)) < 1e-12


def test_mirror_symmetry_breaks_in_wind(moving_state, generic_control, params):
    # the wind blows towards -x, so a mirrored system in the same wind does not mirror
    x, u = jnp.asarray(moving_state), jnp.asarray(generic_control)
    direct = np.asarray(dj.state_derivative(x, u, params, 5.0))
    mirrored = np.asarray(
        dj.state_derivative(
            jnp.asarray(mirror_state(moving_state)), jnp.asarray(mirror_control(generic_control)), params, 5.0
        )
    )
    assert np.max(np.abs(mirrored - mirror_state(direct))) > 1e-2


# --- 9. input checks -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "state_shape, control_shape, name",
    [((13,), (4,), "state"), ((1, 14), (4,), "state"), ((14,), (3,), "control"), ((14,), (4, 1), "control")],
)
def test_wrong_shapes_raise(params, state_shape, control_shape, name):
    with pytest.raises(ValueError, match=rf"^{name} must have shape"):
        dj.state_derivative(jnp.zeros(state_shape), jnp.zeros(control_shape), params)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("argument", ["state", "control", "wind_speed"])
def test_non_finite_inputs_raise(params, moving_state, generic_control, argument, bad):
    inputs = {"state": moving_state.copy(), "control": generic_control.copy(), "wind_speed": np.array(5.0)}
    if argument == "wind_speed":
        inputs["wind_speed"] = np.array(bad)
    else:
        inputs[argument][3] = bad
    with pytest.raises(ValueError, match=rf"^{argument}\[.*\] = .* is not finite"):
        dj.state_derivative(
            jnp.asarray(inputs["state"]),
            jnp.asarray(inputs["control"]),
            params,
            jnp.asarray(inputs["wind_speed"]),
        )


def test_no_check_under_jit(params, moving_state, generic_control):
    state = jnp.asarray(moving_state).at[3].set(jnp.nan)
    out = jax.jit(lambda x, u, w: dj.state_derivative(x, u, params, w))(
        state, jnp.asarray(generic_control), 5.0
    )
    assert np.isnan(np.asarray(out)).any()


# --- 12. float32 ---------------------------------------------------------------------------------


@pytest.mark.parametrize("wind_speed", [None, 5.0], ids=["no-wind", "wind5"])
def test_float32_follows_input_dtype(moving_state, generic_control, params, wind_speed):
    x32, u32 = jnp.asarray(moving_state, jnp.float32), jnp.asarray(generic_control, jnp.float32)
    out32 = dj.state_derivative(x32, u32, params, wind_speed)
    assert out32.dtype == jnp.float32
    out64 = dj.state_derivative(jnp.asarray(moving_state), jnp.asarray(generic_control), params, wind_speed)
    assert out64.dtype == jnp.float64
    np.testing.assert_allclose(out32, out64, rtol=1e-4, atol=1e-4 * np.max(np.abs(out64)))
    assert dj.hover_control(params, jnp.float32).dtype == jnp.float32
    assert dj.hover_state(dtype=jnp.float32).dtype == jnp.float32
    assert all(e.dtype == jnp.float32 for e in dj.energy(x32, params))
