"""The peers and limits benchmark sections, at tiny sizes: diffilqrax reaches our cost; the limits are sane.

diffilqrax is optional (`pip install -e ".[peers]"`); without it its test is
skipped. It runs in a subprocess (`benchmarks.baselines.diffilqrax_peer`):
importing it would switch this process to float64 for good.
"""

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from benchmarks.baselines import diffilqrax_peer as peer
from duhsls_jax import ilqr

ROOT = Path(__file__).resolve().parents[1]
HORIZON = 20  # steps of 0.01 s: one minimum, found by both; what costs time is compiling
SAME_COST = 1e-8  # relative: both converge to the same unconstrained minimum (they agree to ~1e-11)


@pytest.mark.extended
@pytest.mark.skipif(not peer.available(), reason="diffilqrax is not installed: pip install -e '.[peers]'")
def test_diffilqrax_reaches_our_cost_on_the_same_unconstrained_problem(tmp_path):
    problem = peer.unconstrained_problem("hover", HORIZON)
    config = ilqr.ILQRConfig(ts=peer.TS, enforce_limits=False)
    guess = ilqr.initial_guess(problem, "lqr", config)
    controls = tmp_path / "controls.npy"
    np.save(controls, np.asarray(guess.controls))
    command = [sys.executable, "-m", "benchmarks.baselines.diffilqrax_peer", "--scenario", "hover",
               "--horizon", str(HORIZON), "--controls", str(controls), "--repeats", "1"]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-4000:]
    theirs = json.loads(done.stdout.strip().splitlines()[-1])
    ours = jax.block_until_ready(ilqr.solve_unchecked(problem, guess, config))

    assert ilqr.status_name(ours.status) == "converged"
    # The same problem: the same start and the same cost function on its trajectory.
    assert theirs["initial_cost"] == pytest.approx(float(ours.cost_history[0]), rel=1e-12)
    assert theirs["our_trajectory_cost_of_its_solution"] == pytest.approx(theirs["cost"], rel=1e-12)
    # The same minimum.
    assert theirs["cost"] == pytest.approx(float(ours.cost), rel=SAME_COST)
    assert theirs["cost"] < theirs["initial_cost"]


@pytest.mark.extended
def test_limits_section_writes_sane_numbers(tmp_path):
    command = [sys.executable, "-m", "benchmarks", "--sections", "limits", "--limits-horizons", "10",
               "--limits-matmul-n", "64", "--limits-copy-mb", "1", "--repeats", "2", "--no-plot",
               "--output-dir", str(tmp_path)]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-4000:]
    payload = json.loads((tmp_path / "limits.json").read_text())
    assert payload["section"] == "limits" and payload["machine"]["x64_enabled"] is True
    limits = payload["limits"]
    for label in ("one_core", "all_cores"):
        probe = limits["probes"][label]
        assert probe["matmul"]["flop_per_s"] > 0 and probe["copy"]["bytes_per_s"] > 0
    assert len(limits["probes"]["one_core"]["cpus"]) == 1
    (record,) = limits["iterations"]
    assert record["horizon"] == 10 and record["iteration"]["median_s"] > 0
    # XLA counts each loop body once; with the trip counts the iteration costs more than that.
    assert record["flops"] > record["xla_cost_analysis"]["flops"] > 0
    assert record["bytes_accessed"] > 0
    for multiples in record["multiples"].values():
        assert multiples["time_over_arithmetic_limit"] > 0 and multiples["time_over_memory_limit"] > 0
