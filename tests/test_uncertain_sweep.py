"""The Monte Carlo on sampled plants: per-run draws, controllers on the same draws, tension, statistics."""

import dataclasses
import json
import math
import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import duhsls_jax as dj
from duhsls_jax import cli
from duhsls_jax.control import ilqr
from duhsls_jax.control.lqr import design_lqr, lqr_policy
from duhsls_jax.control.lyapunov import LMCGains, lmc_policy
from duhsls_jax.model import uncertainty as U
from duhsls_jax.model.simulation import simulate
from duhsls_jax.model.tension import tension_history
from duhsls_jax.studies import metrics
from duhsls_jax.studies import montecarlo as mc
from duhsls_jax.studies.montecarlo import report as sweep_report
from duhsls_jax.studies.montecarlo import tables

# 1 s at Ts = 0.1 s (10 steps), one mass, 4 runs, every controller, the documented robustness model.
TINY = dict(masses=(300.0,), runs_per_mass=4, duration=1.0, ts=0.1, design_init="hover", chunk_size=4,
            marginal_window_s=0.5, tolerance=1e-9)
CONTROLLERS = ("ilqr", "lqr", "lmc")


@pytest.fixture(scope="module")
def uncertain():
    return mc.SweepConfig(**TINY, uncertainty=U.load_uncertainty("standard"), controllers=CONTROLLERS)


@pytest.fixture(scope="module")
def sweep(uncertain, tmp_path_factory):
    out = tmp_path_factory.mktemp("uncertain")
    return mc.run_sweep(uncertain, out), out


def _chunk_rows(out):
    loaded = [dict(np.load(f)) for f in sorted((out / "chunks").glob("chunk_*.npz"))]
    keys = mc.RunMetrics._fields + ("run_index", "controller")
    return {k: np.concatenate([c[k] for c in loaded]) for k in keys}


def _policies(config, design, x0):
    """Each controller's law, built as a user would (and as `duhsls reproduce` builds the LQR and LMC)."""
    nominal = config.params.replace(m3=config.nominal_mass)
    problem = mc.config.run_problem(config, nominal)
    solver = config.solver()
    lqr = design_lqr(solver.step, problem.reference, problem.control_ref, problem.weights, nominal,
                     dj.hover_state(), dj.hover_control(nominal))
    return {"ilqr": ilqr.ilqr_policy(design), "lqr": lqr_policy(lqr),
            "lmc": lmc_policy(LMCGains(), problem.reference, nominal)}


def test_sampled_sweep_equals_a_python_loop_of_sampled_flights(uncertain, sweep):
    # Every row against `simulate` on `sample_plant(run_key(seed, mass, run))`, flown by each controller.
    _, out = sweep
    rows = _chunk_rows(out)
    np.testing.assert_array_equal(rows["run_index"], np.repeat(np.arange(4), 3))
    np.testing.assert_array_equal(rows["controller"], np.tile(CONTROLLERS, 4))
    design = mc.design_nominal(uncertain)
    states0 = mc.initial_states(uncertain)
    for run in range(4):
        draw = U.sample_plant(uncertain.uncertainty, U.run_key(uncertain.seed, 300.0, run),
                              uncertain.params.replace(m3=300.0), steps=uncertain.steps, dt=uncertain.ts)
        for c, (name, policy) in enumerate(_policies(uncertain, design, states0[run]).items()):
            flight = simulate(policy, jnp.asarray(states0[run]), draw.params, steps=uncertain.steps,
                              dt=uncertain.ts, wind=draw.wind, noise=draw.noise, thrust_lag=draw.thrust_lag)
            row = 3 * run + c
            s = np.asarray(flight.states)
            assert rows["position_error_m"][row] == pytest.approx(math.hypot(s[-1, 0] - 15.0, s[-1, 1] - 5.0),
                                                                  rel=1e-9), name
            tension = tension_history(flight.states, flight.controls, draw.params, draw.wind, uncertain.ts)
            assert rows["min_tension_N"][row] == pytest.approx(float(jnp.min(tension)), rel=1e-9), name
            np.testing.assert_allclose(rows["plant"][row],
                                       [float(getattr(draw.params, p)) for p in U.PHYSICAL_PARAMETERS],
                                       rtol=1e-12)
            times = uncertain.ts * np.arange(uncertain.steps)
            assert rows["mean_wind_m_s"][row] == pytest.approx(float(np.mean(draw.wind(times))), rel=1e-9)
    # Common random numbers: the three controllers of a run fly one plant; the runs' plants differ.
    plants = rows["plant"].reshape(4, 3, -1)
    assert np.all(plants == plants[:, :1]) and np.ptp(plants[:, 0, 0]) > 1.0


