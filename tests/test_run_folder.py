"""The resumable run folder: settings hash, claim, hashed result files, the lock, whole writes."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from duhsls_jax import __version__
from duhsls_jax.studies import files, run_folder

ROOT = Path(__file__).resolve().parents[1]
PATTERNS = ("result.json", "parts/part_*.npz")


def _folder(path, settings=None, digest="ours"):
    return run_folder.RunFolder(Path(path), digest, settings or {"seed": 1, "mode": "a"}, "study")


def test_settings_hash_is_sorted_key_json_with_the_version():
    settings = {"seed": 1, "masses": [200.0, 300.0], "dtype": "float64"}
    text = json.dumps(settings | {"version": __version__}, sort_keys=True)
    assert run_folder.settings_hash(settings) == hashlib.sha256(text.encode()).hexdigest()[:16]
    assert run_folder.settings_hash(dict(reversed(settings.items()))) == run_folder.settings_hash(settings)
    assert run_folder.settings_hash(settings | {"seed": 2}) != run_folder.settings_hash(settings)


def test_claim_names_the_differing_settings_or_the_files(tmp_path):
    folder = _folder(tmp_path)
    folder.claim(PATTERNS)  # empty
    (tmp_path / "parts").mkdir()
    folder.save_npz(tmp_path / "parts" / "part_0000.npz", x=np.zeros(2))
    folder.claim(PATTERNS)  # our own files
    files.save_npz(tmp_path / "parts" / "part_0001.npz", settings_hash="theirs", x=np.zeros(2))
    with pytest.raises(ValueError, match=r"holds a study with other settings \(files of another study: "
                                         r"parts/part_0001.npz\); choose another --out, or pass --overwrite"):
        folder.claim(PATTERNS)
    # A file that carries its settings says which differ; keys only one side has are not compared.
    theirs = {"settings_hash": "theirs", "seed": 7, "mode": "a", "device": "cpu"}
    files.write_json(tmp_path / "result.json", {"settings": theirs})
    with pytest.raises(ValueError, match=r"other settings \(differing: seed\)"):
        folder.claim(PATTERNS)
    folder.claim(PATTERNS, overwrite=True)
    top_level = {"settings_hash": "theirs", "settings": {"seed": 7, "mode": "b"}}  # the hash beside them
    files.write_json(tmp_path / "result.json", top_level)
    with pytest.raises(ValueError, match=r"\(differing: mode, seed\)"):
        folder.claim(PATTERNS)


def test_claim_skips_an_unreadable_npz_and_names_a_corrupt_json(tmp_path):
    folder = _folder(tmp_path)
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "part_0000.npz").write_bytes(b"PK\x03\x04 not a zip")
    folder.claim(PATTERNS)  # read_npz names it when the run reaches it
    (tmp_path / "result.json").write_text('{"settings": ')
    with pytest.raises(ValueError, match=r"the study file .*result.json is corrupt .*--overwrite"):
        folder.claim(PATTERNS)
    folder.claim(PATTERNS, overwrite=True)  # nothing is read: the run replaces it


def test_read_npz_gives_this_runs_arrays_and_names_a_corrupt_file(tmp_path):
    folder, path = _folder(tmp_path), tmp_path / "part.npz"
    assert folder.read_npz(path, ("x",)) is None  # missing
    files.save_npz(path, settings_hash="theirs", x=np.arange(3))
    assert folder.read_npz(path, ("x",)) is None  # another run's
    folder.save_npz(path, x=np.arange(3))
    np.testing.assert_array_equal(folder.read_npz(path, ("x",))["x"], np.arange(3))
    assert folder.read_npz(path, ("x", "y")) is None  # not all that is asked for
    path.write_bytes(path.read_bytes()[:100])  # truncated
    with pytest.raises(ValueError, match=rf"the study file {path} is corrupt \(.*\): rerun with "
                                         r"--recompute-corrupt to compute it again"):
        folder.read_npz(path, ("x",))
    assert folder.read_npz(path, ("x",), recompute_corrupt=True) is None


_HOLD = textwrap.dedent("""
    import sys, time
    from duhsls_jax.studies import run_folder
    with run_folder.lock(sys.argv[1]):
        print("held", flush=True)
        time.sleep(600)
""")


def test_the_lock_refuses_a_second_writer_and_is_free_once_its_holder_is_killed(tmp_path):
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                              env=env)
    try:
        assert holder.stdout.readline() == "held\n"
        with pytest.raises(ValueError, match=rf"{tmp_path} is in use by another run \(pid {holder.pid} on "
                                             r".+ since \d{4}-\d\d-\d\d .+: .+\): wait for it to end"):
            with run_folder.lock(tmp_path):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=60)
    assert (tmp_path / run_folder.LOCK_NAME).exists()  # left behind, and blocking nothing
    with run_folder.lock(tmp_path):
        held = json.loads((tmp_path / run_folder.LOCK_NAME).read_text())
        assert held["pid"] == os.getpid()
        with pytest.raises(ValueError, match=rf"in use by another run \(pid {os.getpid()} "):
            with run_folder.lock(tmp_path):  # a second writer in this process too
                pass
    with run_folder.lock(tmp_path):  # released when the block ends, by an exception too
        pass


def test_temporary_files_are_unique_to_each_write_and_never_left(tmp_path, monkeypatch):
    target, sources = tmp_path / "r.json", []
    real_replace = os.replace

    def replace(source, destination):
        sources.append(Path(source))
        real_replace(source, destination)

    monkeypatch.setattr(os, "replace", replace)
    files.write_json(target, {"a": 1})
    files.write_json(target, {"a": 2})
    assert len(set(sources)) == 2 and all(s.parent == tmp_path for s in sources)
    assert all(s.name.startswith(f"r.json.{os.getpid()}.") and s.name.endswith(".partial") for s in sources)

    def fail(source, destination):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        files.write_json(target, {"a": 3})
    assert json.loads(target.read_text()) == {"a": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
