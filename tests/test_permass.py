"""Per-mass sweep: continuation = cold solve, infeasible masses, verdict rules, resume, changed settings."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duhsls_jax import cli
from duhsls_jax.control import ilqr
from duhsls_jax.model.params import Params, max_payload
from duhsls_jax.model.simulation import simulate
from duhsls_jax.studies import montecarlo as mc

# 2 s at Ts = 0.05 s (40 steps); 540 kg is above the 526.5 kg hover limit. A tight stopping tolerance
# makes "the same optimum" sharp: at the default 1e-6 each solve stops within a few 1e-6 of J (measured
# 1e-6 and 2e-6 apart for 210 and 220 kg), at 1e-9 within 1e-9.
SMALL = dict(masses=(200.0, 210.0, 220.0, 540.0), runs_per_mass=2, duration=2.0, ts=0.05, chunk_size=4,
             marginal_window_s=0.5, mode="per-mass", tolerance=1e-9)
FIELDS = mc.RunMetrics._fields


@pytest.fixture(scope="module")
def config():
    return mc.SweepConfig(**SMALL)


@pytest.fixture(scope="module")
def designs(config):
    return mc.solve_designs(config)


@pytest.fixture(scope="module")
def sweep(config, tmp_path_factory):
    out = tmp_path_factory.mktemp("permass")
    return mc.run_sweep(config, out), out


def _chunks(out):
    loaded = [dict(np.load(f)) for f in sorted((out / "chunks").glob("chunk_*.npz"))]
    return {k: np.concatenate([c[k] for c in loaded]) for k in FIELDS}


def _strip(value):
    """The report without wall-clock seconds (keys ending in _s), which differ from run to run."""
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if not k.endswith("_s")}
    return value


def test_continuation_equals_cold_solve_in_fewer_iterations(config, designs):
    solved, records, _ = designs
    assert [r["payload_mass_kg"] for r in records] == [200.0, 210.0, 220.0, 540.0]
    assert [r["warm_started"] for r in records] == [False, True, True, False]
    np.testing.assert_array_equal(solved.masses, [200.0, 210.0, 220.0])
    states, masses = mc.initial_states(config)[2:6], mc.run_masses(config)[2:6]  # the 210 and 220 kg runs
    swapped = solved
    for i, mass in ((1, 210.0), (2, 220.0)):
        cold, cold_records, compile_s = mc.solve_designs(dataclasses.replace(config, masses=(mass,)))
        assert compile_s == 0.0  # same shapes and solver: the compiled solve is reused
        (cold_record,) = cold_records
        assert records[i]["status"] == cold_record["status"] == "converged"
        assert records[i]["cost"] == pytest.approx(cold_record["cost"], rel=1e-8)
        assert records[i]["iterations"] < cold_record["iterations"]
        swapped = swapped._replace(solutions=jax.tree.map(lambda a, b: a.at[i].set(b[0]), swapped.solutions,
                                                          cold.solutions))
    # The optimum is flat: costs 1e-9 apart leave the flown loads 0.2 mm and the largest angles
    # 0.003 deg apart (measured).
    warm_runs = mc.evaluate_runs(config, states, masses, design=solved)
    cold_runs = mc.evaluate_runs(config, states, masses, design=swapped)
    tolerances = dict(position_error_m=1e-3, theta1_error_deg=1e-2, max_angle_deg=1e-2, max_thrust_N=1.0)
    for key, atol in tolerances.items():
        np.testing.assert_allclose(warm_runs[key], cold_runs[key], rtol=0.0, atol=atol, err_msg=key)


def test_runs_fly_their_mass_design_like_a_python_loop(config, designs, sweep):
    solved, _, _ = designs
    runs = _chunks(sweep[1])
    states, masses = mc.initial_states(config), mc.run_masses(config)
    for i, design_mass in ((0, 200.0), (5, 220.0), (7, 220.0)):  # run 7: 540 kg, flown by the 220 kg design
        solution = jax.tree.map(lambda a: a[int(np.flatnonzero(solved.masses == design_mass)[0])],
                                solved.solutions)
        params = Params(m3=float(masses[i]))
        run = simulate(ilqr.ilqr_policy(solution), jnp.asarray(states[i]), params, steps=config.steps,
                       dt=config.ts)
        s = np.asarray(run.states)
        assert runs["position_error_m"][i] == pytest.approx(math.hypot(s[-1, 0] - 15.0, s[-1, 1] - 5.0),
                                                            rel=1e-10)
        assert runs["theta1_error_deg"][i] == pytest.approx(math.degrees(abs(s[-1, 3])), rel=1e-10)
    np.testing.assert_array_equal(mc.design_index(solved.masses, 540.0), 2)
    np.testing.assert_array_equal(mc.design_index(solved.masses, 210.0), 1)


def test_infeasible_mass_is_not_solved_and_reported(config, designs, sweep):
    solved, records, _ = designs
    heavy = records[-1]
    assert float(max_payload(config.params)) < 540.0
    assert heavy["status"] == "infeasible" and heavy["status_code"] == ilqr.SolverStatus.INFEASIBLE == 4
    assert "526.5 kg" in heavy["reason"] and heavy["design_mass_kg"] == 220.0
    assert (heavy["iterations"], heavy["cost"], heavy["solve_s"]) == (0, None, 0.0)  # no solve
    assert 540.0 not in np.asarray(solved.masses)
    assert mc.infeasibility(Params(m3=526.0)) is None
    with pytest.raises(ValueError, match="no design to fly"):
        mc.solve_designs(dataclasses.replace(config, masses=(540.0,)))
    report, out = sweep
    row = report["masses"]["540"]
    assert row["design"]["status"] == "infeasible" and row["design"]["reason"] == heavy["reason"]
    assert row["design_mass_kg"] == 220.0 and row["counts"]["diverged"] == 0
    for key in ("position_error_m", "theta1_error_deg"):
        assert all(v is not None for v in row[key].values())
    assert None not in row["max_thrust_N"].values()
    assert report["design"]["statuses"] == {"converged": 3, "infeasible": 1}
    assert report["design"]["infeasible_masses_kg"] == [540.0] and report["design"]["warm_started"] == 2
    assert "540 kg: infeasible" in (out / "table6.md").read_text()
    rows = [line.split(",") for line in (out / "montecarlo_runs.csv").read_text().splitlines()]
    column = rows[0].index("design_mass_kg")
    assert [r[column] for r in rows[1:] if r[1] == "540"] == ["220", "220"]
    assert not any("nan" in line for line in (out / "montecarlo_runs.csv").read_text().splitlines())


def _made_runs(error, theta1, angle, saturation, diverged=False):
    return dict(position_error_m=np.array(error, float), theta1_error_deg=np.array(theta1, float),
                max_angle_deg=np.array(angle, float), saturation_fraction=np.array(saturation, float),
                diverged=np.array(diverged, bool), max_thrust_N=np.full((len(error), 2), 5000.0),
                converged=np.ones(len(error), bool), saturated=np.zeros(len(error), bool))


def test_verdict_rules_on_made_runs(config):
    cases = {  # name: (e_p m, theta1 deg, largest angle deg, saturation share, diverged)
        "settled": (0.1, 0.5, 20.0, 0.0, False), "position_offset": (0.6, 0.5, 20.0, 0.0, False),
        "angle_offset": (0.1, 2.5, 20.0, 0.0, False), "saturated": (0.1, 0.5, 20.0, 0.2, False),
        "swung": (0.6, 0.5, 70.0, 0.0, False), "tumbled": (0.1, 0.5, 95.0, 0.0, False),
        "lost": (25.0, 0.5, 20.0, 0.0, False), "diverged": (math.nan, math.nan, math.nan, 0.0, True),
    }
    runs = _made_runs(*zip(*cases.values()))
    names = [mc.RULES[r][0] for r in mc.verdict_rules(config, runs)]
    assert names == list(cases)
    assert [mc.VERDICTS[v] for v in mc.classify_runs(config, runs)] == [
        "stable", "offset", "offset", "marginally stable", "marginally stable", "unstable", "unstable",
        "unstable"]
    assert mc.VERDICTS == ("stable", "offset", "marginally stable", "unstable")
    # A mass's verdict is its worst run's, and the report names the rule that gave it.
    one = dataclasses.replace(config, masses=(300.0,), runs_per_mass=2)
    two = _made_runs([0.1, 0.7], [0.5, 0.5], [20.0, 20.0], [0.0, 0.0], [False, False])
    row = mc.summarise(one, two)["300"]
    assert (row["status"], row["verdict_rule"]) == ("offset", "position_offset")
    assert row["rules"] == {"position_offset": 1, "settled": 1} and row["counts"]["offset"] == 1
    # The thresholds re-classify stored metrics: they stay out of the settings hash.
    loose = dataclasses.replace(one, settled_position_error_m=1.0, settled_angle_error_deg=5.0)
    assert mc.settings_hash(loose, np.float64) == mc.settings_hash(one, np.float64)
    assert mc.summarise(loose, two)["300"]["status"] == "stable"
    with pytest.raises(ValueError, match="settled_position_error_m"):
        dataclasses.replace(one, settled_position_error_m=0.0)


class _Interrupt(Exception):
    pass


def _interrupt_after_first(chunk):
    raise _Interrupt(chunk)


def test_interrupt_and_resume_give_the_same_report(config, sweep, tmp_path):
    report, _ = sweep
    with pytest.raises(_Interrupt):
        mc.run_sweep(config, tmp_path, after_chunk=_interrupt_after_first)
    assert [f.name for f in (tmp_path / "chunks").iterdir()] == ["chunk_0000.npz"]
    assert (tmp_path / "designs.npz").exists() and not (tmp_path / "montecarlo.json").exists()
    resumed = mc.run_sweep(config, tmp_path)
    assert resumed["timing_s"]["design"] == resumed["timing_s"]["design_compile"] == 0.0  # from designs.npz
    assert _strip(resumed) == _strip(report)
    assert json.loads((tmp_path / "montecarlo.json").read_text()) == resumed


def test_changed_setting_is_recomputed_not_mixed(config, sweep, tmp_path):
    _, out = sweep
    for name in ("chunks", "designs.npz"):  # start from the finished sweep's files
        source = out / name
        if source.is_dir():
            (tmp_path / name).mkdir()
            for f in source.iterdir():
                (tmp_path / name / f.name).write_bytes(f.read_bytes())
        else:
            (tmp_path / name).write_bytes(source.read_bytes())
    other = dataclasses.replace(config, seed=1)
    assert mc.settings_hash(other, np.float64) != mc.settings_hash(config, np.float64)
    rerun = mc.run_sweep(other, tmp_path)
    assert rerun["timing_s"]["simulate"] > 0.0 and rerun["timing_s"]["design"] > 0.0
    fresh = mc.run_sweep(other, tmp_path / "fresh")
    assert _strip(rerun) == _strip(fresh)
    assert not np.array_equal(_chunks(tmp_path)["position_error_m"], _chunks(out)["position_error_m"])
    for f in (tmp_path / "chunks").glob("*.npz"):
        assert str(np.load(f)["settings_hash"]) == rerun["settings"]["settings_hash"]


def test_cli_offers_the_mode():
    assert "per-mass" in mc.MODES
    args = cli.build_parser().parse_args(["montecarlo", "--mode", "per-mass", "--out", "unused"])
    assert args.mode == "per-mass"
