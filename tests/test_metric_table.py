"""The Monte Carlo metric and rule tables: the outputs they derive, the settings hash, the study configs.

The files in tests/data/montecarlo_report/ were written by the report before
its columns, keys and rules came from `tables.METRICS` and `tables.RULES`,
from the made runs below: the derived report must write the same.
"""

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DATA

from duhsls_jax.control import ilqr
from duhsls_jax.model.params import Params
from duhsls_jax.model.uncertainty import PHYSICAL_PARAMETERS
from duhsls_jax.studies import metrics, scenarios, tuning
from duhsls_jax.studies import montecarlo as mc
from duhsls_jax.studies.files import strict_json
from duhsls_jax.studies.montecarlo import report as sweep_report
from duhsls_jax.studies.montecarlo import tables
from duhsls_jax.studies.reproduce.run import ReproduceConfig
from duhsls_jax.validation import horizon_steps

GOLDEN = DATA / "montecarlo_report"
MADE_MASSES = (200.0, 300.0, 500.0, 510.0, 530.0)
MADE = mc.SweepConfig(masses=MADE_MASSES, runs_per_mass=4, duration=2.0, ts=0.05, mode="per-mass",
                      verdict=mc.VerdictThresholds(marginal_position_error_m=5.0))


def _made_runs():
    """20 made runs (5 masses x 4): every verdict rule, a diverged run, an infeasible mass's runs."""
    n = 4 * len(MADE_MASSES)
    k = np.arange(n, dtype=float)
    runs = dict(
        position_error_m=0.031 + 0.0007 * k, theta1_error_deg=5.2e-4 + 1.5e-5 * k,
        max_thrust_N=np.stack([5000.0 + 3.5 * k, 5010.0 + 2.25 * k], axis=1),
        max_angle_deg=10.0 + 0.5 * k, saturation_fraction=np.zeros(n), saturated=k % 3 == 0,
        diverged=np.zeros(n, bool), converged=k % 5 != 4, solver_status=np.where(k % 5 == 4, 1, 0),
        solver_iterations=(10 + 3 * k).astype(int), min_tension_N=1400.0 + 10.0 * k,
        plant=np.tile([getattr(Params(), name) for name in PHYSICAL_PARAMETERS], (n, 1)),
        mean_wind_m_s=np.zeros(n), replan_fallbacks=(k == 3).astype(int))
    cases = {  # run: {metric: value} hitting one rule each (marginal_position_error_m 5 m)
        5: dict(position_error_m=np.nan, theta1_error_deg=np.nan, max_angle_deg=np.nan, diverged=True,
                max_thrust_N=(np.nan, np.nan), converged=False, solver_status=2),
        9: dict(max_angle_deg=95.0), 10: dict(position_error_m=25.0), 11: dict(saturation_fraction=0.25),
        13: dict(max_angle_deg=70.0), 14: dict(position_error_m=7.5), 15: dict(position_error_m=0.8),
        17: dict(theta1_error_deg=2.5), 18: dict(position_error_m=np.inf), 6: dict(min_tension_N=-25.0),
    }
    for run, values in cases.items():
        for key, value in values.items():
            runs[key][run] = value
    return runs


def _made_states(n):
    return 0.001 * np.arange(14 * n, dtype=float).reshape(n, 14) - 0.05


def _made_report(config, runs):
    """montecarlo.json's content as `run_sweep` builds it, less what needs a sweep (timing, devices)."""
    per_mass = mc.summarise(config, runs)
    for key, row in per_mass.items():
        row["design_mass_kg"] = 510.0 if key == "530" else float(key)
        if key == "530":
            row["design"] = {"status": "infeasible", "reason": "payload 530 kg is above the hover limit"}
    return strict_json({"settings": config.to_dict(), "verdict_rules": sweep_report.rule_descriptions(config),
                        "masses": per_mass})


def test_report_files_equal_the_golden_ones():
    runs = _made_runs()
    report = _made_report(MADE, runs)
    assert report == json.loads((GOLDEN / "montecarlo.json").read_text())
    csv = sweep_report.runs_csv(MADE, runs, _made_states(MADE.num_runs), mc.run_masses(MADE), report)
    assert csv == (GOLDEN / "montecarlo_runs.csv").read_text()
    assert mc.table6_markdown(report) + "\n" == (GOLDEN / "table6.md").read_text()
    # The made runs reach every rule.
    assert {rule for row in report["masses"].values() for rule in row["rules"]} == {r.name for r in mc.RULES}


def test_derived_columns_keys_and_rules_are_the_documented_ones():
    assert sweep_report.csv_columns(2) == (
        "run_index", "payload_mass_kg", "run", "controller", "position_error_m", "theta1_error_deg",
        "max_P1_N", "max_P2_N", "max_angle_deg", "saturation_fraction", "saturated", "diverged", "converged",
        "solver_status", "solver_iterations", "min_tension_N",
        *(f"plant_{name}" for name in PHYSICAL_PARAMETERS), "mean_wind_m_s", "replan_fallbacks",
        "design_mass_kg", "verdict",
        "verdict_rule", "initial_0", "initial_1")
    assert mc.RunMetrics._fields == tuple(metric.name for metric in mc.METRICS)
    assert [(rule.name, mc.VERDICTS[rule.verdict]) for rule in mc.RULES] == [
        ("slack", "model invalid"), ("diverged", "unstable"), ("tumbled", "unstable"), ("lost", "unstable"),
        ("saturated", "marginally stable"), ("swung", "marginally stable"), ("far", "marginally stable"),
        ("position_offset", "offset"), ("angle_offset", "offset"), ("settled", "stable")]
    assert sweep_report.rule_descriptions(mc.SweepConfig())["saturated"] == (
        "marginally stable: a thrust at P_max for more than 5 % of the last 10 s")