@pytest.mark.extended  # the sampler's own chunking test (tests/test_uncertainty.py) runs by default
def test_draws_do_not_depend_on_the_chunking(uncertain, sweep, tmp_path):
    _, out = sweep
    rechunked = mc.run_sweep(dataclasses.replace(uncertain, chunk_size=3), tmp_path)
    assert rechunked["masses"]["300"]["runs"] == 4
    one, other = _chunk_rows(out), _chunk_rows(tmp_path)
    np.testing.assert_array_equal(one["plant"], other["plant"])  # the draws, bit for bit
    for key in mc.RunMetrics._fields:  # the flights, to rounding (a batch of 3 vectorises unlike one of 4)
        np.testing.assert_allclose(np.asarray(one[key], float), np.asarray(other[key], float), rtol=1e-12,
                                   atol=1e-12, err_msg=key)


def test_report_per_controller_with_bounds_and_paired_differences(uncertain, sweep):
    report, out = sweep
    assert set(report["controllers"]) == set(CONTROLLERS)
    assert report["masses"] == report["controllers"]["ilqr"]
    assert report["settings"]["uncertainty"] == U.uncertainty_to_dict(uncertain.uncertainty)
    assert report["settings"]["controllers"] == list(CONTROLLERS)
    rows = _chunk_rows(out)
    e_p = rows["position_error_m"].reshape(4, 3)
    for c, name in enumerate(CONTROLLERS):
        record = report["controllers"][name]["300"]
        stats = record["position_error_m"]
        assert stats["mean"] == pytest.approx(e_p[:, c].mean(), rel=1e-12)
        assert stats["q50"] == pytest.approx(np.median(e_p[:, c]), rel=1e-12)
        assert stats["min"] <= stats["q05"] <= stats["q50"] <= stats["q95"] <= stats["max"]
        tensions = rows["min_tension_N"].reshape(4, 3)[:, c]
        assert record["min_tension_N"]["min"] == pytest.approx(tensions.min(), rel=1e-12)
        failures = record["failures"]
        assert failures["not_stable"]["count"] == 4 - record["counts"]["stable"]
        for verdict in ("offset", "marginal", "unstable", "invalid"):
            count = failures[verdict]["count"]
            assert count == record["counts"][verdict]
            assert failures[verdict]["upper_bound_95"] == metrics.failure_upper_bound(count, 4)
    assert set(report["paired"]) == {"ilqr - lqr", "ilqr - lmc", "lqr - lmc"}
    paired = report["paired"]["ilqr - lmc"]["300"]["position_error_m"]
    difference = e_p[:, 0] - e_p[:, 2]
    assert paired["mean"] == pytest.approx(difference.mean(), rel=1e-12)
    half = 1.96 * difference.std() / 2.0
    assert paired["ci95_high"] - paired["mean"] == pytest.approx(half, rel=1e-9)
    csv = (out / "montecarlo_runs.csv").read_text().splitlines()
    assert len(csv) == 1 + 12 and [line.split(",")[3] for line in csv[1:4]] == list(CONTROLLERS)
    table = (out / "table6.md").read_text()
    assert "| 300 | lmc |" in table and "| 300 | ilqr - lqr |" in table


