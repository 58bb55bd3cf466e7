"""Monte Carlo sweep: batched = Python loop, statistics, determinism, device counts, divergence, resume."""

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from duhsls_jax import cli
from duhsls_jax.cli.montecarlo import parse_masses
from duhsls_jax.control import ilqr
from duhsls_jax.model.params import Params
from duhsls_jax.model.simulation import simulate
from duhsls_jax.studies import metrics, scenarios
from duhsls_jax.studies import montecarlo as mc
from duhsls_jax.studies.montecarlo import batch as sweep_batch
from duhsls_jax.studies.montecarlo import report as sweep_report

# 2 s at Ts = 0.05 s (40 steps), 3 masses x 3 runs in chunks of 4: the last chunk is padded. The
# solver settings are tests/test_permass.py's (tolerance 1e-9), so the two files compile one solve.
SMALL = dict(masses=(200.0, 300.0, 520.0), runs_per_mass=3, duration=2.0, ts=0.05, design_init="hover",
             chunk_size=4, marginal_window_s=0.5, tolerance=1e-9)
FIELDS = mc.RunMetrics._fields


@pytest.fixture(scope="module")
def config():
    return mc.SweepConfig(**SMALL)


@pytest.fixture(scope="module")
def design(config):
    return mc.design_nominal(config)