def test_a_metric_added_by_one_entry_reaches_the_csv_the_json_and_table6(monkeypatch):
    runs = _made_runs()
    runs["payload_swing_deg"] = 0.25 * np.arange(MADE.num_runs, dtype=float)
    swing = mc.Metric("payload_swing_deg", "deg", "largest |eta1| over the run",
                      lambda run: jnp.degrees(jnp.max(jnp.abs(run.states[:, 5]))), csv=("payload_swing_deg",),
                      csv_format=lambda value: repr(float(value)),
                      per_mass=lambda values: metrics.summary_statistics(values)._asdict(),
                      table6=tables.Table6Columns(("swing ours (deg)", "CI ours", "swing paper", "CI paper"),
                                                  1.0, ".2f", {}))
    monkeypatch.setattr(sweep_report, "METRICS", mc.METRICS + (swing,))
    report = _made_report(MADE, runs)
    assert report["masses"]["300"]["payload_swing_deg"]["mean"] == 0.25 * 5.5
    csv = sweep_report.runs_csv(MADE, runs, _made_states(MADE.num_runs), mc.run_masses(MADE), report)
    header, first = csv.splitlines()[:2]
    column = header.split(",").index("mean_wind_m_s") + 2  # after the last metric, replan_fallbacks
    assert header.split(",")[column] == "payload_swing_deg" and first.split(",")[column] == "0.0"
    table = mc.table6_markdown(report)
    assert "| swing ours (deg) | CI ours | swing paper | CI paper | status ours |" in table
    assert "| 1.38 ± 0.28 | [1.1, 1.65] | n/a | n/a | model invalid | stable |" in table


# Settings hashes of these sweeps, computed before the thresholds moved into `VerdictThresholds`: a
# folder written then still resumes.
_BASE = dict(masses=(250.0, 300.0, 530.0), runs_per_mass=2, duration=2.0, ts=0.05, chunk_size=4,
             marginal_window_s=0.5, tolerance=1e-9, design_init="hover")
PINNED_HASHES = [
    (mc.SweepConfig(**_BASE), np.float64, "8bd203669e9c97ff"),
    (mc.SweepConfig(**_BASE, mode="per-mass"), np.float64, "58c89e78ebe96b30"),
    (mc.SweepConfig(**_BASE, mode="redesign"), np.float64, "8fe12b9cf647482e"),
    (mc.SweepConfig(), np.float64, "db797d1276de9b63"),
    (mc.SweepConfig(), np.float32, "245003114b4ccb4d"),
    (mc.SweepConfig(verdict=mc.VerdictThresholds(settled_angle_error_deg=3.0), marginal_window_s=5.0),
     np.float64, "aeb6c69b134c0599"),
    (mc.SweepConfig(gauss_newton=True, masses=(300.0,), runs_per_mass=1), np.float64, "79e475dda237fe68"),
]


@pytest.mark.parametrize("config, dtype, digest", PINNED_HASHES)
def test_settings_hash_is_pinned(config, dtype, digest, monkeypatch):
    monkeypatch.setattr("duhsls_jax.__version__", "0.2.0")  # the hash includes the package version
    assert mc.settings_hash(config, dtype) == digest


def test_thresholds_leave_the_hash_by_structure_and_are_written_flat():
    config = mc.SweepConfig()
    assert "verdict" not in config.hashed_settings()
    assert config.to_dict() == config.hashed_settings() | dataclasses.asdict(config.verdict)
    assert config.to_dict()["settled_angle_error_deg"] == 2.0 and "verdict" not in config.to_dict()
    with pytest.raises(ValueError, match=r"marginal_saturation_fraction = -0.1 must be >= 0"):
        mc.VerdictThresholds(marginal_saturation_fraction=-0.1)


def test_one_horizon_check_for_every_study():
    assert horizon_steps(2.0, 0.05) == 40
    message = r"duration = 0.01 s and ts = 0.05 s must give at least 1 whole step\(s\): duration / ts = 0.2"
    for make in (lambda: mc.SweepConfig(duration=0.01, ts=0.05),
                 lambda: ReproduceConfig(duration=0.01, ts=0.05),
                 lambda: scenarios.scenario_problem("hover", duration=0.01, ts=0.05)):
        with pytest.raises(ValueError, match=message):
            make()
    with pytest.raises(ValueError, match=r"must give at least 2 whole step\(s\): duration / ts = 1"):
        dataclasses.replace(tuning.QUICK, duration=0.1)
    with pytest.raises(ValueError, match=r"time step ts = 0.0 s must be > 0"):
        mc.SweepConfig(ts=0.0)


def test_every_study_builds_its_solver_settings_by_solver():
    assert ilqr.ILQRConfig.gauss_newton(ts=0.02, tolerance=1e-8) == ilqr.ILQRConfig(
        ts=0.02, tolerance=1e-8, control_curvature=False, stationarity_check=False)
    assert mc.SweepConfig(gauss_newton=True).solver(tolerance=1e-8) == ilqr.ILQRConfig.gauss_newton(
        ts=0.01, tolerance=1e-8)
    assert mc.SweepConfig().solver() == ilqr.ILQRConfig(ts=0.01)
    assert tuning.QUICK.solver() == ilqr.ILQRConfig(ts=0.1, max_iterations=40, tolerance=1e-12)
    assert ReproduceConfig().solver() == ilqr.ILQRConfig(ts=0.01)
