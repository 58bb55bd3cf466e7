"""Gradients through the solve at the paper's scale: KKT gradients against finite differences and shooting.

`python -m benchmarks.bench_gradient` writes `benchmarks/results/gradient.json`.
For each scenario (default hover and tracking 1, 50 s at Ts = 0.01 s, N = 5000):

- the design `ilqr.design` (solver from the LQR guess, tolerance 1e-10, then
  its Newton polish) and a closed-loop objective: the online law
  `ilqr.ilqr_policy` flown by `simulate` on a 330 kg plant (the design
  model has 300 kg) from the problem's initial state, scored by the mean
  over the steps of the squared load position error, m^2;
- its gradient w.r.t. the diagonals of Q, R and F, the design model's
  payload mass m3 and the initial state (of the design and of the plant),
  by `jax.value_and_grad` through the KKT reverse pass;
- central finite differences of full re-solves for a set of entries, at
  three step sizes each (a step-size study), warm-started from the design
  the gradient was taken at, so they stay at its local minimum: the
  forward and the gradient are two compiled programs, whose round-off can
  take the same solve from the same LQR guess to different local minima
  (`base` in the record says whether it did; a gradient compared with
  differences taken at another minimum is off by up to 2x). Each difference
  records how many controls entered or left their limits (a kink of the
  solution map);
- the old single-shooting gradient (`gradient="shooting"`) at the same size;
- compile times apart from run times (medians of `--repeats` calls), the
  forward (solve + closed loop) against the value and gradient, and the
  process's peak memory (max RSS, compilation included) after each phase,
  with XLA's own count of each executable's buffers.

Enables float64 itself. `--quick`: 4 s horizons at Ts = 0.04 s, into
benchmarks/results/quick/gradient.json. `--weights TUNING_JSON`: the designs
with a tuning's weights (at the paper's, the 50 s tracking solves reach no
stationary point, so their exact gradient is NaN; at the tuned ones they do).
"""

from __future__ import annotations

import argparse
import json
import resource
import shlex
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from duhsls_jax import provenance  # noqa: E402
from duhsls_jax.control import ilqr  # noqa: E402
from duhsls_jax.control.ilqr.kkt import free_controls  # noqa: E402
from duhsls_jax.model.geometry import POSITION  # noqa: E402
from duhsls_jax.model.simulation import simulate  # noqa: E402
from duhsls_jax.studies import scenarios, tuning  # noqa: E402

from .common import RESULTS_DIR, machine_info, summary, write_json  # noqa: E402

PLANT_PAYLOAD = 330.0  # kg
STEP_SCALES = (1e-4, 1e-5, 1e-6)  # FD steps, relative to max(|entry|, floor)
# (group, index): the entries differentiated by finite differences ("all" in --entries: every one).
DEFAULT_ENTRIES = (("Q", 0), ("Q", 1), ("Q", 4), ("Q", 9), ("R", 0), ("R", 2), ("F", 0), ("F", 1),
                   ("m3", 0), ("x0", 0), ("x0", 1), ("x0", 3), ("x0", 10))
GROUPS = {"Q": 14, "R": 4, "F": 14, "m3": 1, "x0": 14}