def test_no_uncertainty_is_the_exact_model_bit_for_bit(tmp_path):
    # The none model draws nothing (each run flies its exact plant, today's program); a zero spread goes
    # through the sampler and must fly the very same plants.
    exact = mc.SweepConfig(**TINY)
    none = mc.SweepConfig(**TINY, uncertainty=U.load_uncertainty("none"))
    zero = mc.SweepConfig(**TINY, uncertainty=U.parameter_spread(0.0))
    assert mc.settings_hash(none, np.float64) == mc.settings_hash(exact, np.float64)
    assert mc.settings_hash(zero, np.float64) != mc.settings_hash(exact, np.float64)
    design = mc.design_nominal(exact)
    states, masses = mc.initial_states(exact), mc.run_masses(exact)
    runs = {name: mc.evaluate_runs(config, states, masses, design=design)
            for name, config in (("exact", exact), ("none", none), ("zero", zero))}
    for key in mc.RunMetrics._fields:
        np.testing.assert_array_equal(runs["none"][key], runs["exact"][key], err_msg=key)
        np.testing.assert_array_equal(runs["zero"][key], runs["exact"][key], err_msg=key)
    flown = simulate(ilqr.ilqr_policy(design), jnp.asarray(states[1]), exact.params, steps=exact.steps,
                     dt=exact.ts)
    s = np.asarray(flown.states)
    assert runs["exact"]["position_error_m"][1] == math.hypot(s[-1, 0] - 15.0, s[-1, 1] - 5.0)
    tension = tension_history(flown.states, flown.controls, exact.params)
    assert runs["exact"]["min_tension_N"][1] == pytest.approx(float(jnp.min(tension)), rel=1e-12)


def test_a_cable_that_would_push_makes_the_run_model_invalid(params):
    # No thrust, thrown upwards in still air with drag: the helicopters decelerate faster than the load, so
    # the rigid cables would have to push (tests/test_tension.py).
    thrown = dj.hover_state().at[8].set(20.0)
    zero_thrust = dj.simulation.zero_order_hold_policy(jnp.zeros((5, 4)))
    still_air = dj.constant_wind(0.0)
    flight = simulate(zero_thrust, thrown, params, steps=5, dt=0.02, wind=still_air, tensions=True)
    command = jnp.asarray([15.0, 5.0])
    solution = mc.design_nominal(mc.SweepConfig(**TINY))
    run = tables.FlownRun(flight.states, flight.controls, params, command, jnp.asarray(2), solution,
                          still_air, 0.02, flight.tensions)
    values = {k: np.asarray(v)[None] for k, v in tables.run_metrics(run)._asdict().items()}
    assert values["min_tension_N"][0] < -10.0
    config = mc.SweepConfig(**TINY | dict(runs_per_mass=1))
    assert mc.RULES[sweep_report.verdict_rules(config, values)[0]].name == "slack"
    assert sweep_report.classify_runs(config, values)[0] == tables.INVALID
    record = mc.summarise(config, values)["300"]
    assert record["status"] == "model invalid" and record["counts"]["invalid"] == 1
    lenient = dataclasses.replace(config, verdict=mc.VerdictThresholds(slack_tension_N=-1e6))
    assert mc.RULES[sweep_report.verdict_rules(lenient, values)[0]].name != "slack"
    assert "below -1e+06 N" in sweep_report.rule_descriptions(lenient)["slack"]


def test_failure_bounds_are_clopper_pearson():
    config = mc.SweepConfig(masses=(300.0,), runs_per_mass=20)
    n = 20
    runs = dict(position_error_m=np.full(n, 0.01), theta1_error_deg=np.full(n, 1e-4),
                max_thrust_N=np.full((n, 2), 5000.0), max_angle_deg=np.full(n, 10.0),
                saturation_fraction=np.zeros(n), saturated=np.zeros(n, bool), diverged=np.zeros(n, bool),
                converged=np.ones(n, bool), min_tension_N=np.full(n, 1400.0),
                replan_fallbacks=np.zeros(n, int))
    failures = mc.summarise(config, runs)["300"]["failures"]
    assert failures["not_stable"] == {"count": 0, "upper_bound_95": pytest.approx(0.139, abs=5e-4)}
    assert metrics.failure_upper_bound(0, 700) == pytest.approx(0.0043, abs=5e-5)


