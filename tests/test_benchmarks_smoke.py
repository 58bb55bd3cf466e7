"""The benchmark suite's quick mode runs end to end and writes well-formed JSON and a plot."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_quick_benchmark_run_writes_well_formed_results(tmp_path):
    # The smallest run that still exercises every timing path once: Euler
    # (cheaper to compile than RK4), one tiny horizon, the NumPy baseline.
    command = [
        sys.executable, "-m", "benchmarks", "--quick", "--sections", "iteration,baselines",
        "--dtypes", "float64", "--integrators", "euler", "--horizons", "10", "--repeats", "2",
        "--output-dir", str(tmp_path),
    ]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-4000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["baselines.json", "iteration.json", "iteration.png"]
    payload = json.loads((tmp_path / "iteration.json").read_text())
    assert payload["section"] == "iteration"

    machine = payload["machine"]
    for key in ("cpu_model", "cpu_count", "device_kind", "num_devices", "jax_version", "jaxlib_version"):
        assert machine[key] not in (None, ""), key
    assert machine["x64_enabled"] is True

    (record,) = payload["iteration"]
    assert (record["horizon"], record["dtype"], record["integrator"], record["batch_size"]) == (
        10, "float64", "euler", 1)
    for part in ("jacobians", "backward", "feedback_rollout", "iteration"):
        figures = record[part]
        assert figures["repeats"] == 2
        assert 0 < figures["min_s"] <= figures["median_s"] <= figures["max_s"]
        assert figures["compile_s"] > 0
    assert record["cost_after"] <= record["cost_before"]

    baselines = {b["name"]: b for b in json.loads((tmp_path / "baselines.json").read_text())["baselines"]}
    numpy_baseline = baselines["numpy_ilqr"]
    assert "skipped" in numpy_baseline or numpy_baseline["iteration"]["median_s"] > 0


def test_options_devices_name_and_opt_in_sections():
    # Parsing only: no JAX computation, so this stays cheap.
    from benchmarks.__main__ import OPT_IN, parse_args

    args = parse_args(["--quick", "--devices", "2"])
    assert args.devices == 2 and args.output_dir.name == "quick"
    assert {"tuning", "peers", "sweeps"} <= set(OPT_IN) and not set(OPT_IN) & set(args.sections)
    assert {"batch_solve", "monte_carlo"} <= set(args.sections)
    assert args.batch_solve_sizes == [1, 2] and args.batch_solve_horizon == 10
    assert parse_args([]).output_dir.name == "results"
    assert parse_args(["--sections", "tuning"]).sections == ["tuning"]
    assert parse_args(["--sections", "sweeps", "--sweeps-paper"]).sweeps_paper


def test_the_optimum_benchmark_refuses_an_unknown_part(capsys):
    from benchmarks.bench_optimum import PARTS, parse_args

    assert parse_args(["--parts", "chattering", "--paper"]).duration == 50.0
    with pytest.raises(SystemExit) as refused:
        parse_args(["--parts", "contexts,chatter"])
    assert refused.value.code == 2
    message = capsys.readouterr().err
    assert "unknown chatter" in message and all(part in message for part in PARTS)


def test_batch_solve_map_option():
    from benchmarks.__main__ import parse_args

    assert parse_args([]).batch_solve_map == 1  # one solve at a time per device, as the redesign mode
    assert parse_args(["--batch-solve-map", "0"]).batch_solve_map == 0  # 0: vmap the whole batch
    with pytest.raises(SystemExit):
        parse_args(["--batch-solve-map", "-1"])


@pytest.mark.extended
@pytest.mark.parametrize("tool", ["cold_compile", "ab_interleaved"])
def test_comparison_tools_write_both_trees(tool, tmp_path):
    # This checkout as its own base, the smallest horizon, one round.
    command = [sys.executable, "-m", f"benchmarks.{tool}", str(ROOT), "--horizons", "20", "--rounds", "1",
               "--name", "smoke", "--output-dir", str(tmp_path)]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-4000:]
    payload = json.loads((tmp_path / "smoke.json").read_text())
    assert payload["machine"]["cpu_count"] >= 1 and Path(payload["base"]) == ROOT
    if tool == "cold_compile":
        runs = payload["runs"]
        assert sorted(r["tree"] for r in runs) == ["base", "new"]
        assert all(r["horizon"] == 20 and r["lower_s"] > 0 and r["compile_s"] > 0 for r in runs)
    else:
        records = payload["horizons"]["20"]
        assert set(records) == {"base", "new"}
        for record in records.values():
            assert record["solver_compile_s"] > 0 and record["status"] == 0  # converged
            assert 0 < record["linearize_min_ms"] <= record["linearize_median_ms"]
        # The same code on both sides: the same solution.
        assert records["base"]["cost"] == records["new"]["cost"]
