"""Red-team inputs, one rule a test: every guard runs before the work it guards and names what is wrong.

Each refusal comes before anything heavy is built or compiled: the builders
(`scenario_problem`, `initial_guess`, `solve_unchecked`, the studies' runners)
are replaced by functions that fail if reached, and each refusal is timed.
"""

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental import checkify

import duhsls_jax as dj
from duhsls_jax import cli, ilqr, scenarios
from duhsls_jax.cli import common
from duhsls_jax.cli.montecarlo import MAX_MASSES, parse_masses
from duhsls_jax.control import cost
from duhsls_jax.control.ilqr import defects, gradient, kkt, solver
from duhsls_jax.studies import montecarlo, reproduce, tuning

SECOND = 1.0  # a refusal comes within this, s (the machine may be busy: the checks take milliseconds)


def _never(function):
    """`function`'s signature (the CLI reads its defaults), failing if called."""
    @functools.wraps(function)
    def trap(*args, **kwargs):
        raise AssertionError(f"reached {function.__name__}: the guard should have refused first")

    return trap


@pytest.fixture
def no_work(monkeypatch):
    """Every builder of problems, guesses, solves, sweeps, reproductions and tunings fails if reached."""
    for module, name in ((scenarios, "scenario_problem"), (ilqr, "initial_guess"), (solver, "initial_guess"),
                         (gradient, "initial_guess"), (ilqr, "solve_unchecked"), (solver, "solve_unchecked"),
                         (gradient, "solve_unchecked"), (montecarlo, "run_sweep"),
                         (montecarlo.run, "initial_states"), (montecarlo.run, "design_nominal"),
                         (montecarlo.run, "solve_designs"), (reproduce, "run_reproduce"),
                         (tuning.run, "_tune")):
        monkeypatch.setattr(module, name, _never(getattr(module, name)))


def _refused(argv, tmp_path, capsys, code=2):
    """The CLI's stderr for `argv`, asserted refused with `code` within `SECOND` and without a traceback."""
    start = time.perf_counter()
    assert cli.main(argv + ["--out", str(tmp_path / "out")]) == code
    elapsed = time.perf_counter() - start
    err = capsys.readouterr().err
    assert elapsed < SECOND, f"refused after {elapsed:.2f} s: {err}"
    assert "Traceback" not in err
    return err


_HOVER = scenarios.scenario_problem("hover", duration=0.2, ts=0.1)  # built before `no_work` traps the builder


def _problem(**changes):
    return _HOVER._replace(**changes)


def _guess():
    return jnp.tile(dj.hover_control(dj.Params()), (2, 1))


# Guards before the work: the memory estimate from the arguments alone.

@pytest.mark.parametrize("argv, message", [
    (["solve", "--duration", "1e6", "--ts", "0.01"],
     "--duration 1e+06 s at --ts 0.01 s: an iLQR solve of 100000000 steps would need about 1.2e+03 GB"),
    (["montecarlo", "--duration", "1e6", "--ts", "0.05"],
     "--duration 1e+06 s at --ts 0.05 s: an iLQR solve of 20000000 steps would need about 240 GB"),
    (["reproduce", "--duration", "1e6"],
     "--duration 1e+06 s at --ts 0.01 s: an iLQR solve of 100000000 steps"),
    (["tune", "--duration", "1e6"], "the tuning's 3 designs of 100000000 steps would need about 3.6e+03 GB"),
    (["simulate", "--duration", "1e6", "--ts", "1e-6"], "(1000000000000 steps) would need about"),
], ids=["solve", "montecarlo", "reproduce", "tune", "simulate"])
def test_a_horizon_beyond_memory_is_refused_before_building(argv, message, no_work, tmp_path, capsys):
    err = _refused(["--memory-limit-gb", "10"] + argv, tmp_path, capsys)
    assert message in err and "above the limit of 10 GB" in err


def test_the_library_checks_memory_from_the_settings_before_building(no_work, tmp_path):
    with pytest.raises(ValueError, match=r"the sweep's design: an iLQR solve of 20000000 steps"):
        montecarlo.run.run_sweep(montecarlo.SweepConfig(duration=1e6, ts=0.05), tmp_path, memory_limit_gb=10)
    # The design fits (60 MB) but a chunk of 100 flights of 5000 steps (160 MB) does not.
    with pytest.raises(ValueError, match=r"a chunk of 100 runs of 5000 steps would need about 0.16 GB"):
        montecarlo.check_sweep_memory(montecarlo.SweepConfig(), memory_limit_gb=0.1)
    with pytest.raises(ValueError, match=r"a chunk of 2 runs of 5000 steps, 2 solves at once would need"):
        montecarlo.check_sweep_memory(montecarlo.SweepConfig(mode="redesign", chunk_size=2), devices=2,
                                      memory_limit_gb=0.1)
    with pytest.raises(ValueError, match=r"the tuning's 1 designs of 10 steps would need"):
        tuning.run_tuning(tuning.QUICK, tmp_path, memory_limit_gb=1e-9)
    assert not (tmp_path / ".lock").exists()  # refused before the folder was touched


