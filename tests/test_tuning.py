"""Weight tuning: log-weights, the outer objective, gradients through the solve, the optax loop.

The gradient tests share one small problem (`tuning.QUICK`: hover, 1 s at
Ts 0.1, a plant with m3 = 330 kg so the gains matter) and one compiled
function, the implicit path's value and gradient, which also evaluates
the central differences (float64). The
resume test and the tune_weights example run that same setting, so they
reuse the implicit path's compiled objective.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import Crash, count_traces, crash_after

from duhsls_jax.control import ilqr
from duhsls_jax.control.cost import paper_weights
from duhsls_jax.model.params import Params
from duhsls_jax.studies import run_folder, scenarios, tuning
from duhsls_jax.studies.tuning.step import TrainingState, training_step

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

FD_RTOL = 1e-4  # central differences of a solve converged to ~1e-12 relative cost decrease


# ---------------------------------------------------------------------------- fast tests


def test_wind_cases_whose_disturbance_starts_after_the_horizon_are_left_out_of_the_heldout_set():
    # 50 s holds the step (at 25 s) and the gust (from 20 s)
    assert tuning.skipped_wind_cases(tuning.TuningConfig()) == []
    assert tuning.skipped_wind_cases(tuning.TuningConfig(duration=22.0)) == ["hover_wind_step"]
    assert tuning.skipped_wind_cases(tuning.TuningConfig(duration=10.0)) == ["hover_wind_step",
                                                                              "hover_wind_gust"]
    assert tuning.skipped_wind_cases(tuning.QUICK) == []  # winds off


def test_log_weights_round_trip():
    lw = tuning.paper_log_weights()
    w = lw.to_weights()
    for a, b in zip(w, paper_weights()):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14)
    again = tuning.LogWeights.from_dict(lw.to_dict())
    for a, b in zip(again, lw):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14, atol=1e-14)


def test_closed_loop_terms_by_hand():
    n = 4
    reference = jnp.zeros((n + 1, 14))
    states = reference.at[:, 0].set(3.0).at[:, 1].set(4.0).at[:, 3].set(0.1)
    hover = jnp.array([5000.0, 5000.0])
    controls = jnp.zeros((n, 4)).at[:, :2].set(5000.0).at[1, 0].set(6000.0)
    controls = controls.at[:, 2].set(jnp.array([0.0, 0.1, 0.2, 0.3]))
    terms = tuning.closed_loop_terms(states, controls, reference, hover, 0.1, 1e-4)
    assert float(terms.tracking) == pytest.approx(25.0)
    assert float(terms.swing) == pytest.approx(0.01)
    assert float(terms.peak_thrust) == pytest.approx(0.2, abs=1e-4 * math.log(8) + 1e-9)
    assert float(terms.thrust_angle_rate) == pytest.approx(1.0)
    assert float(terms.steady_tracking) == 0.0  # the run (0.4 s) ends before t_s = 10 s
    value = tuning.weighted_objective(terms, tuning.ObjectiveCoefficients(1.0, 2.0, 3.0, 4.0, 1e-4))
    assert float(value) == pytest.approx(25.0 + 0.02 + 3 * float(terms.peak_thrust) + 4.0)
    # Eq. (44) from t_s: the error is 5 m before t = 0.2 s and 0 from it on (t_s = 0.2: steps 2-4 of 0-4).
    settling = states.at[2:, :2].set(0.0)
    assert float(tuning.closed_loop_terms(settling, controls, reference, hover, 0.1, 1e-4, 0.2)
                 .steady_tracking) == pytest.approx(0.0, abs=1e-12)
    assert float(tuning.closed_loop_terms(settling, controls, reference, hover, 0.1, 1e-4, 0.1)
                 .steady_tracking) == pytest.approx(5.0 / 4)
    from_start = tuning.closed_loop_terms(states, controls, reference, hover, 0.1, 1e-4, 0.0)
    assert float(from_start.steady_tracking) == pytest.approx(5.0)  # |(3, 4)| at every step
    steady = tuning.ObjectiveCoefficients(0.0, 0.0, 0.0, 0.0, 1e-4, steady_tracking=100.0)
    assert float(tuning.weighted_objective(from_start, steady)) == pytest.approx(500.0)


def _quadratic(target):
    def value_and_grad(lw):
        value = sum(jnp.sum((a - b) ** 2) for a, b in zip(lw, target))
        return value, jax.tree.map(lambda a, b: 2 * (a - b), lw, target)

    return value_and_grad


def test_optimise_lowers_a_quadratic_and_checkpoints():
    start = tuning.paper_log_weights()
    target = jax.tree.map(lambda v: v + 0.5, start)
    saved = []
    best, history = tuning.optimise(_quadratic(target), start, steps=20, learning_rate=0.02, patience=5,
                                    checkpoint=saved.append, checkpoint_every=5)
    assert len(history) == 20 and not any(r.skipped for r in history)
    assert history[-1].objective < 0.2 * history[0].objective
    assert [state.step for state in saved] == [5, 10, 15, 20]
    assert isinstance(best, tuning.LogWeights)
    # Resumed from the step-10 checkpoint, the run ends exactly where the uninterrupted one did.
    resumed_best, resumed = tuning.optimise(_quadratic(target), start, steps=20, learning_rate=0.02,
                                            patience=5, resume=saved[1])
    assert resumed == history
    for a, b in zip(resumed_best, best):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_optimise_skips_and_records_a_non_finite_gradient():
    start = tuning.paper_log_weights()
    target = jax.tree.map(lambda v: v + 0.5, start)
    good, calls = _quadratic(target), []

    def flagged(lw):
        calls.append(lw)
        value, grad = good(lw)
        if len(calls) == 3:  # the flagged input: a NaN gradient
            grad = grad._replace(log_r=grad.log_r.at[1].set(jnp.nan))
        return value, grad

    _, history = tuning.optimise(flagged, start, steps=5, learning_rate=0.1, patience=10)
    assert [r.skipped for r in history] == [False, False, True, False, False]
    assert history[2].reason == "non-finite gradient"
    assert history[2].to_dict()["grad_norm"] is None
    # The skipped step made no optimiser update; the next call is halfway back to the best weights (the
    # previous step's on this descending quadratic), not the same weights again.
    for flagged_at, best, after in zip(calls[2], calls[1], calls[3]):
        np.testing.assert_allclose(np.asarray(after), np.asarray(best + (flagged_at - best) / 2), rtol=1e-15)
    assert np.all(np.isfinite(np.concatenate([np.asarray(v) for v in calls[-1]])))


def test_optimise_stops_early_without_improvement():
    start = tuning.paper_log_weights()
    _, history = tuning.optimise(lambda lw: (jnp.asarray(1.0), jax.tree.map(jnp.zeros_like, lw)), start,
                                 steps=50, learning_rate=0.1, patience=3)
    assert len(history) == 4


def test_config_rejects_unknown_gradient():
    with pytest.raises(ValueError, match="gradient"):
        tuning.TuningConfig(gradient="magic")


# ---------------------------------------------------------------------------- through the solver


class Setup:
    """`tuning.QUICK`'s training problem and solver settings (so `run_tuning(QUICK)` reuses the compile)."""

    def __init__(self):
        self.params = Params()
        problem = scenarios.scenario_problem("hover", duration=tuning.QUICK.duration, ts=tuning.QUICK.ts)
        self.problems = tuning.stack_trees([problem])
        self.implicit = tuning.QUICK.solver()
        self.u0 = tuning.stack_trees([ilqr.initial_guess(problem, "hover", self.implicit)])
        self.payloads = jnp.array(tuning.QUICK.plant_payloads)
        self.coefficients = tuning.ObjectiveCoefficients()
        self.log_weights = tuning.paper_log_weights()

    def value(self, lw=None, params=None, problems=None):
        # The gradient's program evaluates the differences too: one compile for the tests, not two.
        (value, _), _ = self.grad(lw, params, problems)
        return float(value)

    def grad(self, lw=None, params=None, problems=None):
        return tuning.objective_and_grad(lw or self.log_weights, params or self.params,
                                         self.problems if problems is None else problems, self.u0,
                                         self.payloads, self.coefficients, config=self.implicit,
                                         gradient="implicit", unverified=tuning.QUICK.unverified)