def peak_rss_mb() -> float:
    """The process's peak resident memory so far, MB (Linux reports KB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Objective:
    """theta = (diag Q, diag R, diag F, m3, x0) -> closed-loop score of the design, for one scenario."""

    def __init__(self, problem: ilqr.ILQRProblem, config: ilqr.ILQRConfig, gradient: str):
        self.problem, self.config, self.gradient = problem, config, gradient
        self.plant = problem.params.replace(m3=PLANT_PAYLOAD)
        self.steps = problem.control_ref.shape[0]

    def theta(self) -> dict:
        p = self.problem
        return {"Q": jnp.diag(p.weights.Q), "R": jnp.diag(p.weights.R), "F": jnp.diag(p.weights.F),
                "m3": jnp.asarray([p.params.m3], p.initial_state.dtype), "x0": p.initial_state}

    def problem_of(self, theta) -> ilqr.ILQRProblem:
        p = self.problem
        weights = p.weights._replace(Q=jnp.diag(theta["Q"]), R=jnp.diag(theta["R"]), F=jnp.diag(theta["F"]))
        return p._replace(weights=weights, params=p.params.replace(m3=theta["m3"][0]),
                          initial_state=theta["x0"])

    def __call__(self, theta, initial):
        problem = self.problem_of(theta)
        design = ilqr.design(problem, self.config, gradient=self.gradient, initial=initial)
        run = simulate(ilqr.ilqr_policy(design), problem.initial_state, self.plant, steps=self.steps,
                       dt=self.config.ts)
        error = run.states[:, POSITION] - problem.reference[:, POSITION]
        return jnp.mean(jnp.sum(error**2, axis=1)), design


def _compiled(fn, *args):
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - start


def _buffers_mb(compiled) -> dict:
    """XLA's own account of the executable's memory (arguments, outputs, temporaries), MB."""
    try:
        stats = compiled.memory_analysis()
        return {k: getattr(stats, f"{k}_size_in_bytes") / 2**20 for k in ("argument", "output", "temp")}
    except Exception:  # not every backend reports it
        return {}


def _timed(compiled, args, repeats):
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        samples.append(time.perf_counter() - start)
    return summary(samples), out


def _step(theta, group, index, scale):
    value = abs(float(theta[group][index]))
    floor = 1.0 if group in ("x0", "m3") else 0.0
    return scale * max(value, floor)


def _design_summary(problem, value, design) -> dict:
    return {"objective": value, "status": ilqr.status_name(design.status),
            "controls_at_limit": int(np.sum(~np.asarray(free_controls(problem, design.controls))))}


def finite_differences(objective: Objective, forward, theta, warm, entries, log):
    """Central differences of full re-solves warm-started at the base design, at each of STEP_SCALES."""
    base_free = np.asarray(free_controls(objective.problem, warm.controls))
    out = {}
    for group, index in entries:
        values = []
        for scale in STEP_SCALES:
            h = _step(theta, group, index, scale)
            ends = []
            for sign in (1.0, -1.0):
                moved = dict(theta, **{group: theta[group].at[index].add(sign * h)})
                value, design = forward(moved, warm)
                now_free = np.asarray(free_controls(objective.problem, design.controls))
                moved_set = int(np.sum(now_free != base_free))
                ends.append((float(value), ilqr.status_name(design.status), moved_set))
            values.append({"h": h, "fd": (ends[0][0] - ends[1][0]) / (2 * h),
                           "status": [ends[0][1], ends[1][1]], "active_set_changes": ends[0][2] + ends[1][2]})
        out[f"{group}[{index}]"] = values
        log(f"  FD {group}[{index}]: " + ", ".join(f"h={v['h']:.3g}: {v['fd']:.10g}" for v in values))
    return out


def _agreement(gradient, fd_values):
    """Relative difference |g - fd| / |fd| at each step size, and the smallest."""
    rel = [abs(gradient - v["fd"]) / max(abs(v["fd"]), 1e-300) for v in fd_values]
    return {"relative_error_per_step": rel, "best_relative_error": min(rel),
            "middle_step_relative_error": rel[len(rel) // 2]}


def bench_scenario(name, duration, ts, repeats, entries, shooting, log=print,
                   save=lambda record: None, weights=None) -> dict:
    """Every figure of one scenario (module doc); `save(record)` is called after each phase.

    `weights`: {"Q", "R", "F": diagonals} (a tuning.json's `weights`), or None for the paper's.
    """
    cost = None if weights is None else tuning.LogWeights.from_dict(weights).to_weights()
    problem = scenarios.scenario_problem(name, duration=duration, ts=ts, weights=cost)
    config = ilqr.ILQRConfig(ts=ts, tolerance=1e-10, max_iterations=300)
    n = problem.control_ref.shape[0]
    log(f"{name}: N = {n}, Ts = {ts} s")
    record = {"scenario": name, "duration_s": duration, "ts": ts, "horizon": n, "dtype": "float64",
              "plant_payload_kg": PLANT_PAYLOAD, "solver_tolerance": config.tolerance,
              "objective": "mean over k of |(x_s, y_s) - reference|^2 of the closed loop, m^2",
              "weights": "paper" if weights is None else weights}
    start = time.perf_counter()
    guess = jax.block_until_ready(ilqr.initial_guess(problem, "lqr", config))
    record["initial_guess_s_with_compile"] = time.perf_counter() - start

    objective = Objective(problem, config, "implicit")
    theta = objective.theta()
    solve, solve_compile = _compiled(lambda p, g: ilqr.solve_unchecked(p, g, config), problem, guess)
    solve_run, solution = _timed(solve, (problem, guess), repeats)
    record["solve"] = {"compile_s": solve_compile, **solve_run, "iterations": int(solution.iterations),
                       "status": ilqr.status_name(solution.status), "cost": float(solution.cost)}
    log(f"  solve: {solve_run['median_s']:.2f} s, {int(solution.iterations)} it. "
        f"({ilqr.status_name(solution.status)}), compile {solve_compile:.1f} s")

    forward, forward_compile = _compiled(objective, theta, guess)
    forward_run, (value, design) = _timed(forward, (theta, guess), repeats)
    record["forward"] = {"compile_s": forward_compile, **forward_run, "value": float(value),
                         "status": ilqr.status_name(design.status), "peak_rss_mb": peak_rss_mb(),
                         "xla_buffers_mb": _buffers_mb(forward)}
    log(f"  forward (solve, Newton polish, gains, closed loop): {forward_run['median_s']:.2f} s, "
        f"compile {forward_compile:.1f} s, objective {float(value):.10g} ({ilqr.status_name(design.status)})")

    grad_fn = jax.value_and_grad(objective, has_aux=True)
    gradient, gradient_compile = _compiled(grad_fn, theta, guess)
    gradient_run, ((gradient_value, base), grads) = _timed(gradient, (theta, guess), repeats)
    record["value_and_gradient"] = {"compile_s": gradient_compile, **gradient_run,
                                    "peak_rss_mb": peak_rss_mb(), "xla_buffers_mb": _buffers_mb(gradient),
                                    "ratio_to_forward": gradient_run["median_s"] / forward_run["median_s"]}
    log(f"  value and gradient: {gradient_run['median_s']:.2f} s "
        f"({record['value_and_gradient']['ratio_to_forward']:.2f}x the forward), "
        f"compile {gradient_compile:.1f} s, peak RSS {peak_rss_mb():.0f} MB")
    record["gradient"] = {k: np.asarray(v).tolist() for k, v in grads.items()}
    save(record)

    warm = ilqr.InitialGuess.from_solution(base)
    warm_run, (warm_value, warm_design) = _timed(forward, (theta, warm), repeats)
    record["forward_warm_start"] = warm_run
    record["base"] = {
        "gradient_program": _design_summary(problem, float(gradient_value), base),
        "forward_program_from_lqr_guess": _design_summary(problem, float(value), design),
        "forward_from_gradient_base": _design_summary(problem, float(warm_value), warm_design),
        "note": "the differences are re-solves warm-started at the gradient program's design",
    }
    log("  base: " + "; ".join(f"{k} objective {v['objective']:.10g}, {v['controls_at_limit']} at a limit"
                               for k, v in record["base"].items() if k != "note"))
    fd = finite_differences(objective, forward, theta, warm, entries, log)
    record["finite_differences"] = {}
    for key, values in fd.items():
        group, index = key[:-1].split("[")
        g = float(grads[group][int(index)])
        record["finite_differences"][key] = {"kkt": g, "fd": values, **_agreement(g, values)}
        best = record["finite_differences"][key]["best_relative_error"]
        log(f"  {key}: KKT {g:.10g}, best relative error {best:.2e}")
    errors = [v["best_relative_error"] for v in record["finite_differences"].values()]
    record["fd_best_relative_error_max"] = max(errors)
    record["peak_rss_mb_after_fd"] = peak_rss_mb()
    save(record)

    if shooting:
        old = Objective(problem, config, "shooting")
        old_gradient, old_compile = _compiled(jax.value_and_grad(old, has_aux=True), theta, warm)
        old_run, ((old_value, old_design), old_grads) = _timed(old_gradient, (theta, warm), 1)
        comparison = {}
        for key, entry in record["finite_differences"].items():
            group, index = key[:-1].split("[")
            g = float(old_grads[group][int(index)])
            comparison[key] = {"shooting": g, **_agreement(g, entry["fd"])}
        record["shooting"] = {"compile_s": old_compile, **old_run, "value": float(old_value),
                              "status": ilqr.status_name(old_design.status), "entries": comparison,
                              "peak_rss_mb": peak_rss_mb(),
                              "gradient_finite": bool(all(np.all(np.isfinite(np.asarray(v)))
                                                          for v in old_grads.values()))}
        worst = max(v["best_relative_error"] for v in comparison.values())
        log(f"  shooting: {old_run['median_s']:.2f} s, compile {old_compile:.1f} s, objective "
            f"{float(old_value):.6g}, worst best-step relative error against FD {worst:.2e}")
    return record


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_gradient",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="hover,tracking1")
    parser.add_argument("--duration", type=float, default=50.0, help="s (default 50)")
    parser.add_argument("--ts", type=float, default=0.01, help="s (default 0.01)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--entries", default="default",
                        help="'default' (13 entries), 'all' (every entry of theta) or e.g. Q0,R2,m30,x03")
    parser.add_argument("--no-shooting", action="store_true", help="skip the single-shooting gradient")
    parser.add_argument("--quick", action="store_true", help="4 s at Ts = 0.04 s, into results/quick/")
    parser.add_argument("--weights", type=Path, default=None, metavar="TUNING_JSON",
                        help="design with a tuning.json's weights instead of the paper's")
    parser.add_argument("--output", type=Path, default=None)
    return parser.parse_args(argv)


def _entries(text):
    if text == "default":
        return DEFAULT_ENTRIES
    if text == "all":
        return tuple((g, i) for g, size in GROUPS.items() for i in range(size))
    out = []
    for item in text.split(","):
        group = next(g for g in sorted(GROUPS, key=len, reverse=True) if item.startswith(g))
        out.append((group, int(item[len(group):])))
    return tuple(out)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.quick:
        args.duration, args.ts, args.repeats = 4.0, 0.04, 2
    output = args.output or (RESULTS_DIR / "quick" if args.quick else RESULTS_DIR) / "gradient.json"
    started = provenance.start()
    command = (provenance.command_line(output_dir=output.parent) if argv is None
               else shlex.join(["python", "-m", "benchmarks.bench_gradient", *argv]))
    payload = {"command": command,
               "machine": machine_info(), "step_scales": STEP_SCALES, "records": []}

    def save(record):
        records = [r for r in payload["records"] if r is not record]
        payload["records"] = [*records, record]
        payload["total_s"] = time.perf_counter() - started.clock
        payload["peak_rss_mb"] = peak_rss_mb()
        write_json(output, payload, started, command=command)

    weights = None if args.weights is None else json.loads(args.weights.read_text())["weights"]
    for name in args.scenarios.split(","):
        save(bench_scenario(name, args.duration, args.ts, args.repeats, _entries(args.entries),
                            not args.no_shooting, log=lambda m: print(m, flush=True), save=save,
                            weights=weights))
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
