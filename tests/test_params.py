"""Params: the paper's values, validation, and behaviour as a pytree under vmap, grad and jit."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj

DEG = math.pi / 180.0


def test_defaults_are_the_paper_tables():
    p = dj.Params()
    table3 = dict(
        m1=400.0, m2=400.0, m3=300.0, I1=250.0, I2=250.0, I3=200.0, a=3.0, b=2.0, L=5.0, l1=12.0, l2=12.0
    )
    table4 = dict(
        g=9.8, thrust_min=0.0, thrust_max=6500.0, thrust_angle_min=-25 * DEG, thrust_angle_max=25 * DEG
    )
    for name, value in {**table3, **table4}.items():
        assert getattr(p, name) == pytest.approx(value, rel=1e-15), name
    # the drag constants the paper leaves open, as documented and as pinned in reference_cases.json
    assert (p.Cd, p.rho, p.S1, p.S2, p.S3) == (1.0, 1.225, 2.0, 2.0, 1.0)


def test_reference_data_uses_the_defaults(reference_data):
    defaults = dj.Params().to_dict()
    for name, value in reference_data["params"].items():
        assert defaults[name] == value, name


@pytest.mark.parametrize(
    "changes, field, rule",
    [
        ({"m1": 0.0}, "m1", "> 0"),
        ({"m3": -300.0}, "m3", "> 0"),
        ({"I2": 0.0}, "I2", "> 0"),
        ({"I3": -1.0}, "I3", "> 0"),
        ({"l1": -12.0}, "l1", "> 0"),
        ({"L": 0.0}, "L", "> 0"),
        ({"a": -3.0}, "a", "> 0"),
        ({"b": float("nan")}, "b", "finite"),
        ({"g": float("nan")}, "g", "finite"),
        ({"g": -9.8}, "g", ">= 0"),
        ({"rho": -1.0}, "rho", ">= 0"),
        ({"S3": -1.0}, "S3", ">= 0"),
        ({"thrust_min": -1.0}, "thrust_min", ">= 0"),
        ({"thrust_min": 7000.0}, "thrust_max", "greater than thrust_min"),
        ({"thrust_min": 6500.0}, "thrust_max", "greater than thrust_min"),
        ({"thrust_angle_min": 0.5}, "thrust_angle_max", "greater than thrust_angle_min"),
        ({"thrust_angle_max": 2.0}, "thrust_angle_max", "pi/2"),
        ({"thrust_angle_min": -1.6}, "thrust_angle_min", "pi/2"),
        ({"m2": np.array([400.0, -1.0])}, "m2", "> 0"),
    ],
)
def test_bad_values_raise_naming_field_value_and_rule(changes, field, rule):
    with pytest.raises(ValueError) as info:
        dj.Params(**changes)
    message = str(info.value)
    assert f"Params.{field} = " in message
    assert rule in message
    value = changes.get(field, getattr(dj.Params(), field))
    assert repr(value) in message


def test_replace_validates_and_keeps_other_fields():
    p = dj.Params().replace(m3=380.0)
    assert p.m3 == 380.0 and p.m1 == 400.0
    with pytest.raises(ValueError, match=r"Params\.m3 = -1\.0"):
        p.replace(m3=-1.0)


def test_hover_thrusts_and_payload_limits():
    p = dj.Params()
    P1, P2 = dj.hover_thrusts(p)
    assert P1 == pytest.approx(5390.0, rel=1e-14) and P2 == pytest.approx(5390.0, rel=1e-14)
    assert dj.hover_thrusts(dj.Params(m1=350.0, m3=200.0)) == pytest.approx(
        ((350 + 100) * 9.8, (400 + 100) * 9.8)
    )
    assert float(dj.max_payload(p)) == pytest.approx(2 * (6500 - 3920) / 9.8, rel=1e-14)
    assert float(dj.max_payload(p)) == pytest.approx(526.53, abs=5e-3)
    # the heavier helicopter saturates first
    assert float(dj.max_payload(dj.Params(m2=450.0))) == pytest.approx(2 * (6500 / 9.8 - 450), rel=1e-14)


def test_require_feasible_payload():
    dj.require_feasible_payload(dj.Params(m3=500.0))
    dj.require_feasible_payload(dj.Params(m3=526.5))
    with pytest.raises(ValueError, match=r"m3 = 540\.0 kg .*6500 N .*526\.5 kg"):
        dj.require_feasible_payload(dj.Params(m3=540.0))


def test_traced_params_do_not_raise_under_jit():
    # values that would be rejected concretely pass through when traced
    m3 = jax.jit(lambda m: dj.Params(m3=m).m3)(-1.0)
    assert float(m3) == -1.0
    limits = jax.jit(lambda lo: dj.Params(thrust_min=lo).thrust_min)(7000.0)
    assert float(limits) == 7000.0
    # a traced payload above the limit cannot be checked, so it does not raise
    jax.jit(lambda m: dj.require_feasible_payload(dj.Params(m3=m)))(540.0)


def _only_m3_batched():
    """in_axes for vmap over a Params whose m3 alone is batched."""
    return dj.Params.tree_unflatten(
        None, [0 if f.name == "m3" else None for f in dataclasses.fields(dj.Params)]
    )


def test_vmap_over_payload_mass_equals_loop(moving_state, generic_control):
    masses = np.array([200.0, 240.0, 300.0, 380.0, 500.0])
    state, control = jnp.asarray(moving_state), jnp.asarray(generic_control)
    batched = dj.Params(m3=jnp.asarray(masses))
    f = lambda p: dj.state_derivative(state, control, p)  # noqa: E731
    swept = jax.jit(jax.vmap(f, in_axes=(_only_m3_batched(),)))(batched)
    # the same sweep mapped over a scalar that builds the Params inside
    swept_scalar = jax.jit(jax.vmap(lambda m3: f(dj.Params(m3=m3))))(jnp.asarray(masses))
    jitted = jax.jit(f)
    loop = np.stack([jitted(dj.Params(m3=float(m))) for m in masses])
    assert swept.shape == (5, 14)
    np.testing.assert_allclose(swept, loop, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(swept_scalar, loop, rtol=1e-13, atol=1e-13)
    assert np.min(np.ptp(loop[:, 7:], axis=0)) > 1e-4  # every acceleration depends on m3


def test_grad_with_respect_to_payload_mass(moving_state, generic_control):
    state, control = jnp.asarray(moving_state), jnp.asarray(generic_control)

    def y_acceleration(m3):
        return dj.state_derivative(state, control, dj.Params(m3=m3))[8]

    gradient = jax.jit(jax.grad(y_acceleration))(300.0)
    h = 1e-3
    masses = jnp.array([300.0 + h, 300.0 - h])
    plus, minus = jax.jit(jax.vmap(y_acceleration))(masses)
    finite_difference = (plus - minus) / (2 * h)
    np.testing.assert_allclose(gradient, finite_difference, rtol=1e-7)
    assert abs(float(gradient)) > 1e-4

    # grad with respect to the whole pytree gives a Params of sensitivities
    sensitivities = jax.jit(jax.grad(lambda p: dj.state_derivative(state, control, p)[8]))(dj.Params())
    assert isinstance(sensitivities, dj.Params)
    np.testing.assert_allclose(sensitivities.m3, gradient, rtol=1e-12)
    assert float(sensitivities.g) == pytest.approx(-1.0, abs=0.5)  # y_s'' falls by about 1 per unit of g


def test_params_flatten_round_trip():
    p = dj.Params(m3=380.0, Cd=0.8)
    leaves, tree = jax.tree_util.tree_flatten(p)
    assert len(leaves) == len(dataclasses.fields(dj.Params))
    assert jax.tree_util.tree_unflatten(tree, leaves) == p
    assert dj.Params(**p.to_dict()) == p