@pytest.fixture(scope="module")
def setup():
    return Setup()


@pytest.fixture(scope="module")
def implicit(setup):
    return setup.grad()


WEIGHT_ENTRIES = [("log_q", 0), ("log_q", 3), ("log_q", 9), ("log_r", 0), ("log_r", 2), ("log_f", 1)]


def _fd_weights(setup, field, i, h=1e-5):
    lw = setup.log_weights
    plus = lw._replace(**{field: getattr(lw, field).at[i].add(h)})
    minus = lw._replace(**{field: getattr(lw, field).at[i].add(-h)})
    return (setup.value(plus) - setup.value(minus)) / (2 * h)


@pytest.mark.slow
def test_gradients_agree_with_finite_differences(setup, implicit):
    # The implicit (KKT) path through the gains and the closed loop. The unrolled path compiles for
    # three more minutes here: `python -m benchmarks --sections tuning` times both.
    (value_i, aux), grads_i = implicit
    assert int(aux["status"][0]) == ilqr.SolverStatus.CONVERGED
    scale = max(float(jnp.max(jnp.abs(g))) for g in grads_i[0])
    for field, i in WEIGHT_ENTRIES:
        fd = _fd_weights(setup, field, i)
        gi = float(getattr(grads_i[0], field)[i])
        print(f"d/d {field}[{i}]: FD {fd:.10g}  implicit {gi:.10g}")
        assert gi == pytest.approx(fd, rel=FD_RTOL, abs=1e-6 * scale)