def test_uncertainty_files_presets_and_settings(tmp_path):
    standard = U.load_uncertainty("standard")
    assert set(standard.parameters) == set(U.PHYSICAL_PARAMETERS)
    assert standard.parameters["m1"].relative == 0.05 and standard.thrust_lag == 0.05
    assert U.load_uncertainty("none") == U.PlantUncertainty()
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"parameters": {"m3": {"relative": 0.1, "distribution": "normal"}},
                                "sensor_noise": {"theta1": 0.001}, "delay": 1}))
    mine = U.load_uncertainty(path)
    assert mine.parameters["m3"] == U.Spread(0.1, 0.0, "normal") and mine.delay == 1
    assert mine.sensor_noise[3] == 0.001 and sum(mine.sensor_noise) == 0.001
    assert U.uncertainty_from_dict(U.uncertainty_to_dict(standard)) == standard
    config = mc.SweepConfig(uncertainty=mine)
    assert config.to_dict()["uncertainty"] == U.uncertainty_to_dict(mine)
    assert json.loads(json.dumps(config.hashed_settings())) == config.hashed_settings()
    assert mc.settings_hash(config, np.float64) != mc.settings_hash(mc.SweepConfig(), np.float64)
    assert mc.settings_hash(dataclasses.replace(config, controllers=("ilqr", "lqr")), np.float64) != \
        mc.settings_hash(config, np.float64)


BAD_FILES = [
    ({"parameters": {"m1": {"relative": -0.1}}}, r"mine.json: parameters.m1.relative = -0.1 must be finite"),
    ({"parameters": {"m1": {"relative": math.inf}}}, r"parameters.m1.relative = inf must be finite"),
    ({"mean_wind": {"absolute": "2"}}, r"mean_wind.absolute = '2' must be a number"),
    ({"parameters": {"mass": {"relative": 0.1}}}, r"parameters: unknown key\(s\) \['mass'\]"),
    ({"wind": {}}, r"the model: unknown key\(s\) \['wind'\]"),
    ({"parameters": {"m1": {"relative": 0.1, "spread": 1}}}, r"parameters.m1: unknown key\(s\) \['spread'\]"),
    ({"parameters": {"m1": {"distribution": "cauchy"}}}, r"parameters.m1.distribution = 'cauchy' is unknown"),
    ({"turbulence": {"length_scale": 0}}, r"turbulence.length_scale = 0.0 must be > 0"),
    ({"sensor_noise": [0.1, 0.2]}, r"sensor_noise must be a list of 14"),
    ({"delay": 2}, r"delay = 2 must be 0 or 1"),
]


@pytest.mark.parametrize("content, match", BAD_FILES)
def test_a_malformed_uncertainty_file_is_refused_naming_the_file_and_field(content, match, tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=match):
        U.load_uncertainty(path)


def test_unknown_presets_files_and_controllers_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"uncertainty 'robustest' is neither a preset \(none, standard\)"):
        U.load_uncertainty("robustest")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match=r"broken.json: not a readable JSON file"):
        U.load_uncertainty(tmp_path / "broken.json")
    with pytest.raises(ValueError, match=r"\['pid'\] unknown"):
        mc.SweepConfig(controllers=("ilqr", "pid"))
    with pytest.raises(ValueError, match=r"\['lqr'\] given more than once"):
        mc.SweepConfig(controllers=("lqr", "ilqr", "lqr"))
    with pytest.raises(ValueError, match=r"use one or more of"):
        mc.SweepConfig(controllers=())


def test_cli_flies_the_controllers_on_spread_plants(tmp_path, capsys):
    argv = ["montecarlo", "--masses", "300", "--runs-per-mass", "2", "--duration", "1", "--ts", "0.1",
            "--design-init", "hover", "--chunk-size", "2", "--tolerance", "1e-9", "--param-spread", "0.02",
            "--controllers", "ilqr,lqr,lmc", "--out", str(tmp_path)]
    args = cli.build_parser().parse_args(argv)
    assert args.controllers == CONTROLLERS and args.param_spread == 0.02 and args.uncertainty is None
    assert cli.main(argv) == 0
    report = json.loads((tmp_path / "montecarlo.json").read_text())
    assert report["settings"]["uncertainty"]["parameters"]["l1"] == {"relative": 0.02, "absolute": 0.0,
                                                                     "distribution": "uniform"}
    assert set(report["controllers"]) == set(CONTROLLERS)
    printed = capsys.readouterr().out
    assert "| 300 | lqr |" in printed and "| 300 | ilqr - lmc |" in printed


