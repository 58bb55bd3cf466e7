"""Per-mass designs and the sweeps built on them: the per-mass mode (continuation = cold solve, chains,
infeasible masses, verdict rules, resume, changed settings) and the redesign mode warm-started from them."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import Crash, crash_after

from duhsls_jax import cli
from duhsls_jax.control import ilqr
from duhsls_jax.model.params import Params, max_payload
from duhsls_jax.model.simulation import simulate
from duhsls_jax.studies import montecarlo as mc
from duhsls_jax.studies import run_folder
from duhsls_jax.studies.montecarlo import config as sweep_config
from duhsls_jax.studies.montecarlo.permass import chain_plan, design_index

# 2 s at Ts = 0.05 s (40 steps); 540 kg is above the 526.5 kg hover limit. A tight stopping tolerance
# makes "the same optimum" sharp: at the default 1e-6 each solve stops within a few 1e-6 of J (measured
# 1e-6 and 2e-6 apart for 210 and 220 kg), at 1e-9 within 1e-9.
SMALL = dict(masses=(200.0, 210.0, 220.0, 540.0), runs_per_mass=2, duration=2.0, ts=0.05, chunk_size=4,
             marginal_window_s=0.5, mode="per-mass", tolerance=1e-9)
# The redesign mode on the same grid and designs (the designs' compiled solve is shared), its per-run
# solves stopped at 1e-9 too.
REDESIGN = SMALL | dict(mode="redesign", redesign_tolerance=1e-9)
FIELDS = mc.RunMetrics._fields


@pytest.fixture(scope="module")
def config():
    return mc.SweepConfig(**SMALL)


@pytest.fixture(scope="module")
def designs(config):
    return mc.solve_designs(config)


@pytest.fixture(scope="module")
def sweep(config, tmp_path_factory):
    out = tmp_path_factory.mktemp("permass")
    return mc.run_sweep(config, out), out


def _chunks(out):
    loaded = [dict(np.load(f)) for f in sorted((out / "chunks").glob("chunk_*.npz"))]
    return {k: np.concatenate([c[k] for c in loaded]) for k in FIELDS}


def _strip(value):
    """The report without what records the run, not its results: seconds (keys ending in _s), provenance."""
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if not k.endswith("_s") and k != "provenance"}
    return value


def test_continuation_equals_cold_solve_in_fewer_iterations(config, designs):
    solved, records, _ = designs
    assert [r["payload_mass_kg"] for r in records] == [200.0, 210.0, 220.0, 540.0]
    # Two chains (the default) from the middle feasible mass: 210 kg cold, 200 and 220 kg from it.
    assert [r["warm_started"] for r in records] == [True, False, True, False]
    np.testing.assert_array_equal(solved.masses, [200.0, 210.0, 220.0])
    keep = [0, 1, 4, 5]  # the 200 and 220 kg runs
    states, masses = mc.initial_states(config)[keep], mc.run_masses(config)[keep]
    swapped = solved
    for i, mass in ((0, 200.0), (2, 220.0)):
        cold, cold_records, compile_s = mc.solve_designs(dataclasses.replace(config, masses=(mass,)))
        assert compile_s == 0.0  # same shapes and solver: the compiled solve is reused
        (cold_record,) = cold_records
        assert records[i]["status"] == cold_record["status"] == "converged"
        assert records[i]["cost"] == pytest.approx(cold_record["cost"], rel=1e-8)
        assert records[i]["iterations"] < cold_record["iterations"]
        swapped = swapped._replace(solutions=jax.tree.map(lambda a, b: a.at[i].set(b[0]), swapped.solutions,
                                                          cold.solutions))
    # The optimum is flat: costs 1e-9 apart leave the flown loads 0.2 mm and the largest angles
    # 0.003 deg apart (measured).
    warm_runs = mc.evaluate_runs(config, states, masses, design=solved)
    cold_runs = mc.evaluate_runs(config, states, masses, design=swapped)
    tolerances = dict(position_error_m=1e-3, theta1_error_deg=1e-2, max_angle_deg=1e-2, max_thrust_N=1.0)
    for key, atol in tolerances.items():
        np.testing.assert_allclose(warm_runs[key], cold_runs[key], rtol=0.0, atol=atol, err_msg=key)


def test_chains_leave_the_middle_mass_and_agree_with_one_chain(config, designs):
    assert chain_plan([200.0, 210.0, 220.0, 230.0, 240.0]) == (220.0, ((210.0, 200.0), (230.0, 240.0)))
    assert chain_plan([200.0, 210.0, 220.0], chains=1) == (200.0, ((210.0, 220.0),))
    assert chain_plan([200.0, 210.0]) == (200.0, ((210.0,),)) and chain_plan([300.0]) == (300.0, ())
    solved, records, _ = designs
    # One chain from the lightest (the plain continuation): the same optima, in mass order.
    one, one_records, _ = mc.solve_designs(dataclasses.replace(config, design_chains=1))
    assert [r["warm_started"] for r in one_records] == [False, True, True, False]
    for two, single in zip(records[:3], one_records[:3]):
        assert two["status"] == single["status"] == "converged"
        assert two["cost"] == pytest.approx(single["cost"], rel=1e-8)
    # Two chains in two threads (here both on this process's one device) give exactly the
    # designs of the chains one after the other.
    device = jax.local_devices()[0]
    threaded, threaded_records, compile_s = mc.solve_designs(config, devices=[device, device])
    assert compile_s == 0.0
    for name in ilqr.ILQRSolution._fields:
        np.testing.assert_array_equal(getattr(threaded.solutions, name), getattr(solved.solutions, name))
    assert [r["iterations"] for r in threaded_records] == [r["iterations"] for r in records]
    with pytest.raises(ValueError, match="design_chains"):
        dataclasses.replace(config, design_chains=3)


def test_runs_fly_their_mass_design_like_a_python_loop(config, designs, sweep):
    solved, _, _ = designs
    runs = _chunks(sweep[1])
    states, masses = mc.initial_states(config), mc.run_masses(config)
    for i, design_mass in ((0, 200.0), (5, 220.0), (7, 220.0)):  # run 7: 540 kg, flown by the 220 kg design
        solution = jax.tree.map(lambda a: a[int(np.flatnonzero(solved.masses == design_mass)[0])],
                                solved.solutions)
        params = Params(m3=float(masses[i]))
        run = simulate(ilqr.ilqr_policy(solution), jnp.asarray(states[i]), params, steps=config.steps,
                       dt=config.ts)
        s = np.asarray(run.states)
        assert runs["position_error_m"][i] == pytest.approx(math.hypot(s[-1, 0] - 15.0, s[-1, 1] - 5.0),
                                                            rel=1e-10)
        assert runs["theta1_error_deg"][i] == pytest.approx(math.degrees(abs(s[-1, 3])), rel=1e-10)
    np.testing.assert_array_equal(design_index(solved.masses, 540.0), 2)
    np.testing.assert_array_equal(design_index(solved.masses, 210.0), 1)


def test_infeasible_mass_is_not_solved_and_reported(config, designs, sweep):
    solved, records, _ = designs
    heavy = records[-1]
    assert float(max_payload(config.params)) < 540.0
    assert heavy["status"] == "infeasible" and heavy["status_code"] == ilqr.SolverStatus.INFEASIBLE == 4
    assert "526.5 kg" in heavy["reason"] and heavy["design_mass_kg"] == 220.0
    assert (heavy["iterations"], heavy["cost"], heavy["solve_s"]) == (0, None, 0.0)  # no solve
    assert 540.0 not in np.asarray(solved.masses)
    assert mc.infeasibility(Params(m3=526.0)) is None
    with pytest.raises(ValueError, match="no design to fly"):
        mc.solve_designs(dataclasses.replace(config, masses=(540.0,)))
    report, out = sweep
    row = report["masses"]["540"]
    assert row["design"]["status"] == "infeasible" and row["design"]["reason"] == heavy["reason"]
    assert row["design_mass_kg"] == 220.0 and row["counts"]["diverged"] == 0
    for key in ("position_error_m", "theta1_error_deg"):
        assert all(v is not None for v in row[key].values())
    assert None not in row["max_thrust_N"].values()
    assert report["design"]["statuses"] == {"converged": 3, "infeasible": 1}
    assert report["design"]["infeasible_masses_kg"] == [540.0] and report["design"]["warm_started"] == 2
    assert "540 kg: infeasible" in (out / "table6.md").read_text()
    rows = [line.split(",") for line in (out / "montecarlo_runs.csv").read_text().splitlines()]
    column = rows[0].index("design_mass_kg")
    assert [r[column] for r in rows[1:] if r[1] == "540"] == ["220", "220"]
    assert not any("nan" in line for line in (out / "montecarlo_runs.csv").read_text().splitlines())


def _made_runs(error, theta1, angle, saturation, diverged=False):
    return dict(position_error_m=np.array(error, float), theta1_error_deg=np.array(theta1, float),
                max_angle_deg=np.array(angle, float), saturation_fraction=np.array(saturation, float),
                diverged=np.array(diverged, bool), max_thrust_N=np.full((len(error), 2), 5000.0),
                converged=np.ones(len(error), bool), saturated=np.zeros(len(error), bool),
                min_tension_N=np.full(len(error), 1400.0), replan_fallbacks=np.zeros(len(error), int))


def test_verdict_rules_on_made_runs(config):
    cases = {  # name: (e_p m, theta1 deg, largest angle deg, saturation share, diverged)
        "settled": (0.1, 0.5, 20.0, 0.0, False), "position_offset": (0.6, 0.5, 20.0, 0.0, False),
        "angle_offset": (0.1, 2.5, 20.0, 0.0, False), "saturated": (0.1, 0.5, 20.0, 0.2, False),
        "swung": (0.6, 0.5, 70.0, 0.0, False), "tumbled": (0.1, 0.5, 95.0, 0.0, False),
        "lost": (25.0, 0.5, 20.0, 0.0, False), "diverged": (math.nan, math.nan, math.nan, 0.0, True),
    }
    runs = _made_runs(*zip(*cases.values()))
    names = [mc.RULES[r][0] for r in mc.verdict_rules(config, runs)]
    assert names == list(cases)
    assert [mc.VERDICTS[v] for v in mc.classify_runs(config, runs)] == [
        "stable", "offset", "offset", "marginally stable", "marginally stable", "unstable", "unstable",
        "unstable"]
    assert mc.VERDICTS == ("stable", "offset", "marginally stable", "unstable", "model invalid")
    # A mass's verdict is its worst run's, and the report names the rule that gave it.
    one = dataclasses.replace(config, masses=(300.0,), runs_per_mass=2)
    two = _made_runs([0.1, 0.7], [0.5, 0.5], [20.0, 20.0], [0.0, 0.0], [False, False])
    row = mc.summarise(one, two)["300"]
    assert (row["status"], row["verdict_rule"]) == ("offset", "position_offset")
    assert row["rules"] == {"position_offset": 1, "settled": 1} and row["counts"]["offset"] == 1
    # The thresholds re-classify stored metrics: they stay out of the settings hash.
    loose = dataclasses.replace(one, verdict=mc.VerdictThresholds(settled_position_error_m=1.0,
                                                                  settled_angle_error_deg=5.0))
    assert mc.settings_hash(loose, np.float64) == mc.settings_hash(one, np.float64)
    assert mc.summarise(loose, two)["300"]["status"] == "stable"
    with pytest.raises(ValueError, match="settled_position_error_m"):
        mc.VerdictThresholds(settled_position_error_m=0.0)


class _Interrupt(Exception):
    pass


def _interrupt_after_first(chunk):
    raise _Interrupt(chunk)


def _interrupted_after_one_chunk(config, out):
    """Run the sweep into `out`, stopped after its first chunk; check what it left."""
    with pytest.raises(_Interrupt):
        mc.run_sweep(config, out, after_chunk=_interrupt_after_first)
    assert [f.name for f in (out / "chunks").iterdir()] == ["chunk_0000.npz"]
    assert (out / "designs.npz").exists() and not (out / "montecarlo.json").exists()


def test_interrupt_and_resume_give_the_same_report(config, sweep, tmp_path):
    report, _ = sweep
    _interrupted_after_one_chunk(config, tmp_path)
    resumed = mc.run_sweep(config, tmp_path)
    assert resumed["timing_s"]["design"] == resumed["timing_s"]["design_compile"] == 0.0  # from designs.npz
    assert _strip(resumed) == _strip(report)
    assert json.loads((tmp_path / "montecarlo.json").read_text()) == resumed


def test_a_sweep_killed_between_any_two_writes_resumes_to_the_same_report(config, sweep, tmp_path):
    report, _ = sweep

    def locked(chunk):  # the folder is the sweep's while it runs
        with pytest.raises(ValueError, match="is in use by another run"):
            run_folder.lock(out).__enter__()

    writes = 0
    while True:  # designs.npz, the chunks, then the report's files
        out = tmp_path / f"crash_{writes}"
        with crash_after(writes) as written:
            try:
                mc.run_sweep(config, out, after_chunk=locked)
                break
            except Crash:
                assert written() == writes
        resumed = mc.run_sweep(config, out)
        assert _strip(resumed) == _strip(report)
        assert json.loads((out / "montecarlo.json").read_text()) == resumed
        assert not list(out.rglob("*.partial"))
        writes += 1
    assert writes == 7


def _copy_chunks_and_designs(source, target):
    (target / "chunks").mkdir()
    for f in (source / "chunks").iterdir():
        (target / "chunks" / f.name).write_bytes(f.read_bytes())
    (target / "designs.npz").write_bytes((source / "designs.npz").read_bytes())


def test_changed_setting_is_recomputed_not_mixed(config, sweep, tmp_path):
    _, out = sweep
    _copy_chunks_and_designs(out, tmp_path)  # start from the finished sweep's files
    other = dataclasses.replace(config, seed=1)
    assert mc.settings_hash(other, np.float64) != mc.settings_hash(config, np.float64)
    with pytest.raises(ValueError, match=r"holds a sweep with other settings \(files of another sweep: "
                                         r"chunks/chunk_0000.npz.*--overwrite"):
        mc.run_sweep(other, tmp_path)
    (tmp_path / "montecarlo.json").write_bytes((out / "montecarlo.json").read_bytes())
    with pytest.raises(ValueError, match=r"other settings \(differing: seed\)"):
        mc.run_sweep(other, tmp_path)
    rerun = mc.run_sweep(other, tmp_path, overwrite=True)
    assert rerun["timing_s"]["simulate"] > 0.0 and rerun["timing_s"]["design"] > 0.0
    fresh = mc.run_sweep(other, tmp_path / "fresh")
    assert _strip(rerun) == _strip(fresh)
    assert not np.array_equal(_chunks(tmp_path)["position_error_m"], _chunks(out)["position_error_m"])
    for f in (tmp_path / "chunks").glob("*.npz"):
        assert str(np.load(f)["settings_hash"]) == rerun["settings"]["settings_hash"]


def test_corrupt_chunk_is_named_and_recomputed_only_when_asked(config, sweep, tmp_path):
    report, out = sweep
    _copy_chunks_and_designs(out, tmp_path)
    damaged = tmp_path / "chunks" / "chunk_0001.npz"
    damaged.write_bytes(damaged.read_bytes()[:200])  # truncated
    with pytest.raises(ValueError, match=r"chunk_0001.npz is corrupt .*--recompute-corrupt"):
        mc.run_sweep(config, tmp_path)
    again = mc.run_sweep(config, tmp_path, recompute_corrupt=True)
    assert _strip(again) == _strip(report)


def test_cli_offers_the_mode():
    assert "per-mass" in mc.MODES
    args = cli.build_parser().parse_args(["montecarlo", "--mode", "per-mass", "--out", "unused"])
    assert args.mode == "per-mass"


# The redesign mode: every run solves its own problem, from its mass's per-mass design.


@pytest.fixture(scope="module")
def redesign_config():
    return mc.SweepConfig(**REDESIGN)


@pytest.fixture(scope="module")
def redesign_sweep(redesign_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("redesign")
    return mc.run_sweep(redesign_config, out), out


@pytest.fixture(scope="module")
def loop_solves(redesign_config, designs):
    """The feasible runs (0-5) solved one by one, as a Python loop would: from their mass's design (warm)
    and from their own LQR guess (cold), with the sweep's solver settings."""
    solved = designs[0]
    solver = redesign_config.solver(tolerance=redesign_config.redesign_tolerance)
    lqr_guess = jax.jit(ilqr.initial_guess, static_argnames=("method", "config"))
    states, masses = mc.initial_states(redesign_config), mc.run_masses(redesign_config)
    warm, cold = [], []
    for x0, mass in zip(states[:6], masses[:6]):
        design = jax.tree.map(lambda a: a[int(np.flatnonzero(np.asarray(solved.masses) == mass)[0])],
                              solved.solutions)
        problem = sweep_config.run_problem(redesign_config, Params(m3=float(mass)), jnp.asarray(x0))
        guess = ilqr.InitialGuess.from_solution(design)
        warm.append(ilqr.solve(problem, guess, solver))
        cold.append(ilqr.solve(problem, lqr_guess(problem, "lqr", solver), solver))
    return warm, cold


