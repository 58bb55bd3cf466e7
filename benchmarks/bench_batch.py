"""Batched benchmarks: full iLQR solves per second, Monte Carlo runs per second, tuning gradient cost.

Sections (each returns a list of JSON-ready records):

- `bench_batch_solve`: `ilqr.solve_unchecked` over a batch of hover problems
  (payload masses m3 spread over 270-330 kg, seeded initial-state offsets),
  each from its own LQR guess, split over every device of the process with
  `jax.shard_map` (each device runs its own solver loops, no collective),
  and on each device either mapped `map_batch` at a time (`lax.map`, the
  Monte Carlo redesign mode's way; 1 by default) or vmapped whole:
  full solves per second at every batch size;
- `bench_monte_carlo`: `monte_carlo.evaluate_runs` (sharded over every
  device of the process) in robust mode (one nominal design) and redesign
  mode (one iLQR solve per run): Monte Carlo runs per second;
- `bench_tuning`: one `tuning.objective_and_grad` call against one
  `tuning.objective_value` call on a small hover problem, for the implicit
  and unrolled gradients, and their ratio (opt-in: minutes of compilation).

Every record holds the device count, batch size, horizon and dtype. The
figures are median/min/max over `repeats` calls after one warm-up call (none
for the batched solves), with
`block_until_ready` (or a host copy of the results); compile time is apart.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from duhsls_jax.control import ilqr
from duhsls_jax.model.params import Params
from duhsls_jax.studies import montecarlo as monte_carlo
from duhsls_jax.studies import scenarios, tuning

from .common import summary, time_calls


def _devices() -> dict[str, Any]:
    devices = jax.devices()
    return {"num_devices": len(devices), "device_kind": devices[0].device_kind}


def _stack(trees):
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def batch_problems(batch: int, n: int, ts: float, dtype, seed: int = 0):
    """`batch` hover problems over n steps: m3 in [270, 330] kg, +-0.5 m / +-2 deg initial offsets."""
    rng = np.random.default_rng(seed)
    masses = rng.uniform(270.0, 330.0, batch)
    nominal = scenarios.scenario_problem("hover", duration=n * ts, ts=ts, dtype=dtype)
    widths = np.array([0.5, 0.5] + [2.0 * np.pi / 180] * 5 + [0.0] * 7)
    problems = []
    for mass in masses:
        x0 = np.asarray(nominal.initial_state) + widths * rng.uniform(-1.0, 1.0, 14)
        problems.append(scenarios.scenario_problem("hover", duration=n * ts, ts=ts, dtype=dtype,
                                                   params=Params(m3=float(mass)),
                                                   initial_state=jnp.asarray(x0, dtype)))
    return problems, masses


def bench_batch_solve(n: int, ts: float, batch_sizes, repeats: int, dtype_name: str = "float64",
                      max_iterations: int = 100, map_batch: int | None = 1,
                      log=print) -> list[dict[str, Any]]:
    """Full solves per second of `ilqr.solve_unchecked` over stacked problems and LQR guesses.

    The batch is split over every device (padded to a multiple of the device
    count by repeating its last problem; the padding is not counted). On each
    device the solves run `map_batch` at a time (`lax.map(..., batch_size=
    map_batch)`: each group vmapped, the groups in sequence, as the Monte
    Carlo redesign mode does), or all vmapped together when `map_batch` is
    None. All `repeats` calls are timed, with no warm-up call (compilation is
    timed apart, ahead of time).
    """
    dtype = {"float64": jnp.float64, "float32": jnp.float32}[dtype_name]
    config = ilqr.ILQRConfig(ts=ts, max_iterations=max_iterations)
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    sharded = NamedSharding(mesh, PartitionSpec("batch"))

    def per_device(fn, batched):
        return jax.jit(jax.shard_map(batched(fn), mesh=mesh, in_specs=PartitionSpec("batch"),
                                     out_specs=PartitionSpec("batch"), check_vma=False))

    if map_batch is None:
        strategy, mapped = "vmap", jax.vmap
    else:
        strategy = f"lax.map batch_size={map_batch}"
        mapped = lambda fn: (lambda a: jax.lax.map(fn, a, batch_size=map_batch))  # noqa: E731
    guess_fn = per_device(lambda p: ilqr.initial_guess(p, "lqr", config), jax.vmap)
    solve_fn = per_device(lambda a: ilqr.solve_unchecked(a[0], a[1], config), mapped)
    records = []
    for batch in batch_sizes:
        problems, masses = batch_problems(batch, n, ts, dtype)
        padded = -(-batch // mesh.size) * mesh.size
        stacked = jax.device_put(_stack(problems + problems[-1:] * (padded - batch)), sharded)
        guesses = jax.block_until_ready(guess_fn(stacked))
        start = time.perf_counter()
        compiled = solve_fn.lower((stacked, guesses)).compile()
        compile_s = time.perf_counter() - start
        # Every call is timed, the first one too (compilation is done above):
        # a batch of 2800 solves takes many minutes per call.
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            solution = jax.block_until_ready(compiled((stacked, guesses)))
            samples.append(time.perf_counter() - start)
        run = summary(samples)
        iterations = np.asarray(solution.iterations)[:batch]
        status = np.asarray(solution.status)[:batch]
        record = {
            "benchmark": "batch_solve", "scenario": "hover", "ts": ts, "horizon": n, "dtype": dtype_name,
            "integrator": config.integrator, "batch_size": batch, "max_iterations": max_iterations,
            **_devices(), "sharding": f"shard_map over {mesh.size} device(s), padded to {padded}",
            "per_device": strategy,
            "payload_mass_range_kg": [float(masses.min()), float(masses.max())],
            "compile_s": compile_s, "solve": run, "solves_per_s": batch / run["median_s"],
            "iterations_mean": float(iterations.mean()), "iterations_max": int(iterations.max()),
            "converged_fraction": float(np.mean(status == ilqr.SolverStatus.CONVERGED)),
            "cost_mean": float(np.mean(np.asarray(solution.cost)[:batch])),
        }
        records.append(record)
        log(f"batch_solve {dtype_name} N={n} batch={batch} devices={mesh.size} {strategy}: "
            f"{record['solves_per_s']:.2f} solves/s ({run['median_s']:.2f} s; compile {compile_s:.1f} s; "
            f"mean {iterations.mean():.1f} it)")
    return records


def bench_monte_carlo(steps: int, ts: float, robust_batches, redesign_batches, repeats: int,
                      log=print) -> list[dict[str, Any]]:
    """Monte Carlo runs per second through `evaluate_runs`, on every device of the process.

    The first call (compilation and one run) is timed apart as `first_call_s`;
    `compile_s_estimate` is it less the median run. The robust design is
    solved once, before, and timed as `design_s`.
    """
    records = []
    devices = jax.devices()
    for mode, batches in (("robust", robust_batches), ("redesign", redesign_batches)):
        if not batches:
            continue
        runs = max(batches)
        masses = monte_carlo.PAPER_MASSES
        per_mass = -(-runs // len(masses))
        config = monte_carlo.SweepConfig(mode=mode, duration=steps * ts, ts=ts, runs_per_mass=per_mass)
        x0_all, m_all = monte_carlo.initial_states(config), monte_carlo.run_masses(config)
        design, design_s = None, None
        if mode == "robust":
            start = time.perf_counter()
            design = jax.block_until_ready(monte_carlo.design_nominal(config))
            design_s = time.perf_counter() - start
        for batch in batches:
            # A seeded shuffle, so every batch spreads over the payload masses.
            pick = np.random.default_rng(0).permutation(len(m_all))[:batch]
            x0, m = x0_all[pick], m_all[pick]

            def call(x0=x0, m=m):
                return monte_carlo.evaluate_runs(config, x0, m, design=design, devices=devices)

            start = time.perf_counter()
            out = call()
            first_s = time.perf_counter() - start
            run = time_calls(call, repeats, warmup=0)
            record = {
                "benchmark": "monte_carlo", "mode": mode, "scenario": config.scenario, "ts": ts,
                "horizon": config.steps, "dtype": str(x0.dtype), "integrator": config.integrator,
                "batch_size": batch, **_devices(), "chunk_size": config.chunk_size,
                "first_call_s": first_s, "compile_s_estimate": first_s - run["median_s"],
                "evaluate": run, "runs_per_s": batch / run["median_s"],
                "design_s": design_s,
                "diverged_fraction": float(np.mean(out["diverged"])),
                "converged_fraction": float(np.mean(out["converged"])),
            }
            records.append(record)
            log(f"monte_carlo {mode} N={config.steps} batch={batch} devices={len(devices)}: "
                f"{record['runs_per_s']:.1f} runs/s ({run['median_s']:.2f} s; first call {first_s:.1f} s)")
    return records


def bench_tuning(duration: float, ts: float, repeats: int, gradients=("implicit", "unrolled"),
                 log=print) -> list[dict[str, Any]]:
    """One gradient evaluation against one forward evaluation of the tuning objective.

    The set-up of tests/test_tuning.py: one hover scenario, one plant payload,
    implicit gradient with 40 iterations at most, unrolled with 10.
    """
    params = Params()
    problem = scenarios.scenario_problem("hover", duration=duration, ts=ts)
    problems = tuning.stack_trees([problem])
    configs = {"implicit": ilqr.ILQRConfig(ts=ts, max_iterations=40, tolerance=1e-12),
               "unrolled": ilqr.ILQRConfig(ts=ts, max_iterations=10, tolerance=1e-12)}
    payloads = jnp.array([330.0])
    coefficients = tuning.ObjectiveCoefficients()
    log_weights = tuning.paper_log_weights()
    records = []
    for gradient in gradients:
        config = configs[gradient]
        u0 = ilqr.initial_guess(problem, "hover", config).controls[None]
        args = (log_weights, params, problems, u0, payloads, coefficients)
        figures = {}
        for what, fn in (("forward", tuning.objective_value), ("gradient", tuning.objective_and_grad)):
            call = lambda fn=fn: jax.block_until_ready(fn(*args, config=config, gradient=gradient))  # noqa: E731
            start = time.perf_counter()
            call()
            first_s = time.perf_counter() - start
            run = time_calls(call, repeats, warmup=0)
            run["first_call_s"] = first_s
            run["compile_s_estimate"] = first_s - run["median_s"]
            figures[what] = run
        record = {
            "benchmark": "tuning", "gradient": gradient, "scenario": "hover", "ts": ts,
            "horizon": int(problem.control_ref.shape[0]),
            "dtype": str(problem.initial_state.dtype), "batch_size": 1, "plant_payloads": 1,
            "max_iterations": config.max_iterations, **_devices(),
            "forward": figures["forward"], "gradient_eval": figures["gradient"],
            "gradient_over_forward": figures["gradient"]["median_s"] / figures["forward"]["median_s"],
        }
        records.append(record)
        log(f"tuning {gradient}: forward {figures['forward']['median_s'] * 1e3:.1f} ms, gradient "
            f"{figures['gradient']['median_s'] * 1e3:.1f} ms, ratio {record['gradient_over_forward']:.2f} "
            f"(first calls {figures['forward']['first_call_s']:.0f} s, "
            f"{figures['gradient']['first_call_s']:.0f} s)")
    return records
