"""`duhsls reproduce` on short horizons writes a complete, well-formed results.json."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from duhsls_jax import cli
from duhsls_jax.studies.reproduce import QUICK, table6
from duhsls_jax.studies.reproduce import report as reproduce_report

DATA = Path(__file__).parent / "data"


def _finite_numbers(tree):
    if isinstance(tree, dict):
        for value in tree.values():
            yield from _finite_numbers(value)
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
        yield tree


def _key_paths(tree, prefix=""):
    out = set()
    for key, value in tree.items() if isinstance(tree, dict) else ():
        out |= {f"{prefix}/{key}"} | _key_paths(value, f"{prefix}/{key}")
    return out


@pytest.mark.slow
def test_quick_reproduce_writes_every_key(tmp_path):
    # `duhsls reproduce --quick` at an even shorter horizon: the keys do not depend on it.
    assert cli.main(["reproduce", "--quick", "--duration", "2", "--ts", "0.1", "--out", str(tmp_path)]) == 0
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert set(json.loads((DATA / "reproduce_quick_keys.json").read_text())) <= _key_paths(on_disk)
    assert on_disk["failed_stages"] == []
    assert on_disk["settings"]["Ts_s"] == 0.1 and on_disk["settings"]["horizon_steps"] == 20
    for c in reproduce_report.CONTROLLERS:
        hover = on_disk["hover"][c]
        assert set(hover["peaks_deg"]) == {"theta1", "theta2", "eta1", "eta2"}
        assert set(hover["peak_control"]) == {"P1", "P2", "lambda1_deg", "lambda2_deg"}
        assert hover["peak_control"]["P1"] <= 6500.0
        assert math.isfinite(hover["terminal_position_error_m"])
        for condition in ("condition1", "condition2"):
            assert {"e_ss_m", "var_ss_m2"} <= set(on_disk["tracking"][condition][c])
    for mass in ("240", "380"):
        for design in ("ilqr", "ilqr_aware"):
            assert "terminal_position_error_m" in on_disk["payload"][mass][design]
        assert on_disk["payload"][mass]["ilqr_aware"]["design"]["status_code"] in (0, 1)
    for wind in ("constant5", "constant10", "sine", "step", "gust"):
        for design in ("ilqr", "ilqr_wind_aware"):
            assert {"x_ss_error_m", "theta1_ss_error_deg"} <= set(on_disk["wind"][wind][design])
    assert {"hover", "payload", "wind", "tracking", "total"} <= set(on_disk["timing_s"])
    assert all(math.isfinite(v) for v in _finite_numbers(on_disk["hover"]))
    report = (tmp_path / "report.md").read_text()
    assert "Table 5" in report and "Eq. 44" in report
    # The paper's numbers stand beside ours: Table 5's iLQR kappa theta1, the LMC tracking variances.
    (kappa_row,) = [line for line in report.splitlines() if line.startswith("| kappa theta1 (deg)")]
    assert kappa_row.split(" | ")[2] == "4.4" == f"{reproduce_report.PAPER_TABLE5['ilqr']['theta1']}"
    assert "Paper: LMC variance 2.02 (condition 1) and 0.64 (condition 2)" in report
    figures = {p.name for p in (tmp_path / "figures").glob("*.png")}
    assert {"fig08_hover_position_swing.png", "fig10_hover_controls.png", "fig11_payload.png",
            "fig11_payload_aware.png", "fig13_wind_aware.png", "fig19_tracking_error.png"} <= figures
    assert "the paper's figure resembles" in report and "wind-aware design" in report
    # The Monte Carlo stages: the three experiments and the curve, each sweep in its folder, the sweeps on
    # sampled plants flying the exact sweeps' designs; every flight's smallest cable tension.
    assert {"montecarlo", "montecarlo_uncertain", "robustness_curve"} <= set(on_disk["timing_s"])
    assert set(on_disk["table6"]) == {"exact_floor", "per_mass_uncertain", "nominal_uncertain"}
    for name, sweep in on_disk["montecarlo_sweeps"].items():
        assert (tmp_path / sweep["folder"] / "montecarlo.json").exists(), name
        if sweep["design_source"] is not None:
            assert sweep["timing_s"]["design"] == 0.0, name
    assert [p["spread"] for p in on_disk["robustness_curve"]["points"]] == list(QUICK.robustness_spreads)
    assert (tmp_path / "figures" / "robustness_curve.png").exists()
    assert "Experiment 3: the one 300 kg design, sampled plants" in (tmp_path / "table6.md").read_text()
    assert on_disk["hover"]["ilqr"]["min_tension_N"] > 0
    assert on_disk["wind"]["gust"]["ilqr"]["min_tension_N"] > 0
    assert "## Cable tension" in report and "Robustness curve" in report
    # The receding horizon beside the offline law in the payload, wind and tracking stages, every re-plan
    # accounted for.
    flights = ([on_disk["payload"][mass]["mpc"] for mass in ("240", "300", "380")]
               + [on_disk["wind"][wind]["mpc"] for wind in on_disk["wind"]]
               + [on_disk["tracking"][condition]["mpc"] for condition in ("condition1", "condition2")])
    for flight in flights:
        assert flight["finite"] and flight["replans"]["fallbacks"] == 0
        assert flight["replans"]["replans"] == 2  # samples 0 and 10 of 20
    assert abs(on_disk["payload"]["380"]["mpc"]["payload_mass_estimate_kg"] - 300.0) > 1.0
    assert "e_ss_m" in on_disk["tracking"]["condition2"]["mpc"]
    assert {"fig11_payload_mpc.png", "fig13_wind_mpc.png"} <= figures
    assert "| MPC |" in report


def _report(mass, mean, std, status="stable"):
    """A sweep report holding one mass (the fields the reproduce tables read)."""
    stats = {"mean": mean, "std": std, "ci95_low": mean - std, "ci95_high": mean + std}
    return {"masses": {f"{mass:g}": {"position_error_m": stats, "theta1_error_deg": stats, "status": status,
                                     "min_tension_N": {"min": 1000.0}, "runs": 20,
                                     "failures": {"not_stable": {"count": 0, "upper_bound_95": 0.139}}}}}


def test_the_robustness_curve_says_where_the_papers_error_appears():
    means = {0.0: 1e-7, 0.001: 0.01, 0.002: 0.02, 0.005: 0.05, 0.01: 0.1}
    reports = {s: _report(300.0, m, 0.5 * m) for s, m in means.items()}
    folders = {s: f"montecarlo/spread/{table6.spread_label(s)}" for s in means}
    curve = table6.robustness_curve(reports, folders)
    assert [p["spread"] for p in curve["points"]] == sorted(means)
    assert curve["paper"]["position_error_m"] == {"mean": 0.042, "std": 0.007, "ci95_low": 0.039,
                                                  "ci95_high": 0.045}
    assert curve["within_paper_ci"] == []  # 0.02 and 0.05 m straddle [0.039, 0.045]
    assert curve["paper_mean_at_spread"] == pytest.approx(0.002 + 0.003 * 22 / 30)  # 0.02 -> 0.05 m
    assert curve["points"][3]["over_paper"] == pytest.approx(0.05 / 0.042)
    text = table6.curve_markdown(curve)
    assert "| 0.5 % | 0.05 ± 0.025 | [0.025, 0.075] | 1.19 | 0.50 |" in text
    assert "rises through the paper's 0.042 m at about 0.42 % spread" in text
    above = table6.robustness_curve({0.0: _report(300.0, 11.0, 0.2), 0.01: _report(300.0, 0.04, 0.01)},
                                    {0.0: "x", 0.01: "y"})
    assert above["within_paper_ci"] == [0.01] and above["paper_mean_at_spread"] is None
    assert "is around the paper's" in table6.curve_markdown(above)
    below = table6.curve_markdown(table6.robustness_curve({0.0: _report(300.0, 1e-7, 1e-8)}, {0.0: "x"}))
    assert "below the paper's 0.042 m at every spread; within the paper's 95 % CI at: no spread." in below


def test_the_sweeps_on_sampled_plants_fly_the_exact_sweeps_designs():
    # Every sweep with a design source shares its design hash (so it solves nothing), and the experiments'
    # text never calls a sweep the paper's own Table 6.
    from duhsls_jax.studies.montecarlo.run import design_hash

    sweeps = table6.sweeps(duration=1.0, ts=0.1, runs_per_mass=2)
    folders = {s.folder: s for s in sweeps.values()}
    assert set(table6.STAGES) == {s.stage for s in sweeps.values()}
    for name, sweep in sweeps.items():
        if sweep.design_source is not None:
            source = folders[sweep.design_source]
            assert source.stage == "montecarlo", name
            assert design_hash(sweep.config, np.float64) == design_hash(source.config, np.float64), name
    assert [s.spread for s in sweeps.values() if s.stage == "robustness_curve"] == list(table6.SPREADS)
    results = {"montecarlo": {"per_mass": {"table6_markdown": "rows 1"},
                              "robust": {"table6_markdown": "rows 0"}},
               "montecarlo_uncertain": {"per_mass_uncertain": {"table6_markdown": "rows 2"},
                                        "nominal_uncertain": {"table6_markdown": "rows 3"}}}
    document = table6.table6_document(results)
    assert [line for line in document.splitlines() if line.startswith("rows")] == \
        ["rows 1", "rows 0", "rows 2", "rows 3"]
    for text in (document, reproduce_report.report_markdown(results | {"settings": {"drag": {
            k: 1 for k in ("Cd", "rho", "S1", "S2", "S3")}}, "timing_s": {}})):
        assert "the paper's table 6" not in text.lower().replace("beside the paper's table 6", "")


@pytest.mark.slow
def test_each_flight_records_its_smallest_cable_tension():
    # The reproduce stages' flights against `tension_history` on the same flight, in a gust (a wind that
    # `tension_history` samples at the step times; still air is the Monte Carlo's, tests/test_tension.py).
    import jax.numpy as jnp

    import duhsls_jax as dj
    from duhsls_jax.model.simulation import zero_order_hold_policy
    from duhsls_jax.model.tension import tension_history
    from duhsls_jax.model.wind import gust_wind
    from duhsls_jax.studies.reproduce import run as reproduce_run

    config = reproduce_run.ReproduceConfig(duration=0.5, ts=0.05, wind_window_s=0.1, tracking_steady_s=0.1)
    params = dj.Params()
    policy = zero_order_hold_policy(jnp.tile(dj.hover_control(params), (config.steps, 1)))
    wind = gust_wind()
    flight = reproduce_run._run(policy, dj.hover_state().at[3].set(0.1), params, config, wind)
    tension = tension_history(jnp.asarray(flight["states"]), jnp.asarray(flight["controls"]), params, wind,
                              config.ts)
    np.testing.assert_allclose(flight["cable_minima"], np.min(np.asarray(tension), axis=0), rtol=1e-12)
    record = reproduce_run._tension(flight)
    assert record["min_tension_N"] == min(record["min_tension_per_cable_N"]) > 0


def test_bad_monte_carlo_settings_are_refused_before_any_stage(tmp_path, capsys):
    from duhsls_jax.studies.reproduce import ReproduceConfig

    assert cli.main(["reproduce", "--montecarlo-uncertainty", "robustest", "--out", str(tmp_path)]) == 2
    assert ("argument --montecarlo-uncertainty: uncertainty 'robustest' is neither a preset (none, standard) "
            "nor a file") in capsys.readouterr().err
    assert not (tmp_path / "results.json").exists()
    for spreads, match in (((0.01, -0.1), "each spread must be a finite fraction >= 0"),
                           ((0.01, math.nan), "each spread must be a finite fraction >= 0"),
                           ((0.01, 0.01), "repeat a spread")):
        with pytest.raises(ValueError, match=match):
            ReproduceConfig(robustness_spreads=spreads)
