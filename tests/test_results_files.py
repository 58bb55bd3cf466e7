"""Benchmark results files: strict JSON with no absolute path; the writer adds the provenance block."""

import json
import math
from pathlib import Path

import pytest

from benchmarks import stamp_results
from benchmarks.common import write_json
from duhsls_jax import provenance

ROOT = Path(__file__).resolve().parents[1]
RESULTS = sorted((ROOT / "benchmarks" / "results").rglob("*.json"))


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
    assert _absolute(_strict(path.read_text())) == []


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
