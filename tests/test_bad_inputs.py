"""Bad inputs, table-driven: each is refused before any work, with a message that names the input, its value
and the rule; a CLI user gets one line and an exit code, never a traceback."""

import json
import math
import os

import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax import cli, ilqr, scenarios
from duhsls_jax.studies import files

INF, NAN = math.inf, math.nan


def _problem(**changes):
    return scenarios.scenario_problem("hover", duration=0.2, ts=0.1)._replace(**changes)


def _guess():
    return jnp.tile(dj.hover_control(dj.Params()), (2, 1))


LIBRARY = [
    ("Params l1 infinite", lambda: dj.Params(l1=INF), r"Params.l1 = inf is invalid: it must be finite"),
    ("Params g infinite", lambda: dj.Params(g=INF), r"Params.g = inf is invalid: it must be finite"),
    ("Params m3 text", lambda: dj.Params(m3="heavy"), r"Params.m3 = 'heavy' is invalid: it must be a real number"),
    ("Params m3 NaN", lambda: dj.Params(m3=NAN), r"Params.m3 = nan is invalid: it must be finite"),
    ("wind NaN", lambda: dj.constant_wind(NAN), r"constant_wind speed = nan must be finite"),
    ("step wind infinite", lambda: dj.step_wind(after=INF), r"step_wind after = inf must be finite"),
    ("line-search budget 0", lambda: dj.ILQRConfig(line_search_steps=0),
     r"ILQRConfig.line_search_steps = 0 must be a whole number >= 1"),
    ("regularisation factor 1", lambda: dj.ILQRConfig(regularization_factor=1.0),
     r"ILQRConfig.regularization_factor = 1.0 must be > 1"),
    ("tolerance NaN", lambda: dj.ILQRConfig(tolerance=NAN), r"ILQRConfig.tolerance = nan must be finite"),
    ("Ts infinite", lambda: dj.ILQRConfig(ts=INF), r"ILQRConfig.ts = inf must be finite"),
    ("armijo 1", lambda: dj.ILQRConfig(armijo=1.0), r"ILQRConfig.armijo = 1.0 must lie in \(0, 1\)"),
    ("unknown integrator", lambda: dj.ILQRConfig(integrator="rk45"), r"integrator 'rk45' is unknown"),
    ("swapped bounds", lambda: ilqr.solve(_problem(control_lower=_problem().control_upper,
                                                   control_upper=_problem().control_lower), _guess(),
                                          dj.ILQRConfig(ts=0.1)),
     r"control_lower\[0\] = 6500.0 must be below control_upper\[0\] = 0.0 \(swapped bounds\?\)"),
    ("NaN bound", lambda: ilqr.solve(_problem(control_lower=jnp.full(4, jnp.nan)), _guess(), dj.ILQRConfig(ts=0.1)),
     r"control_lower = \[nan, nan, nan, nan\] holds NaN"),
    ("Ts of problem and config differ", lambda: ilqr.solve(_problem(), _guess(), dj.ILQRConfig(ts=0.01)),
     r"the problem was built for ts = 0.1 s but the config steps dt = 0.01 s"),
    ("design: swapped bounds", lambda: dj.design(_problem(control_lower=_problem().control_upper,
                                                          control_upper=_problem().control_lower),
                                                 dj.ILQRConfig(ts=0.1), initial=_guess()),
     r"control_lower\[0\] = 6500.0 must be below control_upper\[0\] = 0.0 \(swapped bounds\?\)"),
    ("design: Ts of problem and config differ", lambda: dj.design(_problem(), dj.ILQRConfig(ts=0.01),
                                                                   initial=_guess()),
     r"the problem was built for ts = 0.1 s but the config steps dt = 0.01 s"),
    ("design: no config", lambda: dj.design(_problem(), _guess()), r"config must be an ILQRConfig"),
    ("integer initial state", lambda: ilqr.solve(_problem(initial_state=jnp.zeros(14, int)), _guess(),
                                                 dj.ILQRConfig(ts=0.1)),
     r"initial_state has dtype int64: it must be a real float array"),
    ("simulate dt 0", lambda: dj.simulate(dj.simulation.zero_order_hold_policy(_guess()), _problem().initial_state,
                                          dj.Params(), steps=2, dt=0.0), r"dt = 0.0 must be > 0"),
    ("replay too short", lambda: dj.simulate(dj.simulation.zero_order_hold_policy(_guess()),
                                             _problem().initial_state, dj.Params(), steps=5, dt=0.1),
     r"the replayed controls hold 2 steps, fewer than steps = 5"),
    ("simulate too long", lambda: dj.simulate(dj.simulation.zero_order_hold_policy(_guess()),
                                              _problem().initial_state, dj.Params(), steps=10**10, dt=0.1),
     r"a simulation of 10000000000 steps would need about .* GB of arrays, above the limit of .* GB \(raise it with memory_limit_gb="),
    ("solve too long", lambda: ilqr.validate_problem(
        scenarios.scenario_problem("hover", duration=1e5, ts=0.01), jnp.zeros((10**7, 4)), dj.ILQRConfig()),
     r"an iLQR solve of 10000000 steps would need about 120 GB of arrays"),
]