def test_a_new_spread_runs_the_compiled_batch_again():
    # The spreads are traced: another level reuses the program; another distribution is another program.
    from duhsls_jax.studies.montecarlo import batch

    config = mc.SweepConfig(**TINY, uncertainty=U.parameter_spread(0.01))
    design = mc.design_nominal(config)
    states, masses = mc.initial_states(config), mc.run_masses(config)
    small = mc.evaluate_runs(config, states, masses, design=design)
    programs = len(batch.COMPILED_BATCHES)
    wider = dataclasses.replace(config, uncertainty=U.parameter_spread(0.05))
    large = mc.evaluate_runs(wider, states, masses, design=design)
    assert len(batch.COMPILED_BATCHES) == programs
    np.testing.assert_allclose((large["plant"] - 400.0)[:, 0], 5.0 * (small["plant"] - 400.0)[:, 0],
                               rtol=1e-9)
    normal = U.PlantUncertainty(parameters={name: U.Spread(0.01, distribution="normal")
                                            for name in U.PHYSICAL_PARAMETERS})
    mc.evaluate_runs(dataclasses.replace(config, uncertainty=normal), states, masses, design=design)
    assert len(batch.COMPILED_BATCHES) == programs + 1


def test_a_sweep_on_sampled_plants_flies_the_exact_sweeps_design(uncertain, sweep, tmp_path):
    # The design hash leaves out the plants, the runs and the controllers, and keeps what shapes a design.
    from duhsls_jax.studies.montecarlo.run import design_hash

    exact = mc.SweepConfig(**TINY)
    assert design_hash(uncertain, np.float64) == design_hash(dataclasses.replace(exact, runs_per_mass=9),
                                                             np.float64)
    for changed in (dict(tolerance=1e-8), dict(nominal_mass=310.0), dict(mode="per-mass")):
        other = dataclasses.replace(exact, **changed)
        assert design_hash(other, np.float64) != design_hash(exact, np.float64), changed
    _, source = sweep  # its design.npz: the sampled sweep's own, solved
    report = mc.run_sweep(dataclasses.replace(uncertain, seed=1), tmp_path, design_source=source)
    assert report["timing_s"]["design"] == 0.0
    mine, theirs = np.load(tmp_path / "design.npz"), np.load(source / "design.npz")
    for name in ilqr.ILQRSolution._fields + ("design_hash",):
        np.testing.assert_array_equal(mine[name], theirs[name], err_msg=name)
    assert str(mine["settings_hash"]) != str(theirs["settings_hash"])  # copied under this sweep's own hash


@pytest.mark.extended
def test_the_draws_are_the_same_on_one_and_two_devices(tmp_path):
    # A fresh process with 2 CPU devices flies 3 sampled runs (padded to 4 on two devices) on one device
    # and on two: the draws bit for bit, the flights to rounding. Euler steps: cheaper to compile.
    config = TINY | dict(runs_per_mass=3, chunk_size=3, integrator="euler")
    script = textwrap.dedent(f"""
        import jax
        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_num_cpu_devices", 2)
        import numpy as np
        from duhsls_jax.model import uncertainty as U
        from duhsls_jax.studies import montecarlo as mc
        config = mc.SweepConfig(**{config!r}, uncertainty=U.load_uncertainty("standard"))
        design = mc.design_nominal(config)
        states, masses = mc.initial_states(config), mc.run_masses(config)
        runs = [mc.evaluate_runs(config, states, masses, design=design, devices=jax.devices()[:n])
                for n in (1, 2)]
        np.savez({str(tmp_path / "runs.npz")!r}, **{{f"{{n}}_{{k}}": v for n, r in zip((1, 2), runs)
                                                    for k, v in r.items()}})
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    runs = np.load(tmp_path / "runs.npz")
    for key in ("plant", "mean_wind_m_s"):
        np.testing.assert_array_equal(runs[f"1_{key}"], runs[f"2_{key}"], err_msg=key)
    for key in mc.RunMetrics._fields:
        np.testing.assert_allclose(np.asarray(runs[f"1_{key}"], float), np.asarray(runs[f"2_{key}"], float),
                                   rtol=1e-12, atol=1e-12, err_msg=key)