@pytest.mark.slow
def test_gradients_wrt_initial_state_and_payload_mass(setup, implicit):
    _, (_, params_i, problems_i) = implicit
    h = 1e-3
    fd_m3 = (setup.value(params=setup.params.replace(m3=300.0 + h))
             - setup.value(params=setup.params.replace(m3=300.0 - h))) / (2 * h)
    print(f"d/d m3: FD {fd_m3:.10g}  implicit {float(params_i.m3):.10g}")
    assert float(params_i.m3) == pytest.approx(fd_m3, rel=FD_RTOL)
    for index, h in ((0, 1e-5), (2, 1e-6), (10, 1e-6)):
        x0 = setup.problems.initial_state
        plus = setup.problems._replace(initial_state=x0.at[0, index].add(h))
        minus = setup.problems._replace(initial_state=x0.at[0, index].add(-h))
        fd = (setup.value(problems=plus) - setup.value(problems=minus)) / (2 * h)
        gi = float(problems_i.initial_state[0, index])
        print(f"d/d x0[{index}]: FD {fd:.10g}  implicit {gi:.10g}")
        assert gi == pytest.approx(fd, rel=FD_RTOL, abs=1e-8)


@pytest.mark.slow
def test_new_weights_do_not_recompile_and_adam_lowers_the_objective(setup, implicit):
    state = {"u0": setup.u0}

    def value_and_grad(lw):
        (value, aux), grads = tuning.objective_and_grad(lw, setup.params, setup.problems, state["u0"],
                                                        setup.payloads, setup.coefficients,
                                                        config=setup.implicit, gradient="implicit",
                                                        unverified=tuning.QUICK.unverified)
        state["u0"] = aux["guess"]
        return value, grads[0]

    value_and_grad(setup.log_weights)  # compiled here, if no test before did
    with count_traces() as traces:
        _, history = tuning.optimise(value_and_grad, setup.log_weights, steps=3, learning_rate=0.05,
                                     patience=5)
    assert traces() == 0
    assert not any(r.skipped for r in history)
    assert history[-1].objective < history[0].objective


TINY = tuning.QUICK  # the gradient tests' problem and solver settings: the compiled objective is reused


@pytest.mark.slow
def test_tuning_resumes_from_its_checkpoint_and_refuses_other_settings(tmp_path):
    whole = tuning.run_tuning(TINY, tmp_path / "whole")

    def stop_after(steps):
        def progress(event):
            if event.unit == "step" and event.done == steps:
                with pytest.raises(ValueError, match="is in use by another run"):  # locked for the run
                    run_folder.lock(tmp_path / "cut").__enter__()
                raise KeyboardInterrupt
        return progress

    with pytest.raises(KeyboardInterrupt):
        tuning.run_tuning(TINY, tmp_path / "cut", progress=stop_after(2))
    assert not (tmp_path / "cut" / "tuning.json").exists()
    resumed = tuning.run_tuning(TINY, tmp_path / "cut")
    assert resumed["resumed_from_step"] == 1  # the last checkpoint before the interrupt
    assert resumed["history"] == whole["history"] and resumed["weights"] == whole["weights"]
    assert resumed["heldout"] == whole["heldout"]

    other = dataclasses.replace(TINY, learning_rate=0.2)
    with pytest.raises(ValueError, match=r"other settings \(differing: learning_rate\).*--overwrite"):
        tuning.run_tuning(other, tmp_path / "cut")
    # --overwrite starts the other run afresh, not from the old checkpoint: cut at its second step as
    # before, its checkpoint holds the new settings.
    with pytest.raises(KeyboardInterrupt):
        tuning.run_tuning(other, tmp_path / "cut", overwrite=True, progress=stop_after(2))
    with np.load(tmp_path / "cut" / "checkpoint.npz") as held:
        assert json.loads(str(held["state"]))["step"] == 1
        assert json.loads(str(held["settings"]))["learning_rate"] == 0.2


