"""Which optimum a design lands on: the active-set polish's multiplier test and the smooth design.

- The squashing s(v) of `smooth_limits`: inside the limits, increasing,
  within log(2) / b of v inside the box and the clip as b grows; its inverse
  and the squashed field's Jacobians against `jax.jacfwd`.
- `kkt.wrong_sign` and `kkt_residual(dual=True)` on multipliers set by hand.
- The smooth design on a tiny horizon tends to the box-limited design as the
  sharpness grows; a continuation in the sharpness is its stages, each
  solved from the one before; bad sharpnesses are refused.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duhsls_jax.control import ilqr
from duhsls_jax.control.ilqr import kkt
from duhsls_jax.control.ilqr.gradient import design
from duhsls_jax.control.ilqr.line_search import trajectory_cost
from duhsls_jax.control.ilqr.smooth import (
    SquashedField,
    SquashedParams,
    smooth_guess,
    smooth_problem,
    squash,
    squash_inverse,
    squashed_controls_and_gains,
)
from duhsls_jax.model.discretisation import ModelVectorField
from duhsls_jax.model.dynamics import hover_control, hover_state
from duhsls_jax.model.params import Params, control_limits
from duhsls_jax.studies import scenarios, tuning

LOWER, UPPER = jnp.array([0.0, -1.0]), jnp.array([10.0, jnp.inf])


def test_squash_stays_inside_increases_and_tends_to_the_clip():
    v = jnp.linspace(-20.0, 30.0, 2001)[:, None] * jnp.ones((1, 2))
    for b in (10.0, 1e3, 1e6):
        u = squash(v, LOWER, UPPER, b)
        assert bool(jnp.all(u[:, 0] >= LOWER[0])) and bool(jnp.all(u[:, 0] <= UPPER[0]))  # to round-off
        # increasing (strictly in exact arithmetic; far beyond a limit flat, to round-off)
        assert bool(jnp.all(jnp.diff(u, axis=0) >= -4 * jnp.finfo(u.dtype).eps * jnp.max(jnp.abs(v))))
        inside = (v[1:] > LOWER[None]) & (v[1:] < UPPER[None])
        assert bool(jnp.all(jnp.where(inside, jnp.diff(u, axis=0) > 0, True)))
        # within log(2) / b of the clip, b in units of the range (10 for the first channel)
        width = np.log(2.0) * np.array([10.0, 1.0]) / b
        assert bool(jnp.all(jnp.abs(u - jnp.clip(v, LOWER[None], UPPER[None])) <= width[None] * (1 + 1e-12)))
    middle = jnp.array([[5.0, 3.0]])
    assert np.asarray(squash(middle, LOWER, UPPER, 1e3)) == pytest.approx(np.asarray(middle), abs=1e-12)


def test_squash_inverse_round_trips_and_a_saturated_control_lands_near_the_edge():
    for b in (10.0, 100.0, 1e4):
        corner = np.array([10.0, 1.0]) / b  # 1 / rate: the range over b, or 1 / b on the one-sided channel
        v = jnp.array([[0.0 - 2 * corner[0], -1.0 - 2 * corner[1]], [4.0, 0.0], [10.0 + 3 * corner[0], 5.0]])
        u = squash(v, LOWER, UPPER, b)
        back = squash(squash_inverse(u, LOWER, UPPER, b), LOWER, UPPER, b)
        assert np.asarray(back) == pytest.approx(np.asarray(u), abs=1e-12)
    edge = squash_inverse(jnp.array([[10.0, 0.0]]), LOWER, UPPER, 100.0)
    assert float(edge[0, 0]) == pytest.approx(10.0 + 10.0 * 10.0 / 100.0, rel=1e-9)


def test_squashed_field_jacobians_agree_with_jacfwd():
    params = Params()
    low, high = control_limits(params)
    field = SquashedField(ModelVectorField())
    p = SquashedParams(params, low, high, jnp.asarray(50.0))
    x = hover_state().at[5].set(0.05)
    v = hover_control(params) + jnp.array([30.0, -20.0, 0.1, high[3] - hover_control(params)[3]])
    f, A, B = field.jacobians(x, v, 0.0, p)
    A_ref, B_ref = jax.jacfwd(field, argnums=(0, 1))(x, v, 0.0, p)
    assert np.asarray(f) == pytest.approx(np.asarray(field(x, v, 0.0, p)), rel=1e-12, abs=1e-12)
    assert np.asarray(A) == pytest.approx(np.asarray(A_ref), rel=1e-9, abs=1e-9)
    assert np.asarray(B) == pytest.approx(np.asarray(B_ref), rel=1e-9, abs=1e-12)


def _terms_with(problem, controls, q_u):
    """SecondOrderTerms whose B' lambda make Q_u = R (u - u_ref) + B' lambda equal `q_u`."""
    n_steps, m = controls.shape
    n = problem.initial_state.shape[0]
    control_cost = (controls - problem.control_ref) @ problem.weights.R
    B = jnp.broadcast_to(jnp.eye(n, m), (n_steps, n, m))
    costates = jnp.pad(q_u - control_cost, ((0, 0), (0, n - m)))
    zeros = jnp.zeros((n_steps, n, n))
    return kkt.SecondOrderTerms(zeros, B, costates, None, None, None)


def test_a_clamped_control_whose_multiplier_points_inward_is_found_and_counted():
    problem = scenarios.scenario_problem("hover", duration=0.3, ts=0.1)
    low, high = problem.control_lower, problem.control_upper
    controls = (problem.control_ref.at[:, 0].add(50.0)
                .at[0, 2].set(low[2]).at[1, 3].set(high[3]).at[2, 2].set(low[2]))
    # the scale: the largest |R (u - u_ref)| over the free controls, the thrusts' 50 N here
    scale = 50.0 * float(problem.weights.R[0, 0])
    q_u = jnp.zeros_like(controls)
    # (0, 2) at its lower limit, cost falling as it rises: wrong sign; (1, 3) at its upper limit, cost
    # rising as it rises: right sign; (2, 2) at its lower limit, wrong by less than the margin: a tie.
    q_u = q_u.at[0, 2].set(-1e-3 * scale).at[1, 3].set(-1e-3 * scale).at[2, 2].set(-1e-10 * scale)
    terms = _terms_with(problem, controls, q_u)
    wrong = np.asarray(kkt.wrong_sign(problem, controls, terms, 1e-8))
    assert wrong.sum() == 1 and wrong[0, 2]
    assert float(kkt.kkt_residual(problem, controls, terms)) == pytest.approx(0.0, abs=1e-12)
    assert float(kkt.kkt_residual(problem, controls, terms, dual=True)) == pytest.approx(1e-3, rel=1e-9)


def test_bad_settings_are_refused_with_name_and_value():
    with pytest.raises(ValueError, match="active_set_margin"):
        ilqr.ILQRConfig(active_set_margin=0.0)
    with pytest.raises(ValueError, match="smooth_limits = -1"):
        dataclasses.replace(tuning.QUICK, smooth_limits=-1.0)
    with pytest.raises(ValueError, match="smooth_limits = -1"):
        dataclasses.replace(tuning.QUICK, smooth_limits=(10.0, -1.0))
    with pytest.raises(ValueError, match="polish_steps = 0"):
        ilqr.ILQRConfig(polish_steps=0)
    problem = scenarios.scenario_problem("hover", duration=0.3, ts=0.1)
    for sharpness, message in ((0.0, "smooth_limits = 0"), ((30.0, 10.0), "must increase: .* 30.0 then 10.0"),
                               ((), "holds no sharpness")):
        with pytest.raises(ValueError, match=message):
            design(problem, ilqr.ILQRConfig(ts=0.1), initial=problem.control_ref, smooth_limits=sharpness)


def test_a_tuning_continuation_trains_at_its_last_sharpness():
    # The continuation runs once for the first warm starts; the steps design at its last sharpness.
    assert dataclasses.replace(tuning.QUICK, smooth_limits=(10.0, 30.0)).training_sharpness == 30.0
    assert dataclasses.replace(tuning.QUICK, smooth_limits=30.0).training_sharpness == 30.0
    assert tuning.QUICK.training_sharpness is None


def _limited_hover():
    """The hover (0.6 s at Ts = 0.1 s) with the thrust angles limited to 0.3 of the LQR guess's largest,
    so that the box-limited design holds some of them at a limit; (problem, config, LQR guess)."""
    problem = scenarios.scenario_problem("hover", duration=0.6, ts=0.1)
    config = ilqr.ILQRConfig(ts=0.1, tolerance=1e-12, max_iterations=100)
    angle = 0.3 * float(jnp.max(jnp.abs(ilqr.initial_guess(problem, "lqr", config).controls[:, 2:])))
    problem = problem._replace(control_lower=problem.control_lower.at[2:].set(-angle),
                               control_upper=problem.control_upper.at[2:].set(angle))
    return problem, config, ilqr.initial_guess(problem, "lqr", config)


@pytest.mark.extended
def test_a_continuation_is_its_stages_each_solved_from_the_one_before():
    # One iteration a solve and no Newton polish ("unrolled"): unfinished stages, so that each leaves its
    # mark on the design (the polish takes this small problem to the same point from either start).
    problem, config, guess = _limited_hover()
    config = dataclasses.replace(config, max_iterations=1)
    squashed, squashed_config = smooth_problem(problem, config, 10.0)
    stage = ilqr.solve(squashed, smooth_guess(problem, 10.0, guess), squashed_config)
    controls, gains = squashed_controls_and_gains(problem, 10.0, stage.controls, stage.gains)
    jitted = jax.jit(functools.partial(design, gradient="unrolled"), static_argnames=("config",))
    from_stage = ilqr.InitialGuess(controls, stage.states, gains)
    chained = jitted(problem, config, initial=from_stage, smooth_limits=30.0)
    continued = jitted(problem, config, initial=guess, smooth_limits=(10.0, 30.0))
    direct = jitted(problem, config, initial=guess, smooth_limits=30.0)
    span = (problem.control_upper - problem.control_lower)[None]
    assert float(jnp.max(jnp.abs(continued.controls - chained.controls) / span)) < 1e-12
    assert float(jnp.max(jnp.abs(continued.controls - direct.controls) / span)) > 1e-6


@pytest.mark.extended
def test_the_smooth_design_tends_to_the_box_one():
    problem, config, guess = _limited_hover()
    jitted = jax.jit(design, static_argnames=("config",))
    box = jitted(problem, config, initial=guess)
    assert int(jnp.sum(~kkt.free_controls(problem, box.controls))) > 0
    span = problem.control_upper - problem.control_lower
    gaps = []
    for b in (1e2, 1e3, 1e4):
        d = jitted(problem, config, initial=guess, smooth_limits=b)
        # A verified optimum at every sharpness (the smooth design's longer polish: SMOOTH_POLISH_STEPS).
        assert int(d.status) == ilqr.SolverStatus.CONVERGED
        assert float(d.kkt_residual) <= kkt.kkt_tolerance(jnp.float64)
        gaps.append(float(jnp.max(jnp.abs(d.controls - box.controls) / span[None])))
        cost = float(trajectory_cost(problem, d.states, d.controls))
        print(f"b {b:g}: control gap {gaps[-1]:.2e} of the range, J {cost:.12g}, "
              f"KKT residual {float(d.kkt_residual):.1e}")
    assert gaps[2] < gaps[0] and gaps[2] < 1e-6