@pytest.mark.parametrize("call, message", [case[1:] for case in LIBRARY], ids=[case[0] for case in LIBRARY])
def test_library_refuses_with_name_value_and_rule(call, message):
    with pytest.raises(ValueError, match=message):
        call()


CLI = [
    ("payload infinite", ["simulate", "--payload", "inf"], 2, "argument --payload: 'inf' must be a finite number > 0"),
    ("duration infinite", ["simulate", "--duration", "inf"], 2, "argument --duration: 'inf' must be a finite number"),
    ("duration text", ["solve", "--duration", "long"], 2, "argument --duration: 'long' is not a number"),
    ("Ts too small", ["simulate", "--ts", "1e-11", "--duration", "1"], 2,
     "would need about 2.4e+04 GB of arrays, above the limit of "),
    ("iterations 0", ["solve", "--max-iterations", "0"], 2, "argument --max-iterations: '0' must be a whole number"),
    ("payload too heavy", ["solve", "--payload", "600", "--duration", "1"], 2, "526.5 kg"),
    ("runs per mass 0", ["reproduce", "--montecarlo-runs-per-mass", "0"], 2,
     "argument --montecarlo-runs-per-mass: '0' must be a whole number >= 1"),
    ("tune steps 1.5", ["tune", "--steps", "1.5"], 2, "argument --steps: '1.5' must be a whole number >= 1"),
    ("sharpness negative", ["tune", "--smooth-limits", "10,-3"], 2,
     "argument --smooth-limits: '-3' must be a finite number > 0"),
    ("sharpnesses decreasing", ["tune", "--smooth-limits", "30,10"], 2,
     "argument --smooth-limits: '30,10': the sharpnesses of a continuation must increase"),
    ("parameter spread negative", ["montecarlo", "--param-spread", "-0.1"], 2,
     "argument --param-spread: '-0.1' must be a finite number >= 0"),
    ("parameter spread NaN", ["montecarlo", "--param-spread", "nan"], 2,
     "argument --param-spread: 'nan' must be a finite number >= 0"),
    ("unknown uncertainty preset", ["montecarlo", "--uncertainty", "robustest"], 2,
     "argument --uncertainty: uncertainty 'robustest' is neither a preset (none, standard) nor a file"),
    ("controller twice", ["montecarlo", "--controllers", "ilqr,lqr,ilqr"], 2,
     "argument --controllers: 'ilqr,lqr,ilqr': ['ilqr'] given more than once"),
    ("unknown controller", ["montecarlo", "--controllers", "ilqr,pid"], 2,
     "argument --controllers: 'ilqr,pid': use one or more of ['ilqr', 'lqr', 'lmc', 'mpc'] (['pid'] unknown)"),
]