def test_design_checks_memory_before_its_lqr_guess(no_work):
    with pytest.raises(ValueError, match=r"an iLQR solve of 2 steps would need .* above the limit of 1e-09"):
        dj.design(_problem(), ilqr.ILQRConfig(ts=0.1), memory_limit_gb=1e-9)


# Counts and ranges bounded before they are built.

@pytest.mark.parametrize("text, message", [
    ("200:300:1e-9", rf"the range holds 1e\+11 masses, more than {MAX_MASSES}: use a larger step"),
    ("200:300:0", r"start > 0, step > 0 and stop >= start"),
    ("300:200:10", r"start > 0, step > 0 and stop >= start"),
    ("200:inf:10", r"three finite numbers"),
    ("200:nan:10", r"three finite numbers"),
    ("200:300", r"three finite numbers"),
    ("inf", r"every mass must be a finite number > 0 kg"),
    ("nan,300", r"every mass must be a finite number > 0 kg"),
    ("-5,300", r"every mass must be a finite number > 0 kg"),
    ("heavy", r"use start:stop:step or a comma list of numbers"),
    ("300,300,400", r"--masses: 300 is given more than once"),
    ("200:200.0000000005:1e-13", r"is given more than once"),  # a step below the 1e-9 kg rounding
])
def test_masses_are_bounded_finite_and_distinct_before_the_grid_is_built(text, message):
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"--masses") as refused:
        parse_masses(text)
    assert time.perf_counter() - start < SECOND
    assert refused.match(message)


def test_the_cli_refuses_repeated_masses_before_the_sweep(no_work, tmp_path, capsys):
    err = _refused(["montecarlo", "--masses", "300,300,400"], tmp_path, capsys)
    assert "--masses: 300 is given more than once" in err


@pytest.mark.parametrize("changes, message", [
    ({"masses": (300, 300, 400)}, r"masses = \(300.0, 300.0, 400.0\) repeat 300 kg: give each mass once"),
    ({"masses": (300, math.inf)}, r"masses = \(300.0, inf\) must be a non-empty list of finite positive kg"),
    ({"angle_disturbance_deg": math.inf}, r"angle_disturbance_deg = inf must be finite and >= 0"),
    ({"position_disturbance_m": math.nan}, r"position_disturbance_m = nan must be finite and >= 0"),
    ({"marginal_window_s": math.inf}, r"marginal_window_s = inf must be finite and > 0"),
])
def test_a_sweep_config_refuses_repeated_or_non_finite_settings(changes, message):
    with pytest.raises(ValueError, match=message):
        montecarlo.SweepConfig(**changes)


@pytest.mark.parametrize("changes, message", [
    ({"scenarios": ("hover", "hover")}, r"scenarios = \('hover', 'hover'\) repeat 'hover': give each once"),
    ({"plant_payloads": (300.0, 300.0)}, r"plant_payloads = \(300.0, 300.0\) repeat 300.0"),
    ({"montecarlo_payloads": (250.0, 250.0)}, r"montecarlo_payloads = \(250.0, 250.0\) repeat 250.0"),
    ({"scenarios": ("hovr",)}, r"scenarios = \('hovr',\): use some of"),
])
def test_a_tuning_config_refuses_repeated_or_unknown_cases(changes, message):
    with pytest.raises(ValueError, match=message):
        tuning.TuningConfig(**changes)


def test_the_cli_refuses_repeated_scenarios(no_work, tmp_path, capsys):
    err = _refused(["tune", "--scenarios", "hover,tracking1,hover"], tmp_path, capsys)
    assert "argument --scenarios: hover is given more than once" in err


def test_no_repeats_names_the_flag_and_the_value():
    assert common.no_repeats("--controllers", ("ilqr", "lqr")) == ("ilqr", "lqr")
    with pytest.raises(ValueError, match=r"--controllers: lqr is given more than once"):
        common.no_repeats("--controllers", ("lqr", "ilqr", "lqr"))


# Every numeric option through the one checker of cli/common.py: nan and inf refused, naming the flag.

_CHECKERS = (common.positive, common.non_negative, common.finite, common.count, common.index)