def _flown(config, solutions, first=0):
    """Terminal e_p (m) and |theta1| (deg) of runs first, first + 1, ... flown with these laws."""
    states, masses = mc.initial_states(config), mc.run_masses(config)
    rows = []
    for i, solution in enumerate(solutions, start=first):
        run = simulate(ilqr.ilqr_policy(solution), jnp.asarray(states[i]), Params(m3=float(masses[i])),
                       steps=config.steps, dt=config.ts)
        s = np.asarray(run.states)
        rows.append((math.hypot(s[-1, 0] - 15.0, s[-1, 1] - 5.0), math.degrees(abs(s[-1, 3]))))
    return np.array(rows)


def test_redesign_solves_each_run_from_its_mass_design_like_a_python_loop(redesign_config, designs,
                                                                         redesign_sweep, loop_solves):
    solved, _, _ = designs
    report, out = redesign_sweep
    runs = _chunks(out)
    np.testing.assert_array_equal(np.load(out / "designs.npz")["masses"], solved.masses)
    warm, _ = loop_solves
    assert all(w.solver_status == ilqr.SolverStatus.CONVERGED for w in warm)
    np.testing.assert_array_equal(runs["solver_iterations"][:6], [int(w.iterations) for w in warm])
    flown = _flown(redesign_config, warm)
    np.testing.assert_allclose(runs["position_error_m"][:6], flown[:, 0], rtol=1e-9)
    np.testing.assert_allclose(runs["theta1_error_deg"][:6], flown[:, 1], rtol=1e-9)
    assert report["design"]["statuses"] == {"converged": 3, "infeasible": 1}
    assert report["settings"]["redesign_init"] == "design"
    row = report["masses"]["210"]
    assert row["design_mass_kg"] == 210.0 and row["solves"]["solved"] == 2
    rows = [line.split(",") for line in (out / "montecarlo_runs.csv").read_text().splitlines()]
    status = rows[0].index("solver_status")
    assert [r[status] for r in rows[1:]] == ["converged"] * 6 + ["infeasible"] * 2


