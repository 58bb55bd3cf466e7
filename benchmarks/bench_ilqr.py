"""Benchmarks of the iLQR solver on the hover problem: one iteration, a whole solve, batched simulation.

Sections (each returns a list of JSON-ready records, one per figure set):

- `bench_iteration`: one iLQR iteration at the LQR initialisation, broken
  down into the Jacobians (`linearize`), the backward pass
  (`riccati_backward`), one feedback rollout with its cost (one line-search
  trial), and the whole `_iteration` (linearise, backward, line search);
- `bench_solve`: a whole solve from the LQR initial guess (iterations, time);
- `bench_throughput`: closed-loop simulations per second, a vmap over
  initial states of `simulation.simulate_unchecked` with an LQR or iLQR policy;
- `bench_baselines`: the plain NumPy iLQR and CasADi + Ipopt
  (`benchmarks.baselines`, when importable) against the JAX solver at the same
  small horizon, in the same run.

Internals (`ilqr.iteration`, `ilqr.feedback_rollout`, `simulation.simulate_unchecked`)
are timed on purpose: they are the units the solver is made of.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from duhsls_jax.control import ilqr, lqr
from duhsls_jax.model import simulation
from duhsls_jax.model.discretisation import linearize
from duhsls_jax.model.dynamics import hover_control, hover_state
from duhsls_jax.studies import scenarios

from .common import summary, time_calls, time_jitted

TS = 0.01  # s
DTYPES = {"float64": jnp.float64, "float32": jnp.float32}


def hover_problem(n: int, dtype) -> ilqr.ILQRProblem:
    """The hover scenario over n steps of Ts = 0.01 s."""
    return scenarios.scenario_problem("hover", duration=n * TS, ts=TS, dtype=dtype)


def _lqr_guess(problem, config):
    start = time.perf_counter()
    guess = jax.block_until_ready(ilqr.initial_guess(problem, "lqr", config))
    return guess, time.perf_counter() - start


def _components(config: ilqr.ILQRConfig):
    """The parts of one iteration as functions of arrays (jitted by the caller)."""
    step = config.step

    def jacobians(problem, loop):
        return linearize(step, loop.states, loop.controls, problem.params)

    def backward(problem, loop, A, B):
        Q, R, F = problem.weights
        dtype = loop.states.dtype
        low, high = problem.control_lower.astype(dtype), problem.control_upper.astype(dtype)
        lx = (loop.states[:-1] - problem.reference[:-1]) @ Q
        lu = (loop.controls - problem.control_ref) @ R
        terminal = F @ (loop.states[-1] - problem.reference[-1])
        return lqr.riccati_backward(A, B, lx, lu, problem.weights, terminal, loop.mu,
                                    low - loop.controls, high - loop.controls, k_init=loop.feedforward)

    def feedback_rollout(problem, loop, K, k):
        dtype = loop.states.dtype
        low, high = problem.control_lower.astype(dtype), problem.control_upper.astype(dtype)
        xs, us = ilqr.feedback_rollout(step, problem, loop.states, loop.controls, K, k,
                                        jnp.asarray(1.0, dtype), low, high)
        return xs, us, ilqr.trajectory_cost(problem, xs, us)

    def iteration(problem, loop):
        return ilqr.iteration(config, problem, loop)

    return jacobians, backward, feedback_rollout, iteration


def bench_iteration(horizons, dtypes, integrators, repeats: int, log=print) -> list[dict[str, Any]]:
    """One iteration from the LQR guess, and its parts, for every horizon, dtype and integrator."""
    records = []
    for integrator in integrators:
        config = ilqr.ILQRConfig(ts=TS, integrator=integrator)
        jacobians, backward, feedback_rollout, iteration = _components(config)
        for dtype_name in dtypes:
            for n in horizons:
                problem = hover_problem(n, DTYPES[dtype_name])
                guess, guess_s = _lqr_guess(problem, config)
                loop = jax.block_until_ready(ilqr.initial_loop(problem, guess, config))
                jac, (A, B) = time_jitted(jacobians, (problem, loop), repeats)
                back, bp = time_jitted(backward, (problem, loop, A, B), repeats)
                roll, _ = time_jitted(feedback_rollout, (problem, loop, bp.K, bp.k), repeats)
                it, new_loop = time_jitted(iteration, (problem, loop), repeats)
                line_search = it["median_s"] - jac["median_s"] - back["median_s"]
                record = {
                    "benchmark": "iteration",
                    "scenario": "hover", "ts": TS, "horizon": n, "dtype": dtype_name,
                    "integrator": integrator, "batch_size": 1,
                    "jacobians": jac, "backward": back, "feedback_rollout": roll, "iteration": it,
                    "line_search_median_s_derived": line_search,
                    "line_search_trials_estimate": line_search / roll["median_s"],
                    "accepted": bool(new_loop.accepted > 0),
                    "cost_before": float(loop.cost), "cost_after": float(new_loop.cost),
                    "initial_guess_s_with_compile": guess_s,
                }
                records.append(record)
                log(f"iteration {integrator} {dtype_name} N={n}: {it['median_s'] * 1e3:.1f} ms "
                    f"(jac {jac['median_s'] * 1e3:.1f}, back {back['median_s'] * 1e3:.1f}, "
                    f"rollout {roll['median_s'] * 1e3:.1f}; compile {it['compile_s']:.1f} s)")
    return records


def _timed_solve(problem, guess, config, repeats):
    """Compile `ilqr.solve_unchecked` for this problem, then time it: (compile_s, run figures, solution)."""
    start = time.perf_counter()
    compiled = ilqr.solve_unchecked.lower(problem, guess, config).compile()
    compile_s = time.perf_counter() - start
    solution = jax.block_until_ready(compiled(problem, guess))
    run = time_calls(lambda: jax.block_until_ready(compiled(problem, guess)), repeats, warmup=0)
    return compile_s, run, solution


def bench_solve(horizons, dtypes, repeats: int, max_iterations: int = 100, scenario_names=("hover",),
                log=print):
    """A whole solve from the LQR guess: compile time, run time, iterations, rollouts, cost.

    In float64 the same solve is timed beside it with the paper's
    Gauss-Newton iLQR and Step 5 stop (`control_curvature=False`,
    `stationarity_check=False`), the same with
    the stationarity check, and with the classical line search (alpha0 = 1 at
    every iteration, `line_search_warm_start=False`).
    """
    records, solutions = [], {}
    config = ilqr.ILQRConfig(ts=TS, max_iterations=max_iterations)
    gauss_newton = dataclasses.replace(config, control_curvature=False, stationarity_check=False)
    variants = {"gauss_newton": gauss_newton,
                "gauss_newton_stationarity_check": dataclasses.replace(gauss_newton, stationarity_check=True),
                "classical_line_search": dataclasses.replace(config, line_search_warm_start=False)}
    for scenario, dtype_name, n in itertools.product(scenario_names, dtypes, horizons):
        problem = scenarios.scenario_problem(scenario, duration=n * TS, ts=TS, dtype=DTYPES[dtype_name])
        guess, guess_s = _lqr_guess(problem, config)
        guess_run = time_calls(lambda: jax.block_until_ready(ilqr.initial_guess(problem, "lqr", config)),
                               repeats, warmup=0)
        compile_s, run, solution = _timed_solve(problem, guess, config, repeats)
        iterations = int(solution.iterations)
        record = {
            "benchmark": "solve",
            "scenario": scenario, "ts": TS, "horizon": n, "dtype": dtype_name, "integrator": "rk4",
            "batch_size": 1, "max_iterations": max_iterations,
            "compile_s": compile_s, "solve": run,
            "iterations": iterations, "line_search_rollouts": int(solution.rollouts),
            "status": ilqr.status_name(solution.status),
            "cost": float(solution.cost), "initial_cost": float(solution.cost_history[0]),
            "time_per_accepted_iteration_s": run["median_s"] / max(iterations, 1),
            "initial_guess_s_with_compile": guess_s, "initial_guess": guess_run,
        }
        message = (f"solve {scenario} {dtype_name} N={n}: {run['median_s']:.2f} s, {iterations} it., "
                   f"{record['line_search_rollouts']} rollouts ({record['status']}), "
                   f"compile {compile_s:.1f} s, J = {record['cost']:.6g}")
        for name, variant in variants.items() if dtype_name == "float64" else ():
            compile_v, run_v, solution_v = _timed_solve(problem, guess, variant, repeats)
            record[name] = {
                "compile_s": compile_v, "solve": run_v, "iterations": int(solution_v.iterations),
                "line_search_rollouts": int(solution_v.rollouts),
                "status": ilqr.status_name(solution_v.status), "cost": float(solution_v.cost),
            }
            message += (f"; {name.replace('_', ' ')} {run_v['median_s']:.2f} s, "
                        f"{int(solution_v.iterations)} it., {int(solution_v.rollouts)} rollouts, "
                        f"J = {float(solution_v.cost):.7g}")
        records.append(record)
        if scenario == "hover":
            solutions[(dtype_name, n)] = (problem, guess, solution)
        log(message)
    return records, solutions


def _batch_initial_states(problem, batch: int, seed: int = 0):
    """The problem's initial state with seeded perturbations: +-1 m positions, +-2 deg angles."""
    rng = np.random.default_rng(seed)
    scale = np.array([1.0, 1.0] + [2.0 * np.pi / 180] * 5 + [0.0] * 7)
    noise = rng.uniform(-1.0, 1.0, (batch, 14)) * scale
    return jnp.asarray(np.asarray(problem.initial_state) + noise, problem.initial_state.dtype)