def _numeric_options():
    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if a.dest == "command"]
    options = [([], action) for action in parser._actions if action.type is not None]
    for command, subparser in sub.choices.items():
        options += [([command], a) for a in subparser._actions if a.type is not None and a.option_strings]
    return options


def test_every_numeric_option_goes_through_the_common_checker():
    numeric = [(c, a) for c, a in _numeric_options() if a.type in (float, int) or a.type in _CHECKERS]
    assert len(numeric) > 30
    unchecked = [f"{' '.join(c)} {a.option_strings[0]}" for c, a in numeric if a.type not in _CHECKERS]
    assert not unchecked, f"options parsed by a bare float or int: {unchecked}"


@pytest.mark.parametrize("value", ["inf", "nan", "-inf"])
def test_every_numeric_option_refuses_non_finite_values_naming_the_flag(value, no_work, tmp_path, capsys):
    for command, action in _numeric_options():
        if action.type not in _CHECKERS:
            continue
        flag = action.option_strings[0]
        argv = [f"{flag}={value}"] + command if not command else command + [f"{flag}={value}"]
        err = _refused(argv, tmp_path, capsys)
        assert f"argument {flag}: {value!r} must be " in err, (command, flag, err)


@pytest.mark.parametrize("argv, message", [
    (["solve", "--max-iterations", "1e300"], "argument --max-iterations: '1e300' must be a whole number"),
    (["montecarlo", "--runs-per-mass", "inf"], "argument --runs-per-mass: 'inf' must be a whole number >= 1"),
    (["montecarlo", "--seed", "-1"], "argument --seed: '-1' must be a whole number >= 0"),
    (["montecarlo", "--design-chains", "inf"], "argument --design-chains: 'inf' must be a whole number"),
    (["montecarlo", "--devices", "0"], "argument --devices: '0' must be a whole number >= 1"),
    (["tune", "--steps", "1e300"], "argument --steps: '1e300' must be a whole number >= 1 (at most"),
    (["simulate", "--duration", "1e300", "--ts", "1e-300"],
     "--duration 1e+300 s and --ts 1e-300 s must give at least 1 whole step(s): --duration / --ts = inf"),
    (["montecarlo", "--duration", "1e300", "--ts", "1e-300"], "--duration / --ts = inf"),
    (["solve", "--duration", "0.001", "--ts", "0.01"], "--duration 0.001 s and --ts 0.01 s must give"),
])
def test_huge_counts_and_horizons_never_reach_an_integer_conversion(argv, message, no_work, tmp_path, capsys):
    err = _refused(argv, tmp_path, capsys)
    assert message in err and "OverflowError" not in err


# Messages: input files named with their path, advice that applies.

@pytest.mark.parametrize("content, message", [
    (None, "the --weights file {path} does not exist"),
    ('{"weights": {"Q": [1', "the --weights file {path} is corrupt (Expecting"),
    ('[1, 2]', "--weights {path} holds no 'weights' diagonals"),
    ('{"steps": 3}', "--weights {path} holds no 'weights' diagonals"),
    ('{"weights": {"Q": ["a"], "R": [], "F": []}}', "--weights {path}: could not convert string to float"),
], ids=["missing", "truncated", "a list", "no weights", "text weights"])
def test_a_bad_weights_file_is_named_with_its_path(content, message, no_work, tmp_path, capsys):
    path = tmp_path / "tuning.json"
    if content is not None:
        path.write_text(content)
    err = _refused(["reproduce", "--weights", str(path)], tmp_path, capsys)
    assert message.format(path=path) in err
    assert "--overwrite" not in err  # it would not help: the file is an input


def test_a_corrupt_result_file_advises_overwrite_where_it_helps(tmp_path):
    from duhsls_jax.studies import files, run_folder

    (tmp_path / "result.json").write_text('{"settings": ')
    folder = run_folder.RunFolder(tmp_path, "abc", {}, "study")
    with pytest.raises(ValueError, match=r"the study file .* is corrupt .*: delete it, or rerun with --over"):
        folder.claim(("result.json",))
    with pytest.raises(ValueError, match=r"the input .* is corrupt \(Expecting value") as refused:
        files.load_json(tmp_path / "result.json", "the input")  # no remedy offered: none was given
    assert "--overwrite" not in str(refused.value)


def test_every_command_with_a_resume_advice_has_its_flag():
    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if a.dest == "command"]
    for command in ("montecarlo", "reproduce", "tune"):  # they resume from, or replace, a run folder
        flags = {f for a in sub.choices[command]._actions for f in a.option_strings}
        assert {"--overwrite", "--recompute-corrupt"} <= flags, command


# The library and the CLI agree: a payload above the hover limit is refused by both.

