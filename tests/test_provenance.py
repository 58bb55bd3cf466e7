"""The provenance block: its keys and types, strict JSON, the dirty flag, no absolute path."""

import json
import subprocess

import pytest

from duhsls_jax import provenance


def _absolute_strings(value):
    if isinstance(value, dict):
        return [s for v in value.values() for s in _absolute_strings(v)]
    if isinstance(value, list):
        return [s for v in value for s in _absolute_strings(v)]
    return [value] if isinstance(value, str) and value.startswith("/") else []


def test_block_keys_types_and_strict_json(tmp_path):
    started = provenance.start()
    block = provenance.finish(started, output_dir=tmp_path, packages=("surely-not-installed-dist",))
    assert set(block) == {"schema", "command", "date_utc", "finished_utc", "wall_s", "git", "versions",
                          "machine", "jax", "load_average"}
    assert isinstance(block["command"], str) and block["command"]
    assert block["date_utc"].endswith("+00:00") and block["date_utc"] <= block["finished_utc"]
    assert block["wall_s"] >= 0
    assert set(block["git"]) == {"commit", "dirty", "changed"}
    versions = block["versions"]
    for name in ("python", "jax", "jaxlib", "numpy", "optax", "matplotlib", "duhsls_jax"):
        assert isinstance(versions[name], str), name
    assert versions["surely-not-installed-dist"] is None
    machine = block["machine"]
    assert isinstance(machine["logical_cores"], int) and machine["logical_cores"] >= 1
    assert machine["memory_bytes"] is None or machine["memory_bytes"] > 0
    assert set(block["jax"]) == {"platform", "device_kind", "device_count", "x64", "xla_flags"}
    assert block["jax"]["device_count"] >= 1
    assert set(block["load_average"]) == {"start", "finish"}
    text = json.dumps(block, allow_nan=False)            # strict: raises on NaN or infinity
    assert json.loads(text) == block
    assert _absolute_strings(block) == []


def test_checkout_commit_is_recorded():
    root = provenance.repo_root()
    if root is None:
        pytest.skip("the package is not imported from a git checkout")
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    assert provenance.git_state()["commit"] == head.stdout.strip()


def test_dirty_flag_in_a_temporary_repository(tmp_path):
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    git("config", "user.email", "t@example.com")
    git("config", "user.name", "t")
    (tmp_path / "a.txt").write_text("one\n")
    git("add", "a.txt")
    git("commit", "-q", "-m", "one")
    clean = provenance.git_state(tmp_path)
    assert len(clean["commit"]) == 40 and clean["dirty"] is False and clean["changed"] == []
    (tmp_path / "a.txt").write_text("two\n")
    dirty = provenance.git_state(tmp_path)
    assert dirty["commit"] == clean["commit"] and dirty["dirty"] is True and dirty["changed"] == ["a.txt"]


def test_outside_a_checkout_everything_is_none(tmp_path):
    assert provenance.git_state(tmp_path) == {"commit": None, "dirty": None, "changed": None}


def test_paths_made_relative(tmp_path):
    out = tmp_path / "results"
    assert provenance.relative_path(out / "figures" / "a.png", out) == "figures/a.png"
    assert provenance.relative_path(out, out) == "."
    assert provenance.relative_path("figures/a.png", out) == "figures/a.png"
    assert provenance.relative_path("/somewhere/else/x.json", out) == "x.json"
    root = provenance.repo_root()
    if root is not None:
        assert provenance.relative_path(root / "benchmarks" / "results") == "benchmarks/results"
    data = provenance.relative_paths({"out": str(out), "n": 3, "items": [str(out / "b.csv"), "c"]}, out)
    assert data == {"out": ".", "n": 3, "items": ["b.csv", "c"]}


def test_command_line_quotes_and_relativises(tmp_path):
    command = provenance.command_line(["/usr/bin/duhsls", "reproduce", f"--out={tmp_path}/run",
                                       str(tmp_path / "run" / "x y.json")], output_dir=tmp_path)
    assert command == "duhsls reproduce --out=run 'run/x y.json'"
