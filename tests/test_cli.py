"""The `duhsls` commands as a user runs them: outputs written, bad input refused with a clear message."""

import json

import numpy as np
import pytest

from duhsls_jax import cli


def test_simulate_writes_csv_and_figure(tmp_path):
    assert cli.main(["simulate", "--duration", "0.3", "--ts", "0.01", "--out", str(tmp_path)]) == 0
    data = np.loadtxt(tmp_path / "simulation.csv", delimiter=",", skiprows=1)
    assert data.shape == (31, 15)
    np.testing.assert_allclose(data[0, 1:3], [5.0, 10.0])
    assert (tmp_path / "open_loop.png").stat().st_size > 0


def test_simulate_npz(tmp_path):
    assert cli.main(["simulate", "--duration", "0.1", "--format", "npz", "--out", str(tmp_path)]) == 0
    with np.load(tmp_path / "simulation.npz") as f:
        assert f["states"].shape == (11, 14)


@pytest.mark.slow
def test_solve_writes_the_whole_problem(tmp_path):
    rc = cli.main(
        [
            "solve",
            "--scenario",
            "hover",
            "--duration",
            "1.0",
            "--ts",
            "0.1",
            "--max-iterations",
            "3",
            "--gauss-newton",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc in (0, 3)  # 3: finished without converging (status in the JSON)
    report = json.loads((tmp_path / "solution.json").read_text())
    for key in (
        "status",
        "iterations",
        "cost_history",
        "cost",
        "terminal_position_error_m",
        "compile_s",
        "solve_s",
        "ts",
        "horizon_steps",
        "integrator",
        "initial_state",
        "Q",
        "R",
        "F",
        "control_ref",
        "control_limits",
        "params",
    ):
        assert key in report, key
    assert report["horizon_steps"] == 10 and report["control_ref"][0] == pytest.approx(5390.0)
    assert report["control_curvature"] is False and report["stationarity_check"] is False
    with np.load(tmp_path / "solution.npz") as f:
        assert f["states"].shape == (11, 14) and f["controls"].shape == (10, 4)
        assert f["gains"].shape == (10, 4, 14) and f["feedforward"].shape == (10, 4)
        assert f["reference"].shape == (11, 14)


def test_solve_in_float32(tmp_path):
    rc = cli.main(["solve", "--duration", "1.0", "--ts", "0.1", "--dtype", "float32", "--out", str(tmp_path)])
    assert rc in (0, 3)
    assert json.loads((tmp_path / "solution.json").read_text())["dtype"] == "float32"
    with np.load(tmp_path / "solution.npz") as f:
        assert f["states"].dtype == np.float32 and f["gains"].dtype == np.float32


def test_infeasible_payload_is_refused_with_value_and_limit(tmp_path, capsys):
    rc = cli.main(["solve", "--payload", "600", "--duration", "1", "--out", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "600.0 kg" in err and "526.5 kg" in err and "6500 N" in err


def test_bad_time_step_is_refused(tmp_path, capsys):
    assert cli.main(["simulate", "--ts", "-1", "--out", str(tmp_path)]) == 2
    assert "argument --ts: '-1' must be a finite number > 0" in capsys.readouterr().err


def test_reproduce_refuses_a_folder_of_other_sweeps_before_any_stage(tmp_path, capsys):
    held = tmp_path / "montecarlo" / "per_mass"
    held.mkdir(parents=True)
    (held / "montecarlo.json").write_text(json.dumps({"settings": {"settings_hash": "other", "seed": 7}}))
    assert cli.main(["reproduce", "--duration", "20", "--ts", "0.1", "--out", str(tmp_path)]) == 2
    assert "holds a sweep with other settings (differing: seed)" in capsys.readouterr().err
    assert not (tmp_path / "results.json").exists()  # refused before the first stage


def test_reproduce_weights_from_a_tuning_file_are_checked_and_used(tmp_path, capsys):
    from duhsls_jax.control.cost import paper_weights
    from duhsls_jax.studies import reproduce

    paper = {k: np.diag(np.asarray(m)).tolist() for k, m in zip("QRF", paper_weights())}
    tuned = reproduce.ReproduceConfig(weights=paper | {"R": [2.0, 2.0, 3.0, 3.0]}).cost_weights()
    np.testing.assert_array_equal(np.diag(np.asarray(tuned.R)), [2.0, 2.0, 3.0, 3.0])
    np.testing.assert_array_equal(np.asarray(tuned.Q), np.asarray(paper_weights().Q))
    with pytest.raises(ValueError, match=r"R\[1\] = -1.0: weights must be finite and > 0"):
        reproduce.ReproduceConfig(weights=paper | {"R": [1.0, -1.0, 1.0, 1.0]})
    with pytest.raises(ValueError, match="the F diagonal must have 14 entries, not 4"):
        reproduce.ReproduceConfig(weights=paper | {"F": [1.0] * 4})
    bad = tmp_path / "tuning.json"
    bad.write_text(json.dumps({"weights": paper | {"Q": [1.0] * 13}}))
    assert cli.main(["reproduce", "--quick", "--weights", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert "the Q diagonal must have 14 entries, not 13" in capsys.readouterr().err
    assert not (tmp_path / "r" / "results.json").exists()


def _options(command):
    """{flag: argparse action} of one subcommand."""
    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if a.dest == "command"]
    return {flag: action for action in sub.choices[command]._actions for flag in action.option_strings}


def test_choices_and_defaults_are_the_librarys():
    from duhsls_jax import ilqr, scenarios
    from duhsls_jax.cli.montecarlo import parse_masses
    from duhsls_jax.control.cost import CONTROL_REFERENCES
    from duhsls_jax.model.discretisation import INTEGRATORS
    from duhsls_jax.studies.montecarlo import MODES, REDESIGN_INITS, SweepConfig

    solve = _options("solve")
    assert solve["--scenario"].choices == scenarios.SCENARIOS
    assert solve["--init"].choices == ilqr.INITIALISATIONS
    assert solve["--variant"].choices == ilqr.VARIANTS
    assert solve["--control-ref"].choices == CONTROL_REFERENCES
    assert solve["--duration"].default == scenarios.DEFAULT_DURATION
    assert solve["--tolerance"].default == ilqr.ILQRConfig().tolerance
    for command in ("simulate", "solve", "montecarlo"):
        assert _options(command)["--integrator"].choices == INTEGRATORS, command
    montecarlo = _options("montecarlo")
    assert (montecarlo["--mode"].choices, montecarlo["--redesign-init"].choices) == (MODES, REDESIGN_INITS)
    assert montecarlo["--design-init"].choices == ilqr.INITIALISATIONS
    assert parse_masses(montecarlo["--masses"].default) == SweepConfig().masses


def test_a_scenario_added_to_the_library_is_accepted_by_solve(monkeypatch, tmp_path):
    from duhsls_jax.studies import scenarios

    # one entry in the library's table, nothing in the CLI
    monkeypatch.setitem(scenarios.SCENARIO_BUILDERS, "hover_copy", scenarios.SCENARIO_BUILDERS["hover"])
    monkeypatch.setattr(scenarios, "SCENARIOS", tuple(scenarios.SCENARIO_BUILDERS))
    args = cli.build_parser().parse_args(["solve", "--scenario", "hover_copy", "--out", str(tmp_path)])
    assert args.scenario == "hover_copy"
    copy = scenarios.scenario_problem("hover_copy", duration=1.0, ts=0.1)
    hover = scenarios.scenario_problem("hover", duration=1.0, ts=0.1)
    assert (copy.reference == hover.reference).all() and (copy.initial_state == hover.initial_state).all()
