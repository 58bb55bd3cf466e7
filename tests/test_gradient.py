"""Gradients through the solve (`ilqr.design`): KKT-form implicit gradients against a dense KKT solve and FD.

- A linear-quadratic problem (linear dynamics with the open-loop hover's
  unstable rate, +0.81/s, active control limits) on a 30 s horizon: the KKT
  gradient equals the dense KKT solve's to round-off, and the single-shooting
  gradient, which rolls the controls out open-loop, does not.
- The hover problem (20 s at Ts = 0.1 s, N = 200): the KKT gradient against
  central finite differences of full re-solves, warm-started from the base
  solution, w.r.t. diagonals of Q, R, F, the payload mass and the initial
  state. On this horizon the single-shooting gradient was measured 1e-5 to
  5e-3 off the same differences (docs/tuning.md; not re-run here: its
  compilation alone takes 5 minutes on the 2-core test machine).
- A solve that did not converge gives NaN cotangents, and the status says so.

One compiled value-and-gradient function per problem serves the base point
and every finite-difference point (the reverse pass there is wasted work at
these sizes, a compilation saved).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import duhsls_jax as dj
from duhsls_jax.control import ilqr
from duhsls_jax.control.cost import CostWeights
from duhsls_jax.control.ilqr import kkt
from duhsls_jax.control.ilqr.kkt import KKT_TOLERANCE, POLISH_TARGET, free_controls
from duhsls_jax.control.lqr import riccati_backward
from duhsls_jax.studies import scenarios

# ---------------------------------------------------------------------------- linear-quadratic


class LinearModel(NamedTuple):
    A: jnp.ndarray  # (n, n)
    B: jnp.ndarray  # (n, m)
    c: jnp.ndarray  # (n,)


@dataclasses.dataclass(frozen=True)
class LinearStep:
    """x_{k+1} = A x_k + B u_k + c, a custom `ILQRConfig(dynamics=...)`."""

    dt: float

    def __call__(self, state, control, t, params):
        return params.A @ state + params.B @ control + params.c


LQ_N, LQ_DT = 200, 0.15  # 30 s: the unstable mode grows by e^(0.81 * 30) ~ 4e10 open-loop


def _lq_problem(steps=LQ_N):
    rng = np.random.default_rng(7)
    n, m = 3, 2
    vectors = np.eye(n) + 0.3 * rng.standard_normal((n, n))
    continuous = vectors @ np.diag([0.81, -0.5, -1.3]) @ np.linalg.inv(vectors)
    A = np.asarray(jax.scipy.linalg.expm(jnp.asarray(LQ_DT * continuous)))
    assert np.max(np.abs(np.linalg.eigvals(A))) == pytest.approx(np.exp(0.81 * LQ_DT))  # unstable
    model = LinearModel(jnp.asarray(A), jnp.asarray(0.5 * rng.standard_normal((n, m))),
                        jnp.asarray(0.02 * rng.standard_normal(n)))
    Q, R = np.diag(rng.uniform(0.5, 2.0, n)), np.diag(rng.uniform(0.05, 0.2, m))
    t = LQ_DT * np.arange(steps + 1)
    reference = np.stack([np.sin(0.3 * t), np.cos(0.2 * t), 0.5 * np.ones_like(t)], axis=1)
    return ilqr.ILQRProblem(
        jnp.asarray([1.5, -1.0, 0.5]), jnp.asarray(reference),
        jnp.asarray(0.1 * rng.standard_normal((steps, m))),
        CostWeights(jnp.asarray(Q), jnp.asarray(R), jnp.asarray(3.0 * Q)), model,
        jnp.asarray([-0.5, -0.4]), jnp.asarray([0.4, 0.5]),
    )


def _dense_kkt_solution(problem, free, at_low):
    """(states, controls) of the LQ problem by one dense solve of its KKT system, the active limits fixed."""
    Q, R, F = (0.5 * (w + w.T) for w in problem.weights)
    model = problem.params
    n, m = model.B.shape
    N = LQ_N
    H = jax.scipy.linalg.block_diag(*([Q] * N + [F] + [R] * N))
    h = -jnp.concatenate([
        jnp.einsum("ij,kj->ki", Q, problem.reference[:-1]).ravel(), F @ problem.reference[-1],
        jnp.einsum("ij,kj->ki", R, problem.control_ref).ravel()])
    C_x = jnp.kron(jnp.eye(N + 1), jnp.eye(n)) - jnp.kron(jnp.eye(N + 1, k=-1), model.A)
    C_u = -jnp.kron(jnp.eye(N + 1, N, k=-1), model.B)
    rows, cols = np.nonzero(~free)
    E = np.zeros((rows.size, (N + 1) * n + N * m))
    E[np.arange(rows.size), (N + 1) * n + rows * m + cols] = 1.0
    bounds = jnp.where(jnp.asarray(at_low[rows, cols]), problem.control_lower[cols],
                       problem.control_upper[cols])
    C = jnp.concatenate([jnp.concatenate([C_x, C_u], axis=1), jnp.asarray(E)])
    c = jnp.concatenate([problem.initial_state, jnp.tile(model.c, N), bounds])
    kkt = jnp.block([[H, C.T], [C, jnp.zeros((C.shape[0], C.shape[0]))]])
    z = jnp.linalg.solve(kkt, jnp.concatenate([-h, c]))
    return z[:(N + 1) * n].reshape(N + 1, n), z[(N + 1) * n:H.shape[0]].reshape(N, m)


def _weighted_sum(states, controls, seed):
    rng = np.random.default_rng(seed)
    return (jnp.sum(jnp.asarray(rng.standard_normal(states.shape)) * states)
            + jnp.sum(jnp.asarray(rng.standard_normal(controls.shape)) * controls))


def _max_relative_error(tree, reference):
    errors = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b))), tree, reference)
    return max(jax.tree.leaves(errors))


@pytest.fixture(scope="module")
def lq():
    problem = _lq_problem()
    config = ilqr.ILQRConfig(dynamics=LinearStep(LQ_DT), tolerance=1e-12, max_iterations=50)
    base = ilqr.design(problem, config, initial=_lqr_guess(problem))
    return problem, config, base


def _lqr_guess(problem):
    """The unconstrained LQR law around the reference: a closed-loop start (open loop, the guess explodes)."""
    model, n = problem.params, problem.control_ref.shape[0]
    A, B = (jnp.broadcast_to(a, (n,) + a.shape) for a in (model.A, model.B))
    zero = jnp.zeros(())
    back = riccati_backward(A, B, jnp.zeros((n, 3)), jnp.zeros((n, 2)), problem.weights, jnp.zeros(3), zero)
    return ilqr.InitialGuess(problem.control_ref, problem.reference, back.K)


def test_lq_kkt_gradient_equals_dense_kkt_and_single_shooting_does_not(lq):
    problem, config, base = lq
    assert int(base.status) == ilqr.SolverStatus.CONVERGED and float(base.kkt_residual) < 1e-9
    free = np.asarray(free_controls(problem, base.controls))
    at_low = np.asarray(base.controls) <= np.asarray(problem.control_lower)[None]
    assert 0.1 < free.mean() < 0.95  # some limits are active
    warm = ilqr.InitialGuess.from_solution(base)

    def through(gradient):
        def objective(p):
            d = ilqr.design(p, config, gradient=gradient, initial=warm)
            return _weighted_sum(d.states, d.controls, 1)
        return jax.grad(objective)(problem)

    dense_states, dense_controls = _dense_kkt_solution(problem, free, at_low)
    np.testing.assert_allclose(np.asarray(base.states), np.asarray(dense_states), rtol=0, atol=1e-9)
    dense = jax.grad(lambda p: _weighted_sum(*_dense_kkt_solution(p, free, at_low), 1))(problem)
    # Q, R, F: J sees only their symmetric parts, so do the KKT cotangents.
    dense = dense._replace(weights=CostWeights(*(0.5 * (w + w.T) for w in dense.weights)))
    kkt_error = _max_relative_error(through("implicit"), dense)
    shooting_error = _max_relative_error(through("shooting"), dense)  # NaN counts as inaccurate
    print(f"relative error against the dense KKT solve: KKT {kkt_error:.2e}, shooting {shooting_error:.2e}")
    assert kkt_error < 1e-9
    assert not shooting_error < 1e-3


def test_a_solve_that_did_not_converge_gives_nan_cotangents(lq):
    problem, _, _ = lq
    config = ilqr.ILQRConfig(dynamics=LinearStep(LQ_DT), tolerance=1e-12, max_iterations=1)
    d, vjp = jax.vjp(lambda p: ilqr.design(p, config, initial=_lqr_guess(problem)), problem)
    assert int(d.status) == ilqr.SolverStatus.ITERATION_LIMIT
    cotangent = ilqr.Design(jnp.ones_like(d.states), jnp.ones_like(d.controls), jnp.ones_like(d.gains),
                            np.zeros(d.status.shape, jax.dtypes.float0), jnp.zeros_like(d.kkt_residual))
    (problem_bar,) = vjp(cotangent)
    assert all(bool(jnp.all(jnp.isnan(g))) for g in jax.tree.leaves(problem_bar))


def test_an_unverified_design_gets_gauss_newton_cotangents_only_when_asked(lq):
    problem, config, base = lq
    one_iteration = ilqr.ILQRConfig(dynamics=LinearStep(LQ_DT), tolerance=1e-12, max_iterations=1)

    def problem_bar(unverified, config, initial):
        d, vjp = jax.vjp(lambda p: ilqr.design(p, config, initial=initial, unverified=unverified), problem)
        cotangent = ilqr.Design(jnp.ones_like(d.states), jnp.ones_like(d.controls), jnp.ones_like(d.gains),
                                np.zeros(d.status.shape, jax.dtypes.float0), jnp.zeros_like(d.kkt_residual))
        return d, vjp(cotangent)[0]

    d, unverified = problem_bar("gauss_newton", one_iteration, _lqr_guess(problem))
    assert int(d.status) == ilqr.SolverStatus.ITERATION_LIMIT
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(unverified))
    # At a verified optimum the exact cotangents, whatever `unverified` says.
    warm = ilqr.InitialGuess.from_solution(base)
    exact, asked = (problem_bar(u, config, warm)[1] for u in ("nan", "gauss_newton"))
    assert _max_relative_error(asked, exact) == 0.0
    with pytest.raises(ValueError, match="unverified"):
        ilqr.design(problem, config, gradient="shooting", unverified="gauss_newton")


@pytest.mark.slow
def test_the_gauss_newton_cotangents_are_exact_on_linear_dynamics_only(lq, hover):
    # The Gauss-Newton KKT system drops the dynamics' second derivatives: nothing on linear dynamics,
    # a different direction on the DUH-SLS (its cosine on the 50 s hover: results/gauss_newton.json).
    def both(problem, step, design_, seed):
        terms = kkt.second_order_terms(step, problem, design_.states, design_.controls)
        rng = np.random.default_rng(seed)
        bars = (jnp.asarray(rng.standard_normal(design_.states.shape)),
                jnp.asarray(rng.standard_normal(design_.controls.shape)))
        return [ravel_pytree(kkt.kkt_cotangents(problem, design_.states, design_.controls, terms, *bars,
                                                exact=exact).problem)[0] for exact in (True, False)]

    problem, config, base = lq
    exact, gauss_newton = both(problem, config.step, base, 0)
    np.testing.assert_allclose(gauss_newton, exact, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(exact))))
    hover_config = ilqr.ILQRConfig(ts=HOVER_TS)
    exact, gauss_newton = both(hover.problem, hover_config.step, hover.warm, 0)
    cosine = float(exact @ gauss_newton / jnp.linalg.norm(exact) / jnp.linalg.norm(gauss_newton))
    print(f"hover, 20 s: Gauss-Newton against exact cotangents: cosine {cosine:.4f}")
    assert float(jnp.max(jnp.abs(gauss_newton - exact))) > 1e-3 * float(jnp.max(jnp.abs(exact)))
    assert cosine > 0.5


# A traced input that `solve` refuses when concrete: NaN value and cotangents, and the status says why. Four
# steps with both free and clamped controls (the limits' cotangents come from the clamped ones alone).

TINY_LIMITS = (jnp.asarray([-3.0, -0.4]), jnp.asarray([3.0, 0.5]))


def _tiny_lq():
    problem = _lq_problem(4)._replace(control_lower=TINY_LIMITS[0], control_upper=TINY_LIMITS[1], ts=LQ_DT)
    config = ilqr.ILQRConfig(dynamics=LinearStep(LQ_DT), tolerance=1e-12, max_iterations=50)
    return problem, config, _lqr_guess(problem)


def _tiny_objective(config, guess, gradient="implicit"):
    def objective(p):
        d = ilqr.design(p, config, gradient, initial=guess)
        return _weighted_sum(d.states, d.controls, 0) + jnp.sum(d.gains), d

    return jax.jit(jax.value_and_grad(objective, has_aux=True))


def _invalid_tiny_problems(problem):
    Q, R, _ = problem.weights
    model = problem.params
    return {
        "Q not PSD": problem._replace(weights=problem.weights._replace(Q=Q.at[0, 0].set(-5.0))),
        "NaN in R": problem._replace(weights=problem.weights._replace(R=R.at[1, 0].set(jnp.nan))),
        "NaN reference": problem._replace(reference=problem.reference.at[2, 1].set(jnp.nan)),
        "inf initial state": problem._replace(initial_state=problem.initial_state.at[0].set(jnp.inf)),
        "NaN in params": problem._replace(params=model._replace(c=model.c.at[1].set(jnp.nan))),
        "swapped limits": problem._replace(control_lower=TINY_LIMITS[1], control_upper=TINY_LIMITS[0]),
    }


def _all_nan(tree):
    return all(bool(jnp.all(jnp.isnan(x))) for x in jax.tree.leaves(tree))


@pytest.mark.slow
def test_a_traced_invalid_input_gives_nan_value_and_gradient_and_says_why():
    problem, config, guess = _tiny_lq()
    value_and_grad = _tiny_objective(config, guess)  # one compile for every case: same shapes, all traced
    (value, d), grads = value_and_grad(problem)
    assert int(d.status) == ilqr.SolverStatus.CONVERGED and np.isfinite(float(value))
    free = free_controls(problem, d.controls)
    assert bool(jnp.any(free)) and not bool(jnp.all(free))
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    for name, invalid in _invalid_tiny_problems(problem).items():
        with pytest.raises(ValueError):  # concrete: refused
            ilqr.design(invalid, config, initial=guess)
        (value, d), grads = value_and_grad(invalid)
        assert int(d.status) == ilqr.SolverStatus.INVALID_INPUT, name
        assert np.isnan(float(value)) and _all_nan((d.states, d.controls, d.gains)), name
        assert _all_nan(grads), name


def test_solve_under_jit_gives_nan_and_says_why_for_a_traced_invalid_input():
    problem, config, guess = _tiny_lq()
    solve = jax.jit(lambda p: ilqr.solve(p, guess, config))  # one compile: every case has the same shapes
    assert int(solve(problem).status) == ilqr.SolverStatus.CONVERGED
    for name in ("Q not PSD", "swapped limits"):
        solution = solve(_invalid_tiny_problems(problem)[name])
        assert int(solution.status) == ilqr.SolverStatus.INVALID_INPUT, name
        assert np.isnan(float(solution.cost)) and _all_nan((solution.states, solution.controls)), name


@pytest.mark.extended
@pytest.mark.parametrize("gradient", ["shooting", "unrolled"])
def test_a_traced_invalid_input_gives_nan_gradients_on_every_path(gradient):
    problem, config, guess = _tiny_lq()
    config = dataclasses.replace(config, max_iterations=10) if gradient == "unrolled" else config
    value_and_grad = _tiny_objective(config, guess, gradient)
    (value, d), grads = value_and_grad(_invalid_tiny_problems(problem)["Q not PSD"])
    assert int(d.status) == ilqr.SolverStatus.INVALID_INPUT
    assert np.isnan(float(value)) and _all_nan(grads)


@pytest.mark.extended
def test_checkify_on_design_names_the_traced_input():
    from jax.experimental import checkify

    problem, config, guess = _tiny_lq()
    checked = jax.jit(checkify.checkify(lambda p: ilqr.design(p, config, initial=guess).controls,
                                        errors=checkify.user_checks))
    error, _ = checked(problem)
    assert error.get() is None
    error, controls = checked(_invalid_tiny_problems(problem)["NaN reference"])
    assert "reference holds a value that is not finite" in error.get() and _all_nan(controls)


# ---------------------------------------------------------------------------- hover, finite differences


HOVER_DURATION, HOVER_TS = 20.0, 0.1
FD_RTOL = 1e-6


class HoverSetup(NamedTuple):
    problem: ilqr.ILQRProblem
    value_and_grad: object  # (problem, initial) -> ((phi, status), problem-bar), jitted
    warm: ilqr.InitialGuess
    value: float
    grad: ilqr.ILQRProblem


@pytest.fixture(scope="module")
def hover():
    problem = scenarios.scenario_problem("hover", duration=HOVER_DURATION, ts=HOVER_TS)
    config = ilqr.ILQRConfig(ts=HOVER_TS, tolerance=1e-10, max_iterations=200)
    n = problem.control_ref.shape[0]
    rng = np.random.default_rng(3)
    weights = (jnp.asarray(rng.standard_normal((n + 1, 14))),
               jnp.asarray(rng.standard_normal((n, 4))) * jnp.asarray([[1e-3, 1e-3, 1.0, 1.0]]))

    def objective(p, initial):
        # The states and controls only: the gains' derivative is plain reverse mode through one
        # backward pass (tests/test_tuning.py and the benchmark include it); here it would double
        # the compilation.
        d = dj.design(p, config, initial=initial)
        return jnp.sum(weights[0] * d.states) + jnp.sum(weights[1] * d.controls), (d.status, d)

    value_and_grad = jax.jit(jax.value_and_grad(objective, has_aux=True))
    (value, (status, base)), grad = value_and_grad(problem, ilqr.initial_guess(problem, "lqr", config))
    assert int(status) == ilqr.SolverStatus.CONVERGED
    assert float(base.kkt_residual) < 1e-8  # the Newton polish (1e-2 and worse straight from the solver)
    return HoverSetup(problem, value_and_grad, ilqr.InitialGuess.from_solution(base),
                      float(value), grad)


def _central_difference(setup, perturb, h):
    """(f(+h) - f(-h)) / 2h of re-solves, and whether both ends kept the base solution's active set."""
    values, same_active_set = [], True
    base = free_controls(setup.problem, setup.warm.controls)
    for sign in (1.0, -1.0):
        (value, (status, d)), _ = setup.value_and_grad(perturb(sign * h), setup.warm)
        assert int(status) == ilqr.SolverStatus.CONVERGED
        values.append(float(value))
        same_active_set &= bool(jnp.all(free_controls(setup.problem, d.controls) == base))
    return (values[0] - values[1]) / (2 * h), same_active_set