@pytest.fixture(scope="module")
def sweep(config, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    return mc.run_sweep(config, out), out


def _chunks(out):
    files = sorted((out / "chunks").glob("chunk_*.npz"))
    loaded = [dict(np.load(f)) for f in files]
    return {k: np.concatenate([c[k] for c in loaded]) for k in FIELDS + ("run_index",)}


def _loop_metrics(config, policy_for, states, masses):
    """The reference: one unbatched `simulate` per run, metrics in NumPy."""
    window = int(round(config.marginal_window_s / config.ts))
    rows = []
    for x0, m3 in zip(states, masses):
        params = Params(m3=float(m3))
        solution, policy = policy_for(x0, params)
        run = simulate(policy, jnp.asarray(x0), params, steps=config.steps, dt=config.ts)
        s, u = np.asarray(run.states), np.asarray(run.controls)
        at_max = np.any(u[:, :2] >= params.thrust_max, axis=1)
        rows.append(dict(
            position_error_m=math.hypot(s[-1, 0] - 15.0, s[-1, 1] - 5.0),
            theta1_error_deg=math.degrees(abs(s[-1, 3])),
            max_thrust_N=u[:, :2].max(axis=0),
            max_angle_deg=math.degrees(np.abs(s[:, 2:7]).max()),
            saturation_fraction=at_max[-window:].mean(),
            saturated=bool(np.any(at_max | np.any(u[:, :2] <= params.thrust_min, axis=1))),
            diverged=not np.all(np.isfinite(s)),
            converged=int(solution.status) == ilqr.SolverStatus.CONVERGED,
        ))
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


def _assert_runs_close(actual, expected, atol=1e-10):
    for key, value in expected.items():
        np.testing.assert_allclose(np.asarray(actual[key], float), np.asarray(value, float), rtol=1e-10,
                                   atol=atol, err_msg=key)


def test_config_and_draws(config):
    assert parse_masses("200:540:10") == mc.PAPER_MASSES and len(mc.PAPER_MASSES) == 35
    assert parse_masses("200, 510") == (200.0, 510.0)
    assert config.num_runs == 9 and config.steps == 40
    states = mc.initial_states(config)
    offset = states - np.asarray(scenarios.table4_state())
    widths = mc.disturbance_half_widths(config)
    assert np.all(np.abs(offset) <= widths) and np.all(offset[:, 7:] == 0.0)
    assert np.all(np.abs(offset[:, :7]) > 0)
    # A run's draw depends on (seed, mass, run) only, not on the rest of the grid.
    other = mc.SweepConfig(**SMALL | dict(masses=(300.0,)))
    np.testing.assert_array_equal(mc.initial_states(other), states[3:6])
    assert not np.array_equal(mc.initial_states(mc.SweepConfig(**SMALL | dict(seed=1))), states)
    for bad in (dict(mode="fast"), dict(masses=()), dict(runs_per_mass=0), dict(duration=0.01),
                dict(angle_disturbance_deg=-1.0)):
        with pytest.raises(ValueError):
            mc.SweepConfig(**SMALL | bad)


def test_batched_sweep_equals_python_loop(config, design, sweep):
    _, out = sweep
    runs = _chunks(out)
    np.testing.assert_array_equal(runs["run_index"], np.arange(config.num_runs))
    policy = ilqr.ilqr_policy(design)
    expected = _loop_metrics(config, lambda x0, p: (design, policy), mc.initial_states(config),
                             mc.run_masses(config))
    _assert_runs_close(runs, expected)
    # The 520 kg plant needs more thrust than the 300 kg ones.
    assert runs["max_thrust_N"][6:].min() > runs["max_thrust_N"][3:6].max()


@pytest.mark.extended  # one more compile; the Python-loop test already checks the sharded path
def test_mesh_of_one_device_equals_plain_vmap(config, design):
    states, masses = mc.initial_states(config), mc.run_masses(config)
    batch = jax.jit(lambda *a: sweep_batch.run_batch(config, config.solver(), *a))
    plain = batch(design, mc.design_controllers(config), jnp.asarray(states), jnp.asarray(masses),
                  jnp.arange(masses.size) % config.runs_per_mass, config.params,
                  jax.tree.leaves(config.uncertainty), sweep_batch.window_steps(config), config.seed)
    sharded = mc.evaluate_runs(config, states, masses, design=design, devices=jax.devices()[:1])
    for key in FIELDS:
        np.testing.assert_allclose(sharded[key], np.asarray(getattr(plain, key))[:, 0], rtol=1e-10,
                                   atol=1e-10)
    if len(jax.devices()) >= 2:
        two = mc.evaluate_runs(config, states, masses, design=design, devices=jax.devices()[:2])
        _assert_runs_close(two, sharded)


def test_statistics_on_hand_made_runs():
    config = mc.SweepConfig(**SMALL | dict(masses=(300.0,), runs_per_mass=4))
    errors = np.array([0.1, 0.2, 0.3, np.nan])
    runs = dict(position_error_m=errors, theta1_error_deg=np.array([1e-4, 3e-4, 2e-4, np.nan]),
                max_thrust_N=np.array([[5000.0, 5100.0], [5200.0, 5050.0], [6500.0, 5000.0], [np.nan] * 2]),
                max_angle_deg=np.array([10.0, 95.0, 10.0, np.nan]),
                saturation_fraction=np.array([0.0, 0.0, 0.5, 0.0]), saturated=np.array([0, 0, 1, 0]),
                diverged=np.array([False, False, False, True]), converged=np.ones(4, bool),
                min_tension_N=np.array([1400.0, 1300.0, 1200.0, np.nan]), replan_fallbacks=np.zeros(4, int))
    np.testing.assert_array_equal(sweep_report.classify_runs(config, runs), [sweep_report.STABLE,
                                  sweep_report.UNSTABLE, sweep_report.MARGINAL, sweep_report.UNSTABLE])
    swung = runs | dict(max_angle_deg=np.array([70.0, 10.0, 10.0, 10.0]))  # past 60 deg, not 90: marginal
    assert sweep_report.classify_runs(config, swung)[0] == sweep_report.MARGINAL
    row = mc.summarise(config, runs)["300"]
    finite = errors[:3]
    half = 1.96 * finite.std() / math.sqrt(3)
    assert row["position_error_m"]["mean"] == pytest.approx(0.2, abs=1e-15)
    assert row["position_error_m"]["std"] == pytest.approx(math.sqrt(0.02 / 3), abs=1e-15)
    assert row["position_error_m"]["ci95_low"] == pytest.approx(0.2 - half, abs=1e-15)
    assert row["position_error_m"]["ci95_high"] == pytest.approx(0.2 + half, abs=1e-15)
    assert (row["position_error_m"]["count"], row["position_error_m"]["excluded"]) == (3, 1)
    assert row["theta1_error_deg"]["mean"] == pytest.approx(2e-4, abs=1e-18)
    assert row["max_thrust_N"] == {"P1": 6500.0, "P2": 5100.0}
    assert row["counts"] == {"stable": 1, "offset": 0, "marginal": 1, "unstable": 2, "invalid": 0,
                             "diverged": 1}
    assert row["status"] == "unstable" and row["runs"] == 4 and row["saturated"] == 1
    empty = mc.summarise(config, runs | dict(position_error_m=np.full(4, np.nan)))["300"]
    assert empty["position_error_m"]["mean"] is None and empty["position_error_m"]["excluded"] == 4


def test_report_files(config, sweep):
    report, out = sweep
    on_disk = json.loads((out / "montecarlo.json").read_text())
    assert on_disk == report
    assert set(report["masses"]) == {"200", "300", "520"}
    assert set(report["timing_s"]) == {"design", "compile", "simulate", "total"}
    assert report["settings"]["runs_per_mass"] == 3 and report["settings"]["devices"] == len(jax.devices())
    assert report["design"]["status"] == "converged"
    runs = _chunks(out)
    for i, mass in enumerate(("200", "300", "520")):
        stats = metrics.summary_statistics(runs["position_error_m"][3 * i:3 * i + 3])
        assert report["masses"][mass]["position_error_m"]["mean"] == stats.mean
        assert report["masses"][mass]["theta1_error_deg"]["std"] == pytest.approx(
            np.std(runs["theta1_error_deg"][3 * i:3 * i + 3]), rel=1e-12)
        counts = report["masses"][mass]["counts"]
        assert sum(counts[k] for k in ("stable", "offset", "marginal", "unstable")) == 3
    lines = (out / "montecarlo_runs.csv").read_text().splitlines()
    assert len(lines) == 1 + config.num_runs and lines[0].startswith("run_index,payload_mass_kg,run,")
    assert (out / "figure12.png").stat().st_size > 10_000
    table = mc.table6_markdown(report)
    rows = [line for line in table.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert [row.split("|")[1].strip() for row in rows] == ["200", "300"]
    assert "0.042 ± 0.007" in table and "robust mode, 3 runs per mass" in table


def test_same_seed_is_bit_identical(config, sweep, tmp_path):
    _, out = sweep
    mc.run_sweep(config, tmp_path)
    first, second = _chunks(out), _chunks(tmp_path)
    for key in FIELDS:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)


def test_diverged_run_is_flagged_and_isolated(config, design):
    states, masses = mc.initial_states(config)[:4], mc.run_masses(config)[:4]
    clean = mc.evaluate_runs(config, states, masses, design=design)
    states[1, 10] = 1e4  # theta1 rate, rad/s: the integration blows up
    mixed = mc.evaluate_runs(config, states, masses, design=design)
    np.testing.assert_array_equal(mixed["diverged"], [False, True, False, False])
    assert np.isnan(mixed["position_error_m"][1])
    keep = [0, 2, 3]
    for key in FIELDS:
        np.testing.assert_allclose(mixed[key][keep], clean[key][keep], rtol=1e-10, atol=1e-10, err_msg=key)
    row = mc.summarise(mc.SweepConfig(**SMALL | dict(masses=(200.0, 300.0), runs_per_mass=2)), mixed)["200"]
    assert row["counts"]["diverged"] == 1 and row["position_error_m"]["excluded"] == 1
    assert row["position_error_m"]["mean"] == clean["position_error_m"][0]


class _Interrupt(Exception):
    pass


def _interrupt_after_first(chunk):
    raise _Interrupt(chunk)


def test_interrupt_and_resume_lose_nothing(config, sweep, tmp_path):
    report, _ = sweep
    with pytest.raises(_Interrupt):
        mc.run_sweep(config, tmp_path, after_chunk=_interrupt_after_first)
    assert [f.name for f in sorted((tmp_path / "chunks").iterdir())] == ["chunk_0000.npz"]
    assert not (tmp_path / "montecarlo.json").exists()
    first = np.load(tmp_path / "chunks" / "chunk_0000.npz")["position_error_m"].copy()
    resumed = mc.run_sweep(config, tmp_path)
    assert resumed["timing_s"]["design"] == 0.0  # the design came back from design.npz
    strip = lambda r: {k: v for k, v in r.items() if k not in ("timing_s", "provenance")}  # noqa: E731
    assert strip(resumed) == strip(report)
    np.testing.assert_array_equal(np.load(tmp_path / "chunks" / "chunk_0000.npz")["position_error_m"], first)
    # A deleted chunk is recomputed; a chunk from other settings is not trusted.
    (tmp_path / "chunks" / "chunk_0001.npz").unlink()
    shutil.copy(tmp_path / "chunks" / "chunk_0000.npz", tmp_path / "chunks" / "chunk_0002.npz")
    assert strip(mc.run_sweep(config, tmp_path)) == strip(report)
    other = mc.SweepConfig(**SMALL | dict(seed=5))
    assert mc.settings_hash(other, np.float64) != mc.settings_hash(config, np.float64)
    # A new verdict threshold re-classifies the stored runs without recomputing them.
    strict = mc.SweepConfig(**SMALL | dict(verdict=mc.VerdictThresholds(marginal_position_error_m=1e-9)))
    assert mc.settings_hash(strict, np.float64) == mc.settings_hash(config, np.float64)
    reclassified = mc.run_sweep(strict, tmp_path)
    assert reclassified["timing_s"]["simulate"] == 0.0
    assert all(row["counts"]["stable"] == 0 for row in reclassified["masses"].values())


def test_two_cpu_devices_match_one(config, sweep, tmp_path):
    """A fresh process with 2 CPU devices reuses the design file and must reproduce the 1-device runs."""
    report, out = sweep
    shutil.copytree(out, tmp_path / "two")
    shutil.rmtree(tmp_path / "two" / "chunks")
    script = textwrap.dedent(f"""
        import jax
        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_num_cpu_devices", 2)
        from duhsls_jax.studies import montecarlo as mc
        from duhsls_jax.studies.montecarlo import batch as sweep_batch
        report = mc.run_sweep(mc.SweepConfig(**{SMALL!r}), {str(tmp_path / "two")!r})
        assert report["settings"]["devices"] == 2, report["settings"]["devices"]
        # No collective in the sharded program: a device that finishes first
        # must not wait for the other inside XLA (its CPU runtime aborts after 40 s).
        programs = [compiled.as_text() for compiled in sweep_batch.COMPILED_BATCHES.values()]
        collectives = ("all-gather", "all-reduce", "all-to-all", "collective-permute")
        assert programs and not any(op in text for text in programs for op in collectives)
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    one, two = _chunks(out), _chunks(tmp_path / "two")
    _assert_runs_close(two, {k: one[k] for k in FIELDS})
    np.testing.assert_array_equal(two["diverged"], one["diverged"])


def test_runs_are_dealt_round_robin_over_devices():
    np.testing.assert_array_equal(sweep_batch.device_order(6, 2), [0, 2, 4, 1, 3, 5])
    np.testing.assert_array_equal(sweep_batch.device_order(4, 1), np.arange(4))
    # Each device's block (contiguous in the sharded batch) holds every mass of a mass-ordered chunk.
    masses = np.repeat([500.0, 510.0, 520.0, 530.0], 2)
    blocks = masses[sweep_batch.device_order(8, 2)].reshape(2, 4)
    assert all(sorted(set(block)) == [500.0, 510.0, 520.0, 530.0] for block in blocks)


def test_cli_entry_point(tmp_path, capsys):
    argv = ["montecarlo", "--masses", "300", "--runs-per-mass", "4", "--duration", "2", "--ts", "0.05",
            "--design-init", "hover", "--chunk-size", "4", "--tolerance", "1e-9", "--out", str(tmp_path)]
    args = cli.build_parser().parse_args(argv)
    assert args.devices == 2 and args.mode == "robust"
    assert cli.main(argv) == 0
    report = json.loads((tmp_path / "montecarlo.json").read_text())
    assert report["masses"]["300"]["runs"] == 4
    assert "| 300 |" in capsys.readouterr().out


# The redesign mode (warm-started from the per-mass designs, against cold starts and a Python loop,
# vmapped batches, infeasible payloads, resume) is tested in tests/test_permass.py, on that file's designs.


def test_redesign_solves_on_one_core_each_linearise_in_short_chunks():
    # A sharded CPU sweep gives each solve one core, where 256-step chunks are fastest; a solve
    # with the whole machine (one device) or an accelerator keeps the default.
    config = mc.SweepConfig(**SMALL)
    cpu, gpu = argparse.Namespace(platform="cpu"), argparse.Namespace(platform="gpu")
    default = ilqr.ILQRConfig().linearize_chunk
    assert default == 1024
    assert config.solver().linearize_chunk == default
    assert config.solver([cpu]).linearize_chunk == default
    assert config.solver([cpu, cpu]).linearize_chunk == 256
    assert config.solver([gpu, gpu]).linearize_chunk == default
    assert config.solver().tolerance == config.tolerance
    assert config.solver(tolerance=1e-5).tolerance == 1e-5
    for bad in (dict(redesign_batch_size=0), dict(redesign_init="cold"), dict(redesign_tolerance=0.0)):
        with pytest.raises(ValueError):
            dataclasses.replace(config, **bad)