@pytest.mark.parametrize("call", [
    lambda p: ilqr.solve(p, _guess(), ilqr.ILQRConfig(ts=0.1)),
    lambda p: ilqr.validate_problem(p, _guess()),
    lambda p: dj.design(p, ilqr.ILQRConfig(ts=0.1)),
    lambda p: ilqr.solve(p._replace(params=dj.with_wind(p.params, dj.constant_wind(1.0))), _guess(),
                         ilqr.ILQRConfig(ts=0.1)),
], ids=["solve", "validate_problem", "design", "solve in wind"])
def test_the_library_refuses_a_payload_above_the_hover_limit(call, no_work):
    heavy = _problem(params=dj.Params(m3=600.0))
    with pytest.raises(ValueError, match=r"payload m3 = 600.0 kg is infeasible: the thrust limit "
                                         r"thrust_max = 6500 N holds at most 526.5 kg in hover"):
        call(heavy)


def test_the_cli_refuses_a_payload_above_the_hover_limit_naming_the_flag(no_work, tmp_path, capsys):
    err = _refused(["solve", "--payload", "600"], tmp_path, capsys)
    assert "--payload 600: payload m3 = 600.0 kg is infeasible" in err and "526.5 kg" in err


# Traced inputs: what the shapes and static metadata decide is checked at trace time; what the values decide
# becomes NaN with a status (`defects.input_defects`; the solves themselves in tests/test_gradient.py).

def _whole_problem_gradient(config, solver=dj.design):
    """Trace (no compile) the gradient of a design w.r.t. the whole hover problem, every field traced."""
    return jax.eval_shape(jax.grad(lambda p: jnp.sum(solver(p, config).controls)), _HOVER)


def test_the_problem_ts_is_static_and_checked_under_grad_before_any_work(no_work):
    assert _HOVER.ts == 0.1 and all(leaf is not _HOVER.ts for leaf in jax.tree.leaves(_HOVER))
    message = (r"the problem was built for ts = 0.1 s but the config steps dt = 0.01 s: its horizon of 2 "
               r"steps would be 0.02 s instead of 0.2 s")
    with pytest.raises(ValueError, match=message):
        _whole_problem_gradient(ilqr.ILQRConfig(ts=0.01))
    with pytest.raises(ValueError, match=message):  # vmapped over a stack of problems too
        stacked = jax.tree.map(lambda *x: jnp.stack(x), _HOVER, _HOVER)
        jax.eval_shape(jax.vmap(lambda p: dj.design(p, ilqr.ILQRConfig(ts=0.01)).controls), stacked)
    with pytest.raises(ValueError, match=message):
        jax.eval_shape(lambda p: ilqr.solve(p, _guess(), ilqr.ILQRConfig(ts=0.01)).controls, _HOVER)


def test_the_problem_ts_survives_grad_and_refuses_to_be_traced():
    grads = jax.grad(lambda p: jnp.sum(p.reference) * p.ts)(_HOVER)
    assert grads.ts == 0.1 and float(grads.reference[0, 0]) == pytest.approx(0.1)
    with pytest.raises(TypeError, match=r"ILQRProblem.ts = .* must be a Python number or None: it is static"):
        jax.jit(lambda ts: _HOVER._replace(ts=ts))(0.1)


def test_a_partly_traced_problem_still_refuses_its_concrete_parts(no_work):
    bad = _problem(reference=_HOVER.reference.at[1, 0].set(jnp.nan))  # concrete, beside traced weights

    def value(weights):
        design = dj.design(bad._replace(weights=weights), ilqr.ILQRConfig(ts=0.1), initial=_guess())
        return jnp.sum(design.controls)

    with pytest.raises(ValueError, match=r"reference\[1, 0\] = nan is not finite"):
        jax.eval_shape(jax.grad(value), bad.weights)


def _weight(name, change):
    return _problem(weights=_HOVER.weights._replace(**{name: change(getattr(_HOVER.weights, name))}))