def _weight_entry(problem, name, i, h):
    w = getattr(problem.weights, name)
    return problem._replace(weights=problem.weights._replace(**{name: w.at[i, i].add(h)}))


# (name, perturbation, step, cotangent). Each step is small enough that no control enters or leaves
# its limit between the two ends (a change of the active set is a kink of the solution map: on the
# 4 s hover at Ts = 0.04 s, h = 0.1 kg for m3 moved one limit and gave 14 % off, h = 1e-3 kg 1.5e-8)
# and large enough to stay above round-off. The thrust-angle entries of R barely move this
# objective (dphi/dR22 = 2e-5 at phi = 36: round-off-limited differences, 6e-5 at best); the
# linear-quadratic test checks all of R exactly.
HOVER_CASES = [
    ("Q[0,0]", lambda p, h: _weight_entry(p, "Q", 0, h), 1e-2, lambda g: g.weights.Q[0, 0]),
    ("Q[4,4]", lambda p, h: _weight_entry(p, "Q", 4, h), 1.0, lambda g: g.weights.Q[4, 4]),
    ("Q[9,9]", lambda p, h: _weight_entry(p, "Q", 9, h), 1.0, lambda g: g.weights.Q[9, 9]),
    ("R[0,0]", lambda p, h: _weight_entry(p, "R", 0, h), 1e-6, lambda g: g.weights.R[0, 0]),
    ("R[1,1]", lambda p, h: _weight_entry(p, "R", 1, h), 1e-6, lambda g: g.weights.R[1, 1]),
    ("F[1,1]", lambda p, h: _weight_entry(p, "F", 1, h), 1e-1, lambda g: g.weights.F[1, 1]),
    ("m3", lambda p, h: p._replace(params=p.params.replace(m3=p.params.m3 + h)), 1e-2, lambda g: g.params.m3),
    ("x0[0]", lambda p, h: p._replace(initial_state=p.initial_state.at[0].add(h)), 1e-5,
     lambda g: g.initial_state[0]),
    ("x0[3]", lambda p, h: p._replace(initial_state=p.initial_state.at[3].add(h)), 1e-5,
     lambda g: g.initial_state[3]),
    ("x0[10]", lambda p, h: p._replace(initial_state=p.initial_state.at[10].add(h)), 1e-5,
     lambda g: g.initial_state[10]),
]
# The default run checks one entry of each field (and a rate of x0); each re-solve pair costs seconds.
EXTENDED_HOVER_CASES = {"Q[4,4]", "Q[9,9]", "R[1,1]", "x0[0]", "x0[3]"}