@pytest.mark.slow
def test_tune_weights_example(tmp_path, capsys):
    # In this process (not a subprocess) so that it reuses the compiled objective of the tests above.
    example = importlib.util.spec_from_file_location("tune_weights", EXAMPLES / "tune_weights.py")
    module = importlib.util.module_from_spec(example)
    example.loader.exec_module(module)
    module.main(["--quick", "--steps", "1", "--duration", str(tuning.QUICK.duration), "--ts",
                 str(tuning.QUICK.ts), "--scenarios", "hover", "--out", str(tmp_path)])
    assert "held-out objective" in capsys.readouterr().out and (tmp_path / "tuning.json").exists()


def test_a_step_without_gradient_names_the_designs_that_are_not_verified_optima():
    reason = tuning.no_gradient_reason(("hover", "tracking1", "tracking2"),
                                       ["converged", "iteration_limit", "converged"], [1e-10, 12.0, 3e-6])
    assert "hover" not in reason
    assert "tracking1 (iteration_limit, KKT residual 1.2e+01)" in reason
    assert "tracking2 (converged, KKT residual 3.0e-06)" in reason  # converged, but above KKT_TOLERANCE
    assert "Q_uu" in tuning.no_gradient_reason(("hover",), ["converged"], [1e-10])
    assert "Q_uu" not in tuning.no_gradient_reason(("hover",), ["converged"])  # not the implicit path
    unrolled = tuning.no_gradient_reason(("hover", "tracking1"), ["converged", "stalled"])  # no residuals
    assert "tracking1 (stalled)" in unrolled and "hover" not in unrolled
    assert list(tuning.unverified_designs(("hover", "tracking1"), ["converged", "iteration_limit"],
                                          [1e-10, 7.5])) == ["tracking1"]


def test_the_summary_counts_the_exact_gradients():
    steps = [[["converged, KKT residual 1.0e-10", "iteration_limit, KKT residual 7.5e+00"]],
             [["converged, KKT residual 2.0e+00"], ["converged, KKT residual 3.0e-09"]]]  # retried
    line = tuning.run._gradient_line({"settings": {"gradient": "implicit", "unverified": "gauss_newton"},
                                      "design_status_per_step": steps})
    assert "exact for 2 of 3 training designs" in line and "Gauss-Newton" in line


def test_config_rejects_an_unknown_reverse_pass_for_unverified_designs():
    with pytest.raises(ValueError, match="unverified 'zero' is unknown"):
        tuning.TuningConfig(unverified="zero")


# The training step's policy, on a fake evaluation: (value, grads, status codes, KKT residuals, guess reached)
# per call, the guess it was called with recorded.
CONVERGED, CAP = int(ilqr.SolverStatus.CONVERGED), int(ilqr.SolverStatus.ITERATION_LIMIT)


def _fake(*results):
    calls = []

    def evaluate(log_weights, guess):
        calls.append(guess)
        value, grad, status, residual, reached = results[len(calls) - 1]
        grads = jax.tree.map(lambda w: jnp.full_like(w, grad), log_weights)
        aux = {"status": jnp.asarray(status, float), "kkt_residual": jnp.asarray(residual),
               "guess": (jnp.asarray(reached),)}
        return value, aux, grads

    return evaluate, calls


def _step(evaluate, before, gradient="implicit", retries=1):
    return training_step(evaluate, tuning.paper_log_weights(), before, names=("hover", "tracking1"),
                         gradient=gradient, retries=retries)


START = TrainingState(("start",), None, [])


def test_a_step_without_gradient_is_solved_again_from_the_design_it_reached():
    evaluate, calls = _fake((5.0, math.nan, [CONVERGED, CAP], [1e-12, 3.0], 1.0),
                            (4.0, 0.5, [CONVERGED, CONVERGED], [1e-12, 1e-12], 2.0))
    outcome = _step(evaluate, START)
    assert calls[0] == ("start",) and float(calls[1][0]) == 1.0  # the retry starts where the first stopped
    assert outcome.value == 4.0 and float(outcome.grads.log_q[0]) == 0.5
    assert float(outcome.state.guess[0]) == 2.0 and outcome.state.status == ["converged", "converged"]
    assert outcome.attempts == [["converged, KKT residual 1.0e-12", "iteration_limit, KKT residual 3.0e+00"],
                                ["converged, KKT residual 1.0e-12", "converged, KKT residual 1.0e-12"]]
    assert outcome.messages == [] and outcome.state.approximate == []


