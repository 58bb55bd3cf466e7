"""`duhsls reproduce` on short horizons writes a complete, well-formed results.json."""

import json
import math
from pathlib import Path

import pytest

from duhsls_jax import cli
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