@pytest.mark.slow
@pytest.mark.parametrize("name, perturb, h, pick", [
    pytest.param(*case, id=case[0], marks=[pytest.mark.extended] if case[0] in EXTENDED_HOVER_CASES else [])
    for case in HOVER_CASES])
def test_hover_kkt_gradient_agrees_with_finite_differences(hover, name, perturb, h, pick):
    fd, same_active_set = _central_difference(hover, lambda dh: perturb(hover.problem, dh), h)
    kkt = float(pick(hover.grad))
    print(f"d/d {name}: FD {fd:.12g}  KKT {kkt:.12g}  relative difference {abs(kkt - fd) / abs(fd):.1e}")
    assert same_active_set
    assert kkt == pytest.approx(fd, rel=FD_RTOL)



@pytest.mark.slow
def test_the_newton_polish_goes_on_until_the_kkt_residual_is_small(hover):
    # From a loose solve (tolerance 1e-4, relative residual 62 there) Newton's residual falls
    # quadratically, measured 0.18, 2.5e-6, 6e-11: a fixed two steps would stop above KKT_TOLERANCE
    # and give NaN cotangents. The polished point is the tight solve's (the fixture, 1e-10 + polish).
    loose = ilqr.ILQRConfig(ts=HOVER_TS, tolerance=1e-4, max_iterations=200)
    d = jax.jit(dj.design, static_argnames=("config",))(hover.problem, loose)
    assert int(d.status) == ilqr.SolverStatus.CONVERGED
    assert float(d.kkt_residual) <= POLISH_TARGET < KKT_TOLERANCE
    scale = jnp.max(jnp.abs(hover.warm.controls), axis=0)
    gap = jnp.max(jnp.abs(d.controls - hover.warm.controls), axis=0) / scale
    print("largest control difference to the tight solve, relative per channel:", gap)
    assert float(jnp.max(gap)) < 1e-10


@pytest.mark.extended
def test_a_float32_design_is_verified_at_its_round_off():
    # The float32 polished residual sits at float32's round-off, above the float64 tolerance: with a float64
    # tolerance every float32 design would be converged with a NaN gradient; with its own it is verified.
    problem = scenarios.scenario_problem("hover", duration=1.0, ts=0.1, dtype=jnp.float32)
    config = ilqr.ILQRConfig(ts=0.1, tolerance=1e-5, max_iterations=200)
    d = jax.jit(dj.design, static_argnames=("config",))(problem, config)
    assert d.controls.dtype == jnp.float32 and int(d.status) == ilqr.SolverStatus.CONVERGED
    assert KKT_TOLERANCE < float(d.kkt_residual) <= kkt.kkt_tolerance(jnp.float32)