_TRACED_CASES = [
    ("NaN Q", _weight("Q", lambda w: w.at[3, 3].set(jnp.nan)), "invalid", r"weight Q\[3, 3\] = nan"),
    ("Q not PSD", _weight("Q", lambda w: w.at[0, 0].set(-5.0)), "invalid", r"weight Q must be positive semi"),
    ("R singular", _weight("R", lambda w: w.at[1, 1].set(0.0)), "invalid", r"R must be positive definite"),
    ("F asymmetric", _weight("F", lambda w: w.at[0, 1].set(1.0)), "invalid", r"weight F must be symmetric"),
    ("inf initial state", _problem(initial_state=_HOVER.initial_state.at[2].set(jnp.inf)), "invalid",
     r"initial_state\[2\] = inf is not finite"),
    ("NaN reference", _problem(reference=_HOVER.reference.at[1, 0].set(jnp.nan)), "invalid",
     r"reference\[1, 0\] = nan is not finite"),
    ("swapped limits", _problem(control_lower=_HOVER.control_upper, control_upper=_HOVER.control_lower),
     "invalid", r"swapped bounds"),
    ("NaN limit", _problem(control_upper=_HOVER.control_upper.at[1].set(jnp.nan)), "invalid", r"holds NaN"),
    ("payload above the hover limit", _problem(params=dj.Params(m3=600.0)), "infeasible",
     r"payload m3 = 600.0 kg is infeasible"),
]


@pytest.mark.parametrize("problem, defect, refusal", [c[1:] for c in _TRACED_CASES],
                         ids=[c[0] for c in _TRACED_CASES])
def test_every_value_rule_has_a_traced_twin(problem, defect, refusal, no_work):
    with pytest.raises(ValueError, match=refusal):  # concrete: refused
        ilqr.validate_problem(problem, _guess(), ilqr.ILQRConfig(ts=0.1))
    invalid, infeasible = jax.jit(defects.input_defects)(problem)  # traced: flagged (the design's status)
    assert (bool(invalid), bool(infeasible)) == (defect == "invalid", defect == "infeasible")
    assert not any(map(bool, jax.jit(defects.input_defects)(_HOVER)))


@pytest.mark.parametrize("problem, message", [
    (_TRACED_CASES[1][1], r"a weight \(Q, R, F\) is not finite, symmetric and positive semi-definite \(R: "
                          r"definite\): smallest eigenvalues -5.0"),
    (_TRACED_CASES[5][1], r"reference holds a value that is not finite"),
    (_TRACED_CASES[6][1], r"control_lower = \[6.5.* must be below control_upper = \[ 0\. .*\(NaN: use -inf"),
    (_TRACED_CASES[8][1], r"payload m3 = 600.0 kg is infeasible: the thrust limit holds at most 526.5"),
], ids=["Q not PSD", "NaN reference", "swapped limits", "payload"])
def test_checkify_names_the_traced_input(problem, message, no_work):
    error, _ = jax.jit(checkify.checkify(defects.input_defects, errors=checkify.user_checks))(problem)
    with pytest.raises(checkify.JaxRuntimeError, match=message):
        error.throw()


def test_the_kkt_tolerance_follows_the_dtype_and_the_status_says_when_it_is_missed():
    assert kkt.kkt_tolerance(jnp.float64) == kkt.KKT_TOLERANCE == 1e-6
    assert kkt.kkt_tolerance(jnp.float32) == kkt.KKT_TOLERANCE_FLOAT32 == 1e-1
    status = functools.partial(kkt.design_status, jnp.asarray([0, 0, 0, 1, 2]))
    converged, unverified = ilqr.SolverStatus.CONVERGED, ilqr.SolverStatus.UNVERIFIED
    # A float32 design at its round-off (8e-3 on the 1 s hover) is verified; in float64 it is not.
    assert status(jnp.asarray([8e-3, 0.5, jnp.nan, 1e-9, 1e-9], jnp.float32)).tolist() == [
        converged, unverified, unverified, ilqr.SolverStatus.ITERATION_LIMIT, ilqr.SolverStatus.DIVERGED]
    in_float64 = status(jnp.asarray([8e-3, 5e-7, 1e-12, 1e-9, 1e-9])).tolist()
    assert in_float64[:3] == [unverified, converged, converged]
    assert "no implicit gradient" in unverified.message


def test_the_weight_rules_follow_the_dtype():
    # A rank-3 PSD Q (eleven zero eigenvalues) passes in both dtypes; a negative eigenvalue of 1e-6 is
    # float32 round-off at this scale (tolerance 100 eps x 7, the largest entry) but refused in float64.
    factor = np.random.default_rng(0).standard_normal((14, 3))
    for dtype in (jnp.float32, jnp.float64):
        for shift, valid in ((0.0, True), (-1e-6, dtype == jnp.float32), (-1e-2, False)):
            Q = jnp.asarray(factor @ factor.T + shift * np.eye(14), dtype)
            weights = dj.paper_weights(dtype=dtype)._replace(Q=Q)
            assert bool(jax.jit(cost.weights_are_valid)(weights)) == valid, (dtype, shift)
            if valid:
                cost.validate_weights(weights)
            else:
                with pytest.raises(ValueError, match=r"weight Q must be positive semi-definite"):
                    cost.validate_weights(weights)
