"""Benchmark results files: strict JSON with no absolute path; the writer adds the provenance block."""

import json
import math
from pathlib import Path

import pytest

from benchmarks import stamp_results
from benchmarks.common import write_json
from duhsls_jax import provenance

ROOT = Path(__file__).resolve().parents[1]
RESULTS = sorted(p for p in (ROOT / "benchmarks" / "results").rglob("*.json") if "quick" not in p.parts)


def _strict(text):
    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")
    return json.loads(text, parse_constant=refuse)


def _strings(value):
    if isinstance(value, dict):
        return [s for v in value.values() for s in _strings(v)]
    if isinstance(value, list):
        return [s for v in value for s in _strings(v)]
    return [value] if isinstance(value, str) else []


def _absolute(value):
    return [s for s in _strings(value) if s.startswith("/") or " /" in s or "=/" in s]


@pytest.mark.parametrize("path", RESULTS, ids=[str(p.relative_to(ROOT)) for p in RESULTS])
def test_committed_results_parse_strictly_without_absolute_paths(path):
    data = _strict(path.read_text())
    assert _absolute(data) == []
    # every results file says where it came from: a block written by its run, or one built from the
    # file's own records (backfilled), never one describing the machine that stamped it
    block = data.get("provenance")
    assert block is not None, f"{path.name} holds no provenance block"
    assert block["schema"] == provenance.SCHEMA and block["command"]
    assert block.get("backfilled") or block["git"]["commit"], path.name


def test_write_json_adds_provenance_strict_and_relative(tmp_path):
    started = provenance.start()
    out = tmp_path / "section.json"
    write_json(out, {"figure": math.nan, "where": str(tmp_path / "figures" / "a.png"),
                     "options": {"output_dir": tmp_path}}, started, command="python -m benchmarks --quick")
    data = _strict(out.read_text())
    assert data["figure"] is None
    assert data["where"] == "figures/a.png" and data["options"]["output_dir"] == "."
    block = data["provenance"]
    assert block["command"] == "python -m benchmarks --quick"
    assert {"diffilqrax", "casadi", "jax", "numpy"} <= set(block["versions"])
    assert _absolute(data) == []


def test_stamp_results(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"value": 1.0, "figure": str(tmp_path / "figure.png")}))
    assert "paths made relative" in stamp_results.stamp(path, command=None, paths_only=True)
    assert _strict(path.read_text()) == {"value": 1.0, "figure": "figure.png"}
    with pytest.raises(ValueError, match="--command"):
        stamp_results.stamp(path, command=None)
    stamp_results.stamp(path, command="duhsls reproduce --out results")
    block = _strict(path.read_text())["provenance"]
    assert block["stamped"] is True and block["command"] == "duhsls reproduce --out results"
    assert "already" in stamp_results.stamp(path, command="other")


def test_a_backfilled_block_holds_only_what_the_file_recorded(tmp_path):
    path = tmp_path / "old.json"
    machine = {"cpu_model": "Some CPU", "cpu_count": 2, "jax_version": "0.0.1",
               "load_average_at_start": [1.0]}
    path.write_text(json.dumps({"command": "python -m benchmarks", "date_utc": "2026-01-01T00:00:00+00:00",
                                "machine": machine}))
    stamp_results.stamp(path, command="ignored: the file has its own", from_record=True)
    block = _strict(path.read_text())["provenance"]
    assert block["backfilled"] and block["command_recorded"]
    assert block["command"] == "python -m benchmarks" and block["date_utc"].startswith("2026-01-01")
    assert block["machine"]["cpu_model"] == "Some CPU" and block["versions"]["jax"] == "0.0.1"
    assert block["git"]["commit"] is None  # not recorded by the run: not guessed
    bare = tmp_path / "bare.json"
    bare.write_text("{}")
    stamp_results.stamp(bare, command="duhsls tune --out x", from_record=True)
    block = _strict(bare.read_text())["provenance"]
    assert block["command"] == "duhsls tune --out x" and block["command_recorded"] is False


def test_compare_outputs_finds_content_changes_and_ignores_timings(tmp_path):
    from benchmarks import compare_outputs

    old, new = tmp_path / "old", tmp_path / "new"
    for folder, value, seconds in ((old, 1.0, 3.0), (new, 1.0, 9.0)):
        (folder / "sub").mkdir(parents=True)
        (folder / "sub" / "r.json").write_text(json.dumps({"a": value, "solve_s": seconds, "Ts_s": 0.01,
                                                           "timing_s": {"x": seconds}}))
        (folder / "report.md").write_text(f"# R\n- hover: {seconds}\nvalue {value}\n")
    assert compare_outputs.main([str(old), str(new)]) == 0
    (new / "sub" / "r.json").write_text(json.dumps({"a": 2.0, "Ts_s": 0.02, "extra": 1}))
    (new / "report.md").write_text("# R\nvalue 2.0\n")
    report = compare_outputs.compare(old, new)
    assert report["sub/r.json"] == ["/Ts_s: 0.01 vs 0.02", "/a: 1.0 vs 2.0", "/extra: only in the new folder"]
    assert report["report.md"] == ["line 2: 'value 1.0' vs 'value 2.0'"]
    assert compare_outputs.main([str(old), str(new)]) == 1