def test_retries_run_out_and_the_step_says_why_it_has_no_gradient():
    evaluate, calls = _fake(*[(5.0, math.nan, [CONVERGED, CAP], [1e-12, 3.0], 1.0)] * 3)
    outcome = _step(evaluate, START, retries=2)
    assert len(calls) == len(outcome.attempts) == 3 and math.isnan(float(outcome.grads.log_r[0]))
    names, statuses = ("hover", "tracking1"), ["converged", "iteration_limit"]
    assert outcome.messages == [tuning.no_gradient_reason(names, statuses, [1e-12, 3.0])]
    assert outcome.state.approximate == ["tracking1"]


def test_a_non_finite_value_or_design_keeps_the_warm_start_and_is_not_retried():
    for value, reached in ((math.nan, 1.0), (5.0, math.inf)):
        evaluate, calls = _fake((value, math.nan, [CONVERGED, CONVERGED], [1e-12, 1e-12], reached))
        outcome = _step(evaluate, START)
        assert len(calls) == 1 and outcome.state.guess == ("start",)
        assert "no gradient although every design converged" in outcome.messages[0]


def test_the_unrolled_path_never_retries_nor_warm_starts():
    evaluate, calls = _fake((5.0, math.nan, [CONVERGED, CAP], [math.nan, math.nan], 1.0))
    outcome = _step(evaluate, START, gradient="unrolled", retries=3)
    assert len(calls) == 1 and outcome.state.guess == ("start",)
    assert "tracking1 (iteration_limit): not a verified" in outcome.messages[0]  # no residual to name
    evaluate, _ = _fake((5.0, 0.5, [CONVERGED, CAP], [math.nan, math.nan], 1.0))
    outcome = _step(evaluate, START, gradient="unrolled")
    assert outcome.state.guess == ("start",) and outcome.messages == []  # no Gauss-Newton notice either


def test_the_gauss_newton_notice_is_given_when_the_approximate_designs_change():
    approximate = (5.0, 0.5, [CONVERGED, CAP], [1e-12, 3.0], 1.0)
    evaluate, _ = _fake(approximate, approximate, (5.0, 0.5, [CAP, CAP], [2.0, 3.0], 1.0))
    first = _step(evaluate, START)
    assert first.messages == ["Gauss-Newton (approximate) gradient from the design of tracking1 "
                              "(iteration_limit, KKT residual 3.0e+00): not a verified optimum"]
    assert len(first.attempts) == 1  # a (Gauss-Newton) gradient: no retry
    second = _step(evaluate, first.state)
    assert second.messages == []  # the same design as before
    third = _step(evaluate, second.state)
    assert third.state.approximate == ["hover", "tracking1"] and "hover" in third.messages[0]


def test_a_tuning_killed_between_any_two_writes_resumes_from_its_last_checkpoint(tmp_path):
    import optax

    start = tuning.paper_log_weights()
    target = jax.tree.map(lambda v: v + 0.5, start)
    settings = {"learning_rate": 0.02}
    folder = run_folder.RunFolder(tmp_path, run_folder.settings_hash(settings), settings, "tuning")
    guess = ilqr.InitialGuess(jnp.ones((1, 3, 4)), jnp.ones((1, 4, 14)), jnp.zeros((1, 3, 4, 14)))
    carried = TrainingState(guess, ["converged"], [])
    template = tuning.OptimiserState(0, start, optax.adam(0.02).init(start), start, math.inf, 0, (), False)

    def run(resume=None):
        return tuning.optimise(_quadratic(target), start, steps=6, learning_rate=0.02, patience=5,
                               checkpoint=lambda state: tuning.run._save_checkpoint(folder, state, carried),
                               checkpoint_every=1, resume=resume)

    best, history = run()
    for writes in range(6):  # a checkpoint per step and one at the end
        (tmp_path / tuning.run.CHECKPOINT).unlink(missing_ok=True)  # each crash starts afresh
        with crash_after(writes), pytest.raises(Crash):
            run()
        loaded = tuning.run._load_checkpoint(folder, template)
        if writes == 0:
            assert loaded is None
            continue
        state, saved_guess, status = loaded
        assert state.step == writes and status == ["converged"]
        jax.tree.map(np.testing.assert_array_equal, saved_guess, guess)
        resumed_best, resumed = run(resume=state)
        assert resumed == history
        jax.tree.map(np.testing.assert_array_equal, resumed_best, best)