def test_redesign_warm_start_equals_cold_in_fewer_iterations(redesign_config, loop_solves):
    warm, cold = loop_solves
    both = [i for i, c in enumerate(cold) if c.solver_status == ilqr.SolverStatus.CONVERGED]
    assert len(both) >= 5  # of the 6 feasible runs (a cold one may stop at the cap)
    # Both are optima of the same problem, stopped at a relative decrease of 1e-9: measured 1e-9 of J,
    # 2e-6 m, 1.3e-5 deg apart (the cold solves' own spread from starts 1e-9 m apart: 2e-8 m).
    for i in both:
        assert float(warm[i].cost) == pytest.approx(float(cold[i].cost), rel=1e-7)
    flown_warm, flown_cold = _flown(redesign_config, warm), _flown(redesign_config, cold)
    np.testing.assert_allclose(flown_warm[both, 0], flown_cold[both, 0], rtol=0.0, atol=1e-4)
    np.testing.assert_allclose(flown_warm[both, 1], flown_cold[both, 1], rtol=0.0, atol=1e-3)
    warm_iterations = np.array([int(w.iterations) for w in warm])
    cold_iterations = np.array([int(c.iterations) for c in cold])
    assert np.all(warm_iterations < cold_iterations)
    assert warm_iterations.sum() < 0.8 * cold_iterations.sum()