def bench_throughput(n: int, batch_sizes, dtypes, repeats: int, solutions=None, log=print):
    """Closed-loop simulations per second: vmap of `simulation.simulate_unchecked` over initial states."""
    records = []
    config = ilqr.ILQRConfig(ts=TS)
    for dtype_name in dtypes:
        dtype = DTYPES[dtype_name]
        problem = hover_problem(n, dtype)
        hover = hover_control(problem.params, dtype)
        controller = lqr.design_lqr(config.step, problem.reference, problem.control_ref, problem.weights,
                                    problem.params, hover_state(dtype=dtype), hover)
        policies = {"lqr": lqr.lqr_policy(controller)}
        if solutions and (dtype_name, n) in solutions:
            policies["ilqr"] = ilqr.ilqr_policy(solutions[(dtype_name, n)][2])
        for policy_name, policy in policies.items():
            def simulate_batch(policy, states, params):
                run = functools.partial(simulation.simulate_unchecked, steps=n, dt=TS, wind=None, substeps=1,
                                        method="rk4")
                return jax.vmap(lambda x0: run(policy, x0, params).states)(states)

            for batch in batch_sizes:
                states = _batch_initial_states(problem, batch)
                figures, out = time_jitted(simulate_batch, (policy, states, problem.params), repeats)
                finite = float(np.mean(np.all(np.isfinite(np.asarray(out)), axis=(1, 2))))
                record = {
                    "benchmark": "throughput",
                    "scenario": "hover", "ts": TS, "horizon": n, "dtype": dtype_name, "integrator": "rk4",
                    "policy": policy_name, "batch_size": batch, "simulate": figures,
                    "simulations_per_s": batch / figures["median_s"],
                    "steps_per_s": batch * n / figures["median_s"],
                    "finite_fraction": finite,
                }
                records.append(record)
                log(f"throughput {policy_name} {dtype_name} N={n} batch={batch}: "
                    f"{record['simulations_per_s']:.1f} sims/s ({figures['median_s'] * 1e3:.1f} ms)")
    return records


