"""Our solver beside diffilqrax on the same unconstrained problems, in the same run (section "peers").

diffilqrax runs in a subprocess (`baselines.diffilqrax_peer.PeerProcess`:
importing it switches JAX to float64 process-wide), on our RK4 step, our
cost, our initial state and the controls of our LQR guess; it has no
control limits, so both solve the scenario without limits (bounds -inf and
+inf: `ILQRConfig(enforce_limits=False)` alone would leave our rollouts
clipping the controls). Everything is float64. For each scenario and
horizon:

- compile times apart (lowering + XLA, each program);
- one iteration and a whole solve, timed in rounds that alternate between
  the two processes (each process idles while the other runs): ours is one
  `ilqr.iteration` from the LQR guess (jitted), diffilqrax's is
  `ilqr_solver(max_iter=2)` minus `ilqr_solver(max_iter=1)` (medians: its
  second iteration; `max_iter=0` does not trace), its
  whole solve `ilqr_solver(max_iter=200)` (its kkt_tol of 1e-10 is not met,
  so it runs to the cap); ours is `solve_unchecked` with the default settings;
- the Gauss-Newton variant of ours (`control_curvature=False,
  stationarity_check=False`, tolerance 1e-12, up to 1000 iterations), one
  solve, for the minimum it reaches;
- stationarity: diffilqrax's own measures (max |hu| of its unregularised
  backward pass, max |dL/dU|) at every iterate of every solver (ours stepped
  one `ilqr.iteration` at a time, the Gauss-Newton run sampled), and the
  iterations each needs to reach a common level;
- the final costs side by side, each trajectory's cost also by our
  `ilqr.trajectory_cost`.

`bench_peer_gradients`: dL/dtheta, L = Ts sum |x_k - r_k|^2 of the optimal
trajectory, theta the diagonals of Q, R, F and the initial state, by our
`ilqr.design(..., gradient="implicit")` and by diffilqrax's `dilqr` (exact
and Gauss-Newton Hessians), each against central differences of its own
solver's L, along seeded directions (`diffilqrax_peer.gradient_directions`).
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from duhsls_jax import ilqr
from duhsls_jax.model.geometry import THRUST_ANGLES

from .baselines import diffilqrax_peer as peer
from .common import summary

TS = peer.TS
HU_LEVELS = (1e3, 1e2, 1e1, 1.0, 1e-1, 1e-2, 1e-3, 1e-4, 1e-6)


def gauss_newton_config(max_iterations: int = 1000) -> ilqr.ILQRConfig:
    return ilqr.ILQRConfig.gauss_newton(ts=TS, enforce_limits=False, tolerance=1e-12,
                                        max_iterations=max_iterations)


def _solution_record(solution, solve_s=None) -> dict[str, Any]:
    record = {"cost": float(solution.cost), "initial_cost": float(solution.cost_history[0]),
              "iterations": int(solution.iterations), "rollouts": int(solution.rollouts),
              "status": ilqr.status_name(solution.status)}
    if solve_s is not None:
        record["solve_s"] = solve_s
    return record


def _stepped(problem, guess, config, stride: int = 1, step=None):
    """Our solver one jitted `ilqr.iteration` at a time: every `stride`-th accepted iterate (and the last).

    Returns a list of (attempts, states, controls, cost) of the kept
    iterates, the first being the initial rollout, and the final loop.
    `step`: the iteration compiled for `config` already (else jitted here).
    """
    step = step or jax.jit(lambda p, state: ilqr.iteration(config, p, state))
    loop = jax.block_until_ready(ilqr.initial_loop(problem, guess, config))
    kept = [(0, np.asarray(loop.states), np.asarray(loop.controls), float(loop.cost))]
    accepted = 0
    while not bool(loop.done):
        loop = jax.block_until_ready(step(problem, loop))
        if int(loop.accepted) > accepted:
            accepted = int(loop.accepted)
            if accepted % stride == 0 or bool(loop.done):
                kept.append((int(loop.attempt), np.asarray(loop.states), np.asarray(loop.controls),
                             float(loop.cost)))
    if kept[-1][0] != int(loop.attempt):
        kept.append((int(loop.attempt), np.asarray(loop.states), np.asarray(loop.controls), float(loop.cost)))
    return kept, loop


def _first_below(attempts, values, level):
    for a, v in zip(attempts, values):
        if v < level:
            return a
    return None


def _peer_stationarity(client, key, kept, workdir: Path, name: str) -> dict[str, Any]:
    path = workdir / f"{key}_{name}_iterates.npz"
    np.savez(path, states=np.stack([k[1] for k in kept]), controls=np.stack([k[2] for k in kept]))
    measured = client.call("stationarity", key=key, path=str(path))
    path.unlink()
    return {"iteration": [k[0] for k in kept], "cost": [k[3] for k in kept], **measured}


def bench_peers(horizons, scenario_names, rounds: int, repeats: int, max_iter: int = peer.MAX_ITER,
                gn_max_iterations: int = 1000, log=print) -> list[dict[str, Any]]:
    """The comparison for every scenario and horizon (module doc); a skipped record without diffilqrax."""
    if not peer.available():
        return [{"benchmark": "peers", "skipped": "diffilqrax is not installed: pip install -e '.[peers]'"}]
    records = []
    with tempfile.TemporaryDirectory() as tmp, peer.PeerProcess() as client:
        workdir = Path(tmp)
        for scenario in scenario_names:
            for n in horizons:
                records.append(_compare(client, workdir, scenario, n, rounds, repeats, max_iter,
                                        gn_max_iterations, log))
    return records


def _compare(client, workdir, scenario, n, rounds, repeats, max_iter, gn_max_iterations, log):
    key = f"{scenario}_{n}"
    jax.clear_caches()  # every compile time below is a compile, not a hit of the last problem's
    problem = peer.unconstrained_problem(scenario, n)
    config = ilqr.ILQRConfig(ts=TS, enforce_limits=False)
    guess = jax.block_until_ready(ilqr.initial_guess(problem, "lqr", config))
    controls_path = workdir / f"{key}_controls.npy"
    np.save(controls_path, np.asarray(guess.controls))

    # Ours: compile apart, then one run for the figures.
    loop = jax.block_until_ready(ilqr.initial_loop(problem, guess, config))
    start = time.perf_counter()
    iteration = jax.jit(lambda p, state: ilqr.iteration(config, p, state)).lower(problem, loop).compile()
    iteration_compile_s = time.perf_counter() - start
    start = time.perf_counter()
    solve = ilqr.solve_unchecked.lower(problem, guess, config).compile()
    solve_compile_s = time.perf_counter() - start
    jax.block_until_ready(iteration(problem, loop))
    solution = jax.block_until_ready(solve(problem, guess))
    ours = {"config": "ILQRConfig(ts=0.01, enforce_limits=False), the defaults otherwise",
            "compile_s": {"iteration": iteration_compile_s, "solve": solve_compile_s},
            **_solution_record(solution)}
    log(f"peers {key}: ours J = {ours['cost']:.7e} after {ours['iterations']} it. ({ours['status']}), "
        f"compile {solve_compile_s:.1f} s")

    # diffilqrax: compiled in its process.
    theirs = client.call("prepare", key=key, scenario=scenario, horizon=n, controls=str(controls_path),
                         max_iter=max_iter, ts=TS, programs=["solve", "iteration1", "iteration2"])
    log(f"peers {key}: diffilqrax J = {theirs['cost']:.7e} after {theirs['iterations']} it., "
        f"compile {sum(theirs['compile_s'].values()):.1f} s")

    # Interleaved rounds, the order alternating.
    samples = {"ours_iteration": [], "ours_solve": [], "iteration1": [], "iteration2": [], "solve": []}

    def run_ours():
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(iteration(problem, loop))
            samples["ours_iteration"].append(time.perf_counter() - start)
        start = time.perf_counter()
        jax.block_until_ready(solve(problem, guess))
        samples["ours_solve"].append(time.perf_counter() - start)

    def run_theirs():
        for program, count in (("iteration2", repeats), ("iteration1", repeats), ("solve", 1)):
            samples[program] += client.call("time", key=key, program=program, repeats=count)["samples_s"]

    for r in range(rounds):
        for run in ((run_ours, run_theirs) if r % 2 == 0 else (run_theirs, run_ours)):
            run()
    ours["iteration"] = summary(samples["ours_iteration"])
    ours["solve"] = summary(samples["ours_solve"])
    one, two = summary(samples["iteration1"]), summary(samples["iteration2"])
    theirs_timing = {
        "iteration_derived_median_s": two["median_s"] - one["median_s"],
        "iteration_derived": "median of ilqr_solver(max_iter=2) minus median of max_iter=1 (its second "
                             "iteration; max_iter=0 does not trace)",
        "solve_max_iter_1": one, "solve_max_iter_2": two, "solve": summary(samples["solve"]),
        "time_per_iteration_in_solve_s": summary(samples["solve"])["median_s"] / max(theirs["iterations"], 1),
    }
    log(f"peers {key}: one iteration ours {ours['iteration']['median_s'] * 1e3:.1f} ms, diffilqrax "
        f"{theirs_timing['iteration_derived_median_s'] * 1e3:.1f} ms; solve ours "
        f"{ours['solve']['median_s']:.2f} s, diffilqrax {theirs_timing['solve']['median_s']:.2f} s")

    # The Gauss-Newton variant: one solve, for the minimum it reaches.
    gn_config = gauss_newton_config(gn_max_iterations)
    start = time.perf_counter()
    gn_solve = ilqr.solve_unchecked.lower(problem, guess, gn_config).compile()
    gn_compile_s = time.perf_counter() - start
    start = time.perf_counter()
    gn_solution = jax.block_until_ready(gn_solve(problem, guess))
    gauss_newton = {"config": "ILQRConfig(ts=0.01, enforce_limits=False, control_curvature=False, "
                              "stationarity_check=False, tolerance=1e-12, "
                              f"max_iterations={gn_max_iterations})",
                    "compile_s": gn_compile_s, **_solution_record(gn_solution, time.perf_counter() - start)}
    log(f"peers {key}: ours Gauss-Newton J = {gauss_newton['cost']:.7e} after {gauss_newton['iterations']} "
        f"it. ({gauss_newton['status']}), {gauss_newton['solve_s']:.1f} s")

    # Stationarity of every iterate, by diffilqrax's measures.
    kept, last = _stepped(problem, guess, config, step=iteration)
    ours_history = _peer_stationarity(client, key, kept, workdir, "ours")
    # Stepped, the iteration is another compiled program than the solve's loop: other round-off,
    # which on this problem can end in another of its minima. Both are kept.
    ours_history["stepped_final"] = {"cost": float(last.cost), "attempts": int(last.attempt),
                                     "status": ilqr.status_name(last.status),
                                     "relative_difference_from_solve": float(last.cost) / ours["cost"] - 1}
    stride = max(1, gn_max_iterations // 100)
    gn_kept, gn_last = _stepped(problem, guess, gn_config, stride=stride)
    gn_history = _peer_stationarity(client, key, gn_kept, workdir, "gauss_newton")
    gn_history["stepped_final"] = {"cost": float(gn_last.cost), "attempts": int(gn_last.attempt),
                                   "status": ilqr.status_name(gn_last.status),
                                   "relative_difference_from_solve":
                                       float(gn_last.cost) / gauss_newton["cost"] - 1}
    gn_history["sampled_every_accepted"] = stride
    verbose = client.call("history", key=key)
    final = client.call("own_stationarity", key=key)
    theirs_history = {"iteration": list(range(len(verbose["hu_max_before"]) + 1)),
                      "hu_max": verbose["hu_max_before"] + [final["hu_max"]],
                      "dLdU_max": verbose["dLdU_max_before"] + [final["dLdU_max"]],
                      "cost": [theirs["initial_cost"]] + verbose["cost_after"],
                      # The verbose program is another compile than the timed one (its print: 13 digits).
                      "verbose_final": {"cost": verbose["cost_after"][-1] if verbose["cost_after"] else None,
                                        "relative_difference_from_solve": verbose["cost_after"][-1]
                                        / theirs["cost"] - 1 if verbose["cost_after"] else None},
                      "verbose_compile_s": verbose["compile_s"]}
    histories = {"ours": ours_history, "ours_gauss_newton": gn_history, "diffilqrax": theirs_history}
    common = max(h["hu_max"][-1] for h in histories.values())
    reach = {f"{level:g}": {name: _first_below(h["iteration"], h["hu_max"], level)
                            for name, h in histories.items()} for level in HU_LEVELS}
    reach_common = {name: _first_below(h["iteration"], h["hu_max"], common * (1 + 1e-12))
                    for name, h in histories.items()}
    solution_path = workdir / f"{key}_peer_solution.npz"
    client.call("save_solution", key=key, path=str(solution_path))
    with np.load(solution_path) as data:
        their_states, their_controls = jnp.asarray(data["states"]), jnp.asarray(data["controls"])
    solution_path.unlink()
    # The measures at the three solves' own ends (the stepped runs above may end elsewhere).
    ends = [(0, np.asarray(solution.states), np.asarray(solution.controls), ours["cost"]),
            (0, np.asarray(gn_solution.states), np.asarray(gn_solution.controls), gauss_newton["cost"]),
            (0, np.asarray(their_states), np.asarray(their_controls), theirs["cost"])]
    at_ends = _peer_stationarity(client, key, ends, workdir, "ends")
    names = ("ours", "ours_gauss_newton", "diffilqrax")
    minima = {
        "ours": ours["cost"], "ours_gauss_newton": gauss_newton["cost"], "diffilqrax": theirs["cost"],
        "diffilqrax_by_our_trajectory_cost": float(ilqr.trajectory_cost(problem, their_states,
                                                                        their_controls)),
        "final_hu_max": dict(zip(names, at_ends["hu_max"])),
        "final_dLdU_max": dict(zip(names, at_ends["dLdU_max"])),
        "final_predicted_decrease": dict(zip(names, at_ends["predicted_decrease"])),
        "thrust_angles": {name: _angles(u) for name, u in (
            ("ours", solution.controls), ("ours_gauss_newton", gn_solution.controls),
            ("diffilqrax", their_controls))},
        "max_control_difference_from_ours": {
            "ours_gauss_newton": float(jnp.max(jnp.abs(gn_solution.controls - solution.controls))),
            "diffilqrax": float(jnp.max(jnp.abs(their_controls - solution.controls)))},
    }
    log(f"peers {key}: minima ours {minima['ours']:.7e}, Gauss-Newton {minima['ours_gauss_newton']:.7e}, "
        f"diffilqrax {minima['diffilqrax']:.7e}; final max|hu| "
        + ", ".join(f"{k} {v:.2e}" for k, v in minima["final_hu_max"].items()))
    equal = _equal_cost(client, (key, scenario, n, controls_path), problem, guess, config, ours_history,
                        theirs_history, rounds, repeats)
    log(f"peers {key}: to J <= {equal['level']:.7e}: ours {equal['ours']['iterations']} it. "
        f"{equal['ours']['solve']['median_s']:.3f} s, diffilqrax {equal['diffilqrax']['iterations']} it. "
        f"{equal['diffilqrax']['solve']['median_s']:.2f} s")
    theirs_record = {k: v for k, v in theirs.items() if k != "cost_history"}
    return {
        "benchmark": "peers", "scenario": scenario, "horizon": n, "ts": TS, "dtype": "float64",
        "integrator": "rk4", "batch_size": 1, "control_limits": "none (bounds -inf, +inf) for both",
        "initial_controls": "our LQR guess's controls (ours flies its closed loop, diffilqrax replays "
                            "them open loop)",
        "rounds": rounds, "repeats_per_round": repeats,
        "ours": ours, "ours_gauss_newton": gauss_newton,
        "diffilqrax": {"version": client.info.get("diffilqrax_version"), **theirs_record, **theirs_timing},
        "stationarity": {"measure": "diffilqrax's: max_t |hu_t| of its unregularised (mu = 0) "
                                    "Gauss-Newton backward pass, and max |dL/dU| (open-loop adjoint), "
                                    "at each iterate; iteration = attempts so far",
                         "histories": histories, "iterations_to_hu_max_below": reach,
                         "common_level": common, "iterations_to_common_level": reach_common},
        "minima": minima,
        "equal_cost": equal,
    }


def _first_at_or_below(iterations, costs, level):
    return next((i for i, c in zip(iterations, costs) if c <= level), None)


def _equal_cost(client, peer_problem, problem, guess, config, ours_history, theirs_history, rounds, repeats):
    """Each solver timed to the worse of the two final costs: its solve capped where its history reaches it.

    The cap is the first iterate of its cost history at or below the level
    (ours counts attempts, as `ILQRConfig.max_iterations` does); each capped
    solve is compiled apart, timed in alternating rounds of `repeats` calls,
    and its final cost recorded, so that a reader sees it reached the level.
    """
    level = max(ours_history["cost"][-1], theirs_history["cost"][-1])
    k_ours = _first_at_or_below(ours_history["iteration"], ours_history["cost"], level)
    k_theirs = _first_at_or_below(theirs_history["iteration"], theirs_history["cost"], level)
    capped = dataclasses.replace(config, max_iterations=max(k_ours, 1))
    start = time.perf_counter()
    ours_solve = ilqr.solve_unchecked.lower(problem, guess, capped).compile()
    ours = {"iterations": k_ours, "compile_s": time.perf_counter() - start,
            "cost": float(jax.block_until_ready(ours_solve(problem, guess)).cost)}
    key, scenario, n, controls_path = peer_problem
    capped_key = f"{key}_to_level"
    prepared = client.call("prepare", key=capped_key, scenario=scenario, horizon=n,
                           controls=str(controls_path), max_iter=max(k_theirs, 1), ts=TS, programs=["solve"])
    theirs = {"iterations": k_theirs, "compile_s": prepared["compile_s"]["solve"], "cost": prepared["cost"]}
    samples = {"ours": [], "theirs": []}

    def run_ours():
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(ours_solve(problem, guess))
            samples["ours"].append(time.perf_counter() - start)

    def run_theirs():
        reply = client.call("time", key=capped_key, program="solve", repeats=repeats)
        samples["theirs"] += reply["samples_s"]

    for r in range(rounds):
        for run in ((run_ours, run_theirs) if r % 2 == 0 else (run_theirs, run_ours)):
            run()
    ours["solve"], theirs["solve"] = summary(samples["ours"]), summary(samples["theirs"])
    return {"level": level, "rule": "each solve capped at the first iterate of its own cost history at or "
                                    "below the worse of the two final costs, then timed",
            "ours": ours, "diffilqrax": theirs,
            "ratio_median": theirs["solve"]["median_s"] / ours["solve"]["median_s"]}


def _angles(controls) -> dict[str, Any]:
    """How far the unbounded thrust angles wander: the field is 2 pi periodic in them."""
    angles = np.abs(np.asarray(controls)[:, THRUST_ANGLES])
    return {"max_abs_rad": angles.max(axis=0).tolist(),
            "steps_beyond_pi": (angles > np.pi).sum(axis=0).tolist()}


def _ours_gradients(problem, guess, steps, seed: int = 0, tolerance: float = 1e-10,
                    fd_iterations: int = 100) -> dict[str, Any]:
    """dL/dtheta by `ilqr.design(gradient="implicit")` against central differences of our solve.

    The differences are taken twice: every solve warm-started at the
    nominal optimum (its closed loop), and every solve from the LQR guess.
    On these unconstrained problems, with their many minima, the second can
    jump to another minimum for a step of 1e-4; the first follows the
    minimum the gradient is taken at, which the gradient (also
    warm-started) describes. The solves of the differences run a fixed
    `fd_iterations` (tolerance 1e-15): with the usual relative stop a
    warm-started solve ends after a step or two, short of the moved optimum
    by an amount proportional to the step, a bias no step size reveals.
    """
    config = ilqr.ILQRConfig(ts=TS, enforce_limits=False, tolerance=tolerance, max_iterations=500)
    fd_config = ilqr.ILQRConfig(ts=TS, enforce_limits=False, tolerance=1e-15, max_iterations=fd_iterations)
    theta = peer.theta_of(problem)
    directions = peer.gradient_directions(problem, seed)

    def solved(th, initial):
        p = peer.with_theta(problem, th)
        solution = ilqr.solve_unchecked(p, initial, fd_config)
        return (peer.tracking_objective(p, solution.states), solution.status, solution.iterations,
                ilqr.InitialGuess.from_solution(solution))

    def designed(th, initial):
        p = peer.with_theta(problem, th)
        design = ilqr.design(p, config, gradient="implicit", initial=initial)
        return peer.tracking_objective(p, design.states), design.status

    record: dict[str, Any] = {
        "config": f"ILQRConfig(ts=0.01, enforce_limits=False, tolerance={tolerance:g}, max_iterations=500), "
                  "gradient='implicit', from the nominal optimum",
        "fd_config": "ILQRConfig(ts=0.01, enforce_limits=False, tolerance=1e-15, "
                     f"max_iterations={fd_iterations})",
        "steps": list(steps)}
    start = time.perf_counter()
    forward = jax.jit(solved).lower(theta, guess).compile()
    record["forward_compile_s"] = time.perf_counter() - start
    value, status, iterations, warm = forward(theta, guess)
    record.update({"value": float(value), "status": ilqr.status_name(status), "iterations": int(iterations)})
    again = forward(theta, warm)
    record["warm_restart"] = {"value": float(again[0]), "status": ilqr.status_name(again[1]),
                              "iterations": int(again[2])}

    def central(d, h, initial):
        up = forward(peer.shifted(theta, d, h), initial)[0]
        down = forward(peer.shifted(theta, d, -h), initial)[0]
        return (float(up) - float(down)) / (2 * h)

    for label, initial, hs in (("finite_differences", warm, steps),
                               ("finite_differences_from_lqr_guess", guess, steps[-1:])):
        record[label] = {name: {str(h): central(d, h, initial) for h in hs} for name, d in directions.items()}
    start = time.perf_counter()
    grad = jax.jit(jax.grad(designed, has_aux=True)).lower(theta, warm).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    g, design_status = jax.block_until_ready(grad(theta, warm))
    record["implicit"] = {"compile_s": compile_s, "run_s": time.perf_counter() - start,
                          "design_status": ilqr.status_name(design_status),
                          "all_finite": bool(all(np.all(np.isfinite(np.asarray(v))) for v in g)),
                          "directional": {name: peer.directional(g, d) for name, d in directions.items()}}
    return record


def _agreement(record: dict[str, Any], method: str) -> dict[str, Any]:
    """Relative error of a gradient against the finite differences at the smallest step, per direction."""
    out = {}
    steps = [str(h) for h in record["steps"]]
    for name, value in record[method]["directional"].items():
        fd = record["finite_differences"][name]
        reference = fd[steps[-1]]
        cold = record["finite_differences_from_lqr_guess"][name][steps[-1]]
        out[name] = {"gradient": value, "finite_difference": reference,
                     "relative_error": abs(value - reference) / max(abs(reference), 1e-300),
                     "fd_steps_relative_spread": abs(fd[steps[0]] - reference) / max(abs(reference), 1e-300),
                     "finite_difference_from_lqr_guess": cold,
                     "relative_error_from_lqr_guess": abs(value - cold) / max(abs(cold), 1e-300)}
    return out


def bench_peer_gradients(horizons, steps=peer.GRADIENT_STEPS, max_iter: int = peer.MAX_ITER,
                         log=print) -> list[dict[str, Any]]:
    """Both solvers' gradients against central differences on the unconstrained hover (module doc)."""
    if not horizons:
        return []
    if not peer.available():
        return [{"benchmark": "peer_gradients", "skipped": "diffilqrax is not installed"}]
    records = []
    with tempfile.TemporaryDirectory() as tmp, peer.PeerProcess() as client:
        for n in horizons:
            key = f"gradients_hover_{n}"
            problem = peer.unconstrained_problem("hover", n)
            config = ilqr.ILQRConfig(ts=TS, enforce_limits=False)
            guess = jax.block_until_ready(ilqr.initial_guess(problem, "lqr", config))
            controls_path = Path(tmp) / f"{key}.npy"
            np.save(controls_path, np.asarray(guess.controls))
            record: dict[str, Any] = {
                "benchmark": "peer_gradients", "scenario": "hover", "horizon": n, "ts": TS,
                "dtype": "float64",
                "objective": "L = Ts sum_k |x_k - r_k|^2 of the optimal states",
                "theta": "diag Q (14), diag R (4), diag F (14), initial state (14)",
                "directions": "Q, R, F: each diagonal times seeded random signs (relative); x0: 1 m per "
                              "position, 1 deg per angle, seeded signs",
            }
            try:
                ours = _ours_gradients(problem, guess, steps)
                ours["agreement"] = _agreement(ours, "implicit")
                record["ours"] = ours
                log(f"peer gradients N={n}: ours ({ours['status']}) finite {ours['implicit']['all_finite']}, "
                    "relative error " + ", ".join(f"{k} {v['relative_error']:.1e}"
                                                  for k, v in ours["agreement"].items()))
            except Exception as error:  # noqa: BLE001 - gradient.py is being rewritten: record, go on
                record["ours"] = {"error": f"{type(error).__name__}: {error}"}
                log(f"peer gradients N={n}: ours failed: {record['ours']['error']}")
            try:
                client.call("prepare", key=key, scenario="hover", horizon=n, controls=str(controls_path),
                            max_iter=max_iter, ts=TS, programs=[])
                theirs = client.call("gradients", key=key, steps=list(steps))
                for method in ("exact_hessian", "gauss_newton_hessian"):
                    theirs[method]["agreement"] = _agreement(theirs, method)
                    log(f"peer gradients N={n}: diffilqrax {method} finite {theirs[method]['all_finite']}, "
                        "relative error " + ", ".join(f"{k} {v['relative_error']:.1e}"
                                                      for k, v in theirs[method]["agreement"].items()))
                record["diffilqrax"] = theirs
            except peer.PeerError as error:
                record["diffilqrax"] = {"error": str(error)}
                log(f"peer gradients N={n}: diffilqrax failed: {error}")
            records.append(record)
    return records