def test_redesign_infeasible_masses_cost_no_solve(redesign_sweep, sweep):
    report, out = redesign_sweep
    warm, flown = _chunks(out), _chunks(sweep[1])
    heavy = slice(6, 8)  # the 540 kg runs
    np.testing.assert_array_equal(warm["solver_status"][heavy], ilqr.SolverStatus.INFEASIBLE)
    np.testing.assert_array_equal(warm["solver_iterations"][heavy], 0)
    assert not np.any(warm["converged"][heavy])
    # They fly the heaviest feasible (220 kg) design, exactly as the per-mass mode flies them.
    for key in ("position_error_m", "theta1_error_deg", "max_angle_deg", "max_thrust_N"):
        np.testing.assert_allclose(warm[key][heavy], flown[key][heavy], rtol=1e-12, atol=1e-12, err_msg=key)
    row = report["masses"]["540"]
    assert row["design"]["status"] == "infeasible" and row["design_mass_kg"] == 220.0
    none = {"mean": None, "median": None, "max": None, "total": 0, "at_cap": 0}
    assert row["solves"] == {"runs": 2, "solved": 0, "not_solved": 2, "statuses": {"infeasible": 2},
                             "iterations": none}
    assert report["solves"]["solved"] == 6 and report["solves"]["not_solved"] == 2
    assert report["solves"]["iterations"]["at_cap"] == 0
    assert "540 kg: infeasible" in (out / "table6.md").read_text()