def bench_baselines(n: int, repeats: int, solve: bool, casadi: bool, log=print) -> list[dict[str, Any]]:
    """The NumPy iLQR (per iteration; a whole solve if `solve`) and Ipopt (if `casadi`) at horizon n.

    Every solver starts from the same controls: the JAX LQR guess (float64).
    Missing baseline modules or CasADi are recorded as skipped, not raised.
    """
    records = []
    try:
        from .baselines import numpy_ilqr
        from .baselines.problem import hover_problem as numpy_hover_problem
    except ImportError as error:
        return [{"benchmark": "baseline", "name": "numpy_ilqr", "skipped": f"import failed: {error}"}]
    problem = hover_problem(n, jnp.float64)
    config = ilqr.ILQRConfig(ts=TS)
    guess = np.asarray(ilqr.initial_guess(problem, "lqr", config).controls)
    base_problem = numpy_hover_problem(n, TS)

    result = numpy_ilqr.ilqr(base_problem, guess, max_iterations=repeats, tolerance=0.0)
    iteration = summary(list(result.iteration_time))
    records.append({
        "benchmark": "baseline", "name": "numpy_ilqr", "scenario": "hover", "ts": TS, "horizon": n,
        "dtype": "float64", "integrator": "rk4", "batch_size": 1,
        "iteration": iteration,
        "jacobians": summary(list(result.jacobian_time)),
        "backward": summary(list(result.backward_time)),
        "forward": summary(list(result.forward_time)),
        "note": "finite-difference Jacobians, Python loops over time; iterations from the JAX LQR guess",
    })
    log(f"baseline numpy_ilqr N={n}: {iteration['median_s'] * 1e3:.1f} ms per iteration")
    if solve:
        start = time.perf_counter()
        result = numpy_ilqr.ilqr(base_problem, guess, max_iterations=100, tolerance=1e-6)
        records.append({
            "benchmark": "baseline_solve", "name": "numpy_ilqr", "horizon": n, "dtype": "float64",
            "integrator": "rk4", "batch_size": 1, "solve_s": time.perf_counter() - start,
            "iterations": result.iterations, "status": result.status, "cost": result.cost,
        })
        log(f"baseline numpy_ilqr solve N={n}: {records[-1]['solve_s']:.1f} s, {result.iterations} it")
    if casadi:
        try:
            import casadi as _  # noqa: F401

            from .baselines import casadi_ipopt
        except ImportError as error:
            records.append({"benchmark": "baseline_solve", "name": "casadi_ipopt", "skipped": str(error)})
            return records
        start = time.perf_counter()
        ipopt = casadi_ipopt.solve_casadi_ipopt(base_problem, guess, tolerance=1e-8)
        records.append({
            "benchmark": "baseline_solve", "name": "casadi_ipopt", "horizon": n, "dtype": "float64",
            "integrator": "rk4", "batch_size": 1, "total_s": time.perf_counter() - start,
            "setup_s": ipopt.setup_time, "solve_s": ipopt.solve_time, "ipopt_s": ipopt.ipopt_time,
            "iterations": ipopt.iterations, "status": ipopt.return_status, "cost": ipopt.cost,
            "max_defect": ipopt.max_defect,
        })
        log(f"baseline casadi_ipopt N={n}: {ipopt.solve_time:.1f} s, {ipopt.iterations} it, "
            f"J = {ipopt.cost:.6g} ({ipopt.return_status})")
    return records