def test_cli_refuses_a_malformed_uncertainty_file_naming_it_and_the_field(tmp_path, capsys):
    model = tmp_path / "model.json"
    model.write_text(json.dumps({"parameters": {"m1": {"relative": -0.05}}}))
    assert cli.main(["montecarlo", "--uncertainty", str(model), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert f"argument --uncertainty: {model}: parameters.m1.relative = -0.05 must be finite and >= 0" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, code, message", [case[1:] for case in CLI], ids=[case[0] for case in CLI])
def test_cli_refuses_with_one_line_and_an_exit_code(argv, code, message, tmp_path, capsys):
    assert cli.main(argv + ["--out", str(tmp_path / "out")]) == code
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_cli_output_folder_that_is_a_file_or_read_only(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["solve", "--duration", "0.2", "--ts", "0.1", "--out", str(blocker)]) == 4
    assert f"--out {blocker}: is a file, not a folder" in capsys.readouterr().err
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert cli.main(["solve", "--duration", "0.2", "--ts", "0.1", "--out", str(locked)]) == 4
        assert "not writable" in capsys.readouterr().err


def test_memory_limit_flag_raises_the_limit(tmp_path, capsys):
    argv = ["simulate", "--ts", "1e-3", "--duration", "0.01", "--out", str(tmp_path)]
    assert cli.main(["--memory-limit-gb", "1e-9"] + argv) == 2
    assert "above the limit of 1e-09 GB" in capsys.readouterr().err
    assert cli.main(["--memory-limit-gb", "100"] + argv) == 0
    assert not any(name.startswith("DUHSLS_MEMORY") for name in os.environ)  # an argument, not a setting
    assert cli.main(["--memory-limit-gb", "1e-9", "tune", "--quick", "--out", str(tmp_path)]) == 2
    assert "the tuning's 1 designs of 10 steps would need" in capsys.readouterr().err


def _never_compiled(*args, **kwargs):
    raise AssertionError("compiled before the memory check")


def test_memory_limit_argument_refuses_before_any_compile(monkeypatch):
    from duhsls_jax.control.ilqr import solver
    from duhsls_jax.model import simulation

    monkeypatch.setattr(solver, "solve_unchecked", _never_compiled)
    monkeypatch.setattr(simulation, "simulate_unchecked", _never_compiled)
    problem = _problem()
    with pytest.raises(ValueError, match=r"an iLQR solve of 2 steps would need about .* GB of arrays, above "
                                         r"the limit of 1e-09 GB"):
        ilqr.solve(problem, _guess(), ilqr.ILQRConfig(ts=0.1), memory_limit_gb=1e-9)
    with pytest.raises(ValueError, match=r"a simulation of 2 steps would need .* above the limit of 1e-09 GB"):
        dj.simulate(simulation.zero_order_hold_policy(_guess()), problem.initial_state, dj.Params(), steps=2,
                    dt=0.1, memory_limit_gb=1e-9)
    with pytest.raises(ValueError, match=r"memory_limit_gb = 0.0 must be > 0"):
        dj.simulate(simulation.zero_order_hold_policy(_guess()), problem.initial_state, dj.Params(), steps=2,
                    dt=0.1, memory_limit_gb=0)


def test_the_default_memory_limit_is_a_share_of_the_machine():
    import jax

    from duhsls_jax import validation

    if jax.devices()[0].platform == "cpu":  # JAX reports no memory of its own for the host
        assert validation.total_memory_bytes() == os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    total_gb = validation.total_memory_bytes() / 1e9
    assert validation.memory_limit_gb() == pytest.approx(validation.MEMORY_FRACTION * total_gb)
    assert validation.memory_limit_gb(3) == 3.0


@pytest.mark.slow
def test_a_sweep_refuses_a_design_above_its_memory_limit(tmp_path):
    from duhsls_jax.studies import montecarlo

    config = montecarlo.SweepConfig(masses=(300.0,), runs_per_mass=1, duration=0.5, ts=0.05, chunk_size=1)
    with pytest.raises(ValueError, match=r"an iLQR solve of 10 steps would need .* above the limit of 1e-09 GB"):
        montecarlo.run_sweep(config, tmp_path, memory_limit_gb=1e-9)


def test_unexpected_errors_are_one_line_unless_debug(tmp_path, capsys, monkeypatch):
    from duhsls_jax.cli import simulate

    def broken(args, progress):
        raise RuntimeError("the simulator broke")

    monkeypatch.setattr(simulate, "run", broken)  # the parser is built per call: it takes this one
    assert cli.main(["simulate", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "duhsls simulate: unexpected error: RuntimeError: the simulator broke (--debug shows the traceback)"]
    assert cli.main(["--debug", "simulate", "--out", str(tmp_path)]) == 1
    assert "Traceback (most recent call last)" in capsys.readouterr().err


def test_ctrl_c_stops_cleanly_with_its_own_exit_code(tmp_path, capsys, monkeypatch):
    from duhsls_jax.cli import simulate

    def interrupted(args, progress):
        raise KeyboardInterrupt

    monkeypatch.setattr(simulate, "run", interrupted)
    assert cli.main(["simulate", "--out", str(tmp_path)]) == 130
    assert "interrupted; what was written is kept, and the same command resumes" in capsys.readouterr().err


def test_result_files_are_strict_json_and_written_whole(tmp_path):
    path = tmp_path / "r.json"
    files.write_json(path, {"cost": math.nan, "gain": np.float64(math.inf), "xs": np.array([1.0, math.nan])})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"cost": None, "gain": None, "xs": [1.0, None]}
    assert not (tmp_path / "r.json.partial").exists()
    path.write_text('{"cost": 1')  # killed mid-write by something else
    with pytest.raises(ValueError, match=r"the result r.json .* is corrupt"):
        files.load_json(path, "the result r.json")