@pytest.mark.extended
def test_redesign_cold_vmapped_batches_equal_the_loop(redesign_config, designs, redesign_sweep, loop_solves):
    """Cold solves vmapped two at a time equal the loop's cold solves; an infeasible run vmapped beside a
    feasible one costs no iteration and flies the design, as one by one."""
    runs = _chunks(redesign_sweep[1])
    config = dataclasses.replace(redesign_config, redesign_init="lqr", redesign_batch_size=2)
    pick = [4, 6, 5, 7]  # (220 kg, 540 kg) twice: no remainder batch, so one vmapped solve to compile
    vmapped = mc.evaluate_runs(config, mc.initial_states(config)[pick], mc.run_masses(config)[pick],
                               design=designs[0])
    _, cold = loop_solves
    feasible, heavy = [0, 2], [1, 3]
    expected = cold[4:6]
    iterations = [int(c.iterations) for c in expected]
    np.testing.assert_array_equal(vmapped["solver_iterations"][feasible], iterations,
                                  err_msg="iterations")
    np.testing.assert_array_equal(vmapped["solver_status"][feasible], [int(c.status) for c in expected])
    flown = _flown(config, expected, first=4)
    np.testing.assert_allclose(vmapped["position_error_m"][feasible], flown[:, 0], rtol=1e-9)
    np.testing.assert_array_equal(vmapped["solver_status"][heavy], ilqr.SolverStatus.INFEASIBLE)
    np.testing.assert_array_equal(vmapped["solver_iterations"][heavy], 0)
    for name in FIELDS:
        np.testing.assert_allclose(np.asarray(vmapped[name][heavy], float),
                                   np.asarray(runs[name][6:8], float), rtol=1e-12, atol=1e-12, err_msg=name)


def test_redesign_interrupt_and_resume(redesign_config, redesign_sweep, tmp_path):
    report, _ = redesign_sweep
    _interrupted_after_one_chunk(redesign_config, tmp_path)
    first = np.load(tmp_path / "chunks" / "chunk_0000.npz")["solver_iterations"].copy()
    resumed = mc.run_sweep(redesign_config, tmp_path)
    assert resumed["timing_s"]["design"] == resumed["timing_s"]["design_compile"] == 0.0  # from designs.npz
    assert _strip(resumed) == _strip(report)
    np.testing.assert_array_equal(np.load(tmp_path / "chunks" / "chunk_0000.npz")["solver_iterations"], first)
    # Another redesign tolerance changes the runs (and the hash), not the shape of the outputs.
    assert mc.settings_hash(dataclasses.replace(redesign_config, redesign_tolerance=1e-6), np.float64) != \
        mc.settings_hash(redesign_config, np.float64)
