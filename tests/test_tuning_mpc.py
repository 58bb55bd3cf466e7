"""Tuning the receding horizon's weights: settings, and the closed-loop gradient of `tune --controller mpc`.

The run and its gradient check share one compiled program (`tuning.QUICK`
with `controller="mpc"`: hover, 1 s at Ts 0.1, a plan of 4 samples re-made
every 2); compiling its reverse pass takes minutes, so they are `-m extended`.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duhsls_jax.control import mpc
from duhsls_jax.model.params import Params
from duhsls_jax.studies import run_folder, scenarios, tuning
from duhsls_jax.studies.tuning import mpc as mpc_tuning
from duhsls_jax.studies.tuning.run import CHECKPOINT, _load_checkpoint, _save_checkpoint, settings_dict
from duhsls_jax.studies.tuning.step import TrainingState

QUICK_MPC = dataclasses.replace(tuning.QUICK, controller="mpc")


@pytest.mark.parametrize("changes, message", [
    ({"controller": "lqr"}, "controller 'lqr' is unknown"),
    ({"controller": "mpc", "mpc": mpc.MPCConfig()}, "differentiable = True"),
    ({"controller": "mpc", "smooth_limits": 50.0}, "smooth_limits = 50.0"),
])
def test_bad_mpc_tuning_settings_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(tuning.TuningConfig(), **changes)


def test_the_tuned_receding_horizon_fits_the_flight_and_its_settings_are_recorded():
    config = tuning.MPC_TUNING.mpc_config()
    assert (config.horizon, config.replan_interval, config.iterations) == (200, 10, 1)
    assert config.solver.differentiable and config.solver.ts == tuning.MPC_TUNING.ts
    short = dataclasses.replace(tuning.MPC_TUNING, duration=0.5, ts=0.05).mpc_config()  # 10 samples
    assert (short.horizon, short.replan_interval, short.solver.ts) == (10, 10, 0.05)
    settings = settings_dict(QUICK_MPC, np.float64)
    assert settings["controller"] == "mpc" and settings["mpc"]["horizon"] == 4
    # An iLQR tuning's settings name no receding horizon, so its folder's settings hash stays what it was.
    assert not {"controller", "mpc"} & set(settings_dict(tuning.QUICK, np.float64))


def test_the_memory_check_refuses_a_closed_loop_gradient_that_does_not_fit(tmp_path):
    with pytest.raises(ValueError, match="receding-horizon flights of 5000 steps"):
        tuning.run_tuning(dataclasses.replace(tuning.MPC_TUNING, duration=50.0), tmp_path,
                          memory_limit_gb=0.5)


def test_an_mpc_tuning_checkpoint_holds_no_warm_start_and_resumes(tmp_path):
    import optax

    start = tuning.paper_log_weights()

    def quadratic(weights):  # a stand-in objective: the optimiser's state is what the checkpoint keeps
        value = sum(jnp.sum((w - 0.3) ** 2) for w in weights)
        return value, jax.tree.map(lambda w: 2 * (w - 0.3), weights)

    folder = run_folder.RunFolder(tmp_path, run_folder.settings_hash({"controller": "mpc"}), {}, "tuning")
    carried = TrainingState(None, None, [])

    def run(steps, resume=None):
        return tuning.optimise(quadratic, start, steps=steps, learning_rate=0.05, patience=5, resume=resume,
                               checkpoint=lambda state: _save_checkpoint(folder, state, carried),
                               checkpoint_every=1)

    _, whole = run(4)
    run(2)
    with np.load(tmp_path / CHECKPOINT) as held:
        assert not [name for name in held.files if name.startswith("guess_")]
    template = tuning.OptimiserState(0, start, optax.adam(0.05).init(start), start, math.inf, 0, (), False)
    state, guess, _ = _load_checkpoint(folder, template, warm_start=False)
    assert guess is None and state.step == 2
    assert run(4, resume=state)[1] == whole


@pytest.mark.extended
def test_an_mpc_tuning_runs_and_its_gradient_matches_central_differences(tmp_path):
    result = tuning.run_tuning(QUICK_MPC, tmp_path)
    assert result["settings"]["controller"] == "mpc"
    assert all(math_finite(h["objective"]) and not h["skipped"] for h in result["history"])
    assert result["design_status_per_step"][0] == [["0 re-plan fallbacks"]]
    assert set(result["heldout_design_status"]["tuned"].values()) == {"0 re-plan fallbacks"}
    assert json.loads((tmp_path / "tuning.json").read_text())["weights"] == result["weights"]
    assert result["history"][-1]["objective"] < result["history"][0]["objective"]

    # The same compiled objective, a weight of Q and one of R against central differences.
    problem = scenarios.scenario_problem("hover", duration=QUICK_MPC.duration, ts=QUICK_MPC.ts)
    payloads = jnp.asarray(QUICK_MPC.plant_payloads)

    def value_and_grad(log_weights):
        (value, _), grads = mpc_tuning.objective_and_grad(
            log_weights, Params(), problem, payloads, QUICK_MPC.coefficients,
            config=QUICK_MPC.mpc_config(), integrator=QUICK_MPC.integrator)
        return float(value), grads

    start = tuning.paper_log_weights()
    _, grads = value_and_grad(start)
    assert float(jnp.max(jnp.abs(grads.log_f))) == 0.0  # F is unused: the terminal cost is P of Q and R
    # The best of three steps: the loop's value carries noise of a few 1e-8 of itself (it amplifies
    # round-off), which the smallest step turns into a 1e-2 error on log Q[0, 0], and it is piecewise smooth.
    for field, index in (("log_q", 0), ("log_r", 0)):
        errors = []
        for step in (1e-3, 1e-4, 1e-5):
            shifted = [start._replace(**{field: getattr(start, field).at[index].add(sign * step)})
                       for sign in (1, -1)]
            central = (value_and_grad(shifted[0])[0] - value_and_grad(shifted[1])[0]) / (2 * step)
            errors.append(abs(float(getattr(grads, field)[index]) - central) / abs(central))
        assert min(errors) < 1e-4, (field, errors)


def math_finite(value) -> bool:
    return value is not None and np.isfinite(value)
