"""Which optimum a design lands on: the same problem in every calling context, and under tiny perturbations.

`python -m benchmarks.bench_optimum [--duration 3] [--scenarios hover,tracking1,tracking2] [--paper]`

For each of the paper's problems (`scenarios.scenario_problem`, the LQR
guess, `ILQRConfig(tolerance=1e-12, max_iterations=200)`), `ilqr.design`
("implicit") is called as users call it:

- eager; under `jax.jit`; under `jax.vmap` of a batch of one;
- traced: jitted with the weights given as log-diagonals (exp(log) round
  trips), the payload m3 and the initial state as traced arguments;
- value_and_grad: inside `jax.value_and_grad` of the design's cost w.r.t.
  those log-weights, m3 and the initial state;
- float32: the problem in float32 (jitted);

and reports, against the eager design, the relative difference of the cost J,
the controls at a limit (count and set difference) and the largest state
difference relative to the largest state. The traced program is then
called with each input perturbed (log Q[0, 0], log R[2, 2], m3, X_1[0]) by one
unit in the last place, 1e-12 and 1e-9 relative. The same for the smooth
design (`smooth_limits`, `--sharpness`), with its convergence to the
box-limited design as the sharpness grows, and, on the first scenario, the
central differences of the closed-loop tuning objective along the
log-weights against its gradient for steps 1e-6 to 1e-2 (each perturbed
design solved from the LQR guess, and warm-started at the unperturbed one).

`contexts_smooth` is the same for the smooth design (the first `--sharpness`).

`active_set_polish` compares the design with `ILQRConfig(active_set_polish=True)`
against the default one.

`chattering` records the hover's thrust angles at a limit and how often they
switch sign between the limits from one step to the next, and the spread of
its perturbations (1 ulp and 1e-12), with the paper's R and R scaled
(`R_SCALES`): what makes the hover's minima many.

`parting` steps two solves of the hover (the traced inputs, and log Q[0, 0]
one ulp up) one iteration at a time and records, per iteration, the largest
control difference, the controls at a limit and the solver's decisions
(accepted, rollouts, mu, alpha0): where the paths part.

The defaults are small (3 s at Ts = 0.01 s: on the shared 2-core machine
every context is one compile of a few minutes); `--paper` is the paper's
50 s. Writes benchmarks/results/optimum.json (`--output`) after every part.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from duhsls_jax import provenance  # noqa: E402
from duhsls_jax.control import ilqr  # noqa: E402
from duhsls_jax.control.ilqr.gradient import design  # noqa: E402
from duhsls_jax.control.ilqr.kkt import free_controls  # noqa: E402
from duhsls_jax.control.ilqr.line_search import trajectory_cost  # noqa: E402
from duhsls_jax.control.ilqr.solver import initial_loop, iteration  # noqa: E402
from duhsls_jax.model.geometry import State  # noqa: E402
from duhsls_jax.studies import scenarios  # noqa: E402
from duhsls_jax.studies.tuning import LogWeights, ObjectiveCoefficients  # noqa: E402
from duhsls_jax.studies.tuning.objective import objective_and_grad, objective_value  # noqa: E402

from .common import RESULTS_DIR, machine_info, summary, write_json  # noqa: E402

PERTURBED = ("log_q00", "log_r22", "m3", "x0_0")  # the inputs perturbed (`_inputs`)
EPSILONS = ("1ulp", 1e-12, 1e-9)
FD_STEPS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
PARTS = ("contexts", "contexts_smooth", "smooth", "finite_differences", "parting", "float32", "speed",
         "finite_differences_box", "active_set_polish", "chattering")
# The control weights' variants of `_chattering`: R's diagonal scaled by these factors.
R_SCALES = {"paper": (1.0, 1.0, 1.0, 1.0), "R x 1000": (1e3, 1e3, 1e3, 1e3),
            "thrust-angle R x 1e6": (1.0, 1.0, 1e6, 1e6), "thrust-angle R x 1e8": (1.0, 1.0, 1e8, 1e8)}


def _design_with_inputs(problem, guess, log_weights, m3, x0, config, sharpness=None):
    return design(_with_inputs(problem, log_weights, m3, x0), config, initial=guess, smooth_limits=sharpness)


# One jitted program per calling context, shared by the scenarios (same shapes) and the parts.
_JIT_DESIGN = jax.jit(design, static_argnames=("config",))
_TRACED = jax.jit(_design_with_inputs, static_argnames=("config",))


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_optimum",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="hover,tracking1,tracking2")
    parser.add_argument("--duration", type=float, default=3.0, help="horizon, s (default %(default)s)")
    parser.add_argument("--paper", action="store_true", help="the paper's 50 s horizons")
    parser.add_argument("--ts", type=float, default=0.01)
    parser.add_argument("--tolerance", type=float, default=1e-12)
    parser.add_argument("--max-iterations", type=int, default=200)
    parser.add_argument("--sharpness", default="10:30,10,10:30:100",
                        help="smooth_limits values, comma-separated, each one sharpness or a continuation "
                             "of increasing ones joined by ':' (10:30); the first is the one perturbed "
                             "and differentiated (default %(default)s)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per design (box and smooth)")
    parser.add_argument("--parts", default=",".join(PARTS),
                        help="parts to run, comma-separated (default all: %(default)s)")
    parser.add_argument("--output", type=Path, default=RESULTS_DIR / "optimum.json")
    args = parser.parse_args(argv)
    unknown = sorted({p.strip() for p in args.parts.split(",") if p.strip()} - set(PARTS))
    if unknown:
        parser.error(f"--parts {args.parts!r}: unknown {', '.join(unknown)}; "
                     f"the parts are {', '.join(PARTS)}")
    if args.paper:
        args.duration = 50.0
    return args


def _sharpness(text: str):
    """One `--sharpness` item: a number, or a continuation 'b1:b2:...' as a tuple (`smooth_limits`)."""
    stages = tuple(float(b) for b in text.split(":"))
    return stages[0] if len(stages) == 1 else stages


def _label(sharpness) -> str:
    """A sharpness as written on the command line: '30', or '10:30' for a continuation."""
    stages = sharpness if isinstance(sharpness, tuple) else (sharpness,)
    return ":".join(f"{b:g}" for b in stages)


def _inputs(problem):
    """The traced inputs: (log-diagonals of Q, R, F; m3; initial state)."""
    return (LogWeights.from_weights(problem.weights), problem.params.m3, problem.initial_state)


def _with_inputs(problem, log_weights, m3, x0):
    return problem._replace(weights=log_weights.to_weights(), params=problem.params.replace(m3=m3),
                            initial_state=x0)


def _perturbed(inputs, name, eps):
    log_weights, m3, x0 = inputs

    def bump(value):
        value = jnp.asarray(value)
        if eps == "1ulp":
            return jnp.nextafter(value, jnp.asarray(jnp.inf, value.dtype))
        return value * (1 + eps) if name in ("m3", "x0_0") else value + jnp.log1p(eps)

    if name == "log_q00":
        log_weights = log_weights._replace(log_q=log_weights.log_q.at[0].set(bump(log_weights.log_q[0])))
    elif name == "log_r22":
        log_weights = log_weights._replace(log_r=log_weights.log_r.at[2].set(bump(log_weights.log_r[2])))
    elif name == "m3":
        m3 = bump(m3)
    else:
        x0 = x0.at[0].set(bump(x0[0]))
    return log_weights, m3, x0


def _perturbations(problem, inputs, design_of, reference: dict, epsilons=EPSILONS) -> dict:
    """Each `PERTURBED` input moved by each of `epsilons`, designed by `design_of(moved inputs)`, against
    `reference` (`_compare`), keyed '<input>_<eps>'."""
    out = {}
    for input_name in PERTURBED:
        for eps in epsilons:
            moved = _perturbed(inputs, input_name, eps)
            out[f"{input_name}_{eps}"] = _compare(_record(_with_inputs(problem, *moved), design_of(moved)),
                                                  reference)
    return out


def _record(problem, d) -> dict:
    J = trajectory_cost(problem, d.states, d.controls)
    return {"J": float(J), "clamped": np.asarray(~free_controls(problem, d.controls)),
            "states": np.asarray(d.states, dtype=float), "status": ilqr.status_name(d.status),
            "kkt_residual": float(d.kkt_residual)}


def _compare(record, base) -> dict:
    scale = max(np.max(np.abs(base["states"])), 1e-300)
    return {"J": record["J"], "J_relative_difference": (record["J"] - base["J"]) / abs(base["J"]),
            "clamped": int(record["clamped"].sum()),
            "clamped_set_difference": int(np.sum(record["clamped"] != base["clamped"])),
            "states_relative_difference": float(np.max(np.abs(record["states"] - base["states"])) / scale),
            "status": record["status"], "kkt_residual": record["kkt_residual"]}


def _timed(call):
    start = time.perf_counter()
    out = jax.block_until_ready(call())
    return out, time.perf_counter() - start


def _contexts(problems, guesses, config, log, results: dict, save, smooth_limits=None) -> dict:
    """Every calling context of the module doc, on every scenario (one compile per context).

    Fills `results` one scenario at a time, calling `save()` after each. `smooth_limits`: the smooth
    design's in every context (None: the box-limited design).
    """
    b = smooth_limits
    vmap_design = jax.jit(jax.vmap(lambda p, g: design(p, config, initial=g, smooth_limits=b)))

    def traced(problem, guess, log_weights, m3, x0):
        return _TRACED(problem, guess, log_weights, m3, x0, config, b)

    def cost(log_weights, m3, x0, problem, guess):
        p = _with_inputs(problem, log_weights, m3, x0)
        d = design(p, config, initial=guess, smooth_limits=b)
        return trajectory_cost(p, d.states, d.controls), d

    value_and_grad = jax.jit(jax.value_and_grad(cost, argnums=(0, 1, 2), has_aux=True))
    for name, problem in problems.items():
        guess = guesses[name]
        inputs = _inputs(problem)
        rebuilt = _with_inputs(problem, *inputs)
        calls = {
            "eager": (problem, lambda: design(problem, config, initial=guess, smooth_limits=b)),
            "jit": (problem, lambda: _JIT_DESIGN(problem, config, initial=guess, smooth_limits=b)),
            "vmap_of_one": (problem, lambda: jax.tree.map(lambda a: a[0], vmap_design(
                jax.tree.map(lambda a: jnp.asarray(a)[None], problem),
                jax.tree.map(lambda a: a[None], guess)))),
            "traced_log_weights_m3_x0": (rebuilt, lambda: traced(problem, guess, *inputs)),
            "value_and_grad": (rebuilt, lambda: value_and_grad(*inputs, problem, guess)[0][1]),
        }
        records, seconds = {}, {}
        for context, (p, call) in calls.items():
            d, seconds[context] = _timed(call)
            records[context] = _record(p, d)
            log(f"{name} {context}: J {records[context]['J']:.15g}, {int(records[context]['clamped'].sum())} "
                f"clamped, {records[context]['status']} ({seconds[context]:.1f} s, compile included)")
        base = records["eager"]
        results[name] = {c: _compare(r, base) | {"first_call_s": seconds[c]} for c, r in records.items()}
        perturbations = _perturbations(problem, inputs, lambda moved: traced(problem, guess, *moved),
                                       records["traced_log_weights_m3_x0"])
        results[name]["perturbations"] = perturbations
        worst = max(abs(v["J_relative_difference"]) for v in perturbations.values())
        spread = max(abs(results[name][c]["J_relative_difference"]) for c in calls)
        log(f"{name}: contexts' largest |dJ|/J {spread:.2e}; perturbations' {worst:.2e}")
        save()
    return results


def _float32(problems, config, log) -> dict:
    results = {}
    for name, problem in problems.items():
        p32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32)
                           if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, problem)
        p32 = p32._replace(ts=problem.ts)
        guess = ilqr.initial_guess(p32, "lqr", config)
        d, seconds = _timed(lambda: _JIT_DESIGN(p32, config, initial=guess))
        results[name] = _record(p32, d)
        results[name] = {"J": results[name]["J"], "clamped": int(results[name]["clamped"].sum()),
                         "status": results[name]["status"], "kkt_residual": results[name]["kkt_residual"],
                         "first_call_s": seconds}
        log(f"{name} float32: J {results[name]['J']:.8g}, {results[name]['clamped']} clamped, "
            f"{results[name]['status']}")
    return results


def _parting(problem, guess, config, log) -> dict:
    """Two hover solves (log Q[0, 0] and one ulp above) stepped together: where they part."""
    inputs = _inputs(problem)
    other = _perturbed(inputs, "log_q00", "1ulp")
    start = jax.jit(lambda lw, m3, x0: initial_loop(_with_inputs(problem, lw, m3, x0), guess, config))
    step = jax.jit(lambda lw, m3, x0, loop: iteration(config, _with_inputs(problem, lw, m3, x0), loop))
    loops = [start(*inputs), start(*other)]
    low, high = problem.control_lower, problem.control_upper
    rows = []
    for attempt in range(1, config.max_iterations + 1):
        loops = [step(*inputs, loops[0]), step(*other, loops[1])]
        a, b = loops
        at_limit = [np.asarray((s.controls <= low) | (s.controls >= high)) for s in loops]
        rows.append({
            "iteration": attempt, "J": [float(a.cost), float(b.cost)],
            "max_control_difference": float(jnp.max(jnp.abs(a.controls - b.controls))),
            "clamped": [int(c.sum()) for c in at_limit],
            "clamped_set_difference": int(np.sum(at_limit[0] != at_limit[1])),
            "decisions": [{"accepted": int(s.accepted), "rollouts": int(s.rollouts), "mu": float(s.mu),
                           "alpha0": float(s.alpha0), "curvature_on": bool(s.curvature_on)} for s in loops],
        })
        if bool(a.done) and bool(b.done):
            break
    first_set = next((r["iteration"] for r in rows if r["clamped_set_difference"]), None)
    first_decision = next((r["iteration"] for r in rows if r["decisions"][0] != r["decisions"][1]), None)
    first_big = next((r["iteration"] for r in rows if r["max_control_difference"] > 1e-6), None)
    log(f"parting: first clamped-set difference at iteration {first_set}, first decision difference at "
        f"{first_decision}, controls 1e-6 apart from {first_big}")
    return {"first_clamped_set_difference": first_set, "first_decision_difference": first_decision,
            "first_control_difference_above_1e-6": first_big, "iterations": rows}


def _smooth(problems, guesses, config, sharpness, log) -> dict:
    """The smooth design: the traced context, its perturbations, convergence to the box design."""
    def traced(problem, guess, log_weights, m3, x0, b):
        return _TRACED(problem, guess, log_weights, m3, x0, config, b)

    results = {}
    for name, problem in problems.items():
        guess = guesses[name]
        inputs = _inputs(problem)
        rebuilt = _with_inputs(problem, *inputs)
        box_design = _JIT_DESIGN(problem, config, initial=guess)
        box_record = _record(problem, box_design)
        convergence = {}
        for b in sharpness:
            d = traced(problem, guess, *inputs, b)
            r = _record(rebuilt, d)
            span = np.asarray(problem.control_upper - problem.control_lower)
            gap = np.abs(np.asarray(d.controls) - np.asarray(box_design.controls)) / span
            convergence[_label(b)] = _compare(r, box_record) | {
                "controls_difference_over_range": float(gap.max())}
            if b == sharpness[0]:
                base = r
        perturbations = _perturbations(problem, inputs,
                                       lambda moved: traced(problem, guess, *moved, sharpness[0]), base)
        worst = max(abs(v["J_relative_difference"]) for v in perturbations.values())
        log(f"{name} smooth b = {_label(sharpness[0])}: perturbations' largest |dJ|/J {worst:.2e}; "
            "against the box "
            + ", ".join(f"b {k}: dJ/J {v['J_relative_difference']:.2e}" for k, v in convergence.items()))
        results[name] = {"sharpness": _label(sharpness[0]), "perturbations": perturbations,
                         "against_box_design": convergence}
    return results


def _active_set_polish(problems, guesses, config, log) -> dict:
    """The jitted design with `active_set_polish` against the default one, on every scenario."""
    polished = dataclasses.replace(config, active_set_polish=True)
    results = {}
    for name, problem in problems.items():
        base = _record(problem, _JIT_DESIGN(problem, config, initial=guesses[name]))
        record = _record(problem, _JIT_DESIGN(problem, polished, initial=guesses[name]))
        results[name] = _compare(record, base) | {"default_kkt_residual": base["kkt_residual"],
                                                  "default_status": base["status"]}
        log(f"{name} active_set_polish: dJ/J {results[name]['J_relative_difference']:.2e}, "
            f"{results[name]['clamped_set_difference']} controls' clamping changed, residual (dual) "
            f"{record['kkt_residual']:.2e} against {base['kkt_residual']:.2e}")
    return results


def _chattering(problem, config, log) -> dict:
    """Why the hover has many minima: its thrust angles at a limit, how often they switch sign from one
    step to the next, the vertical force P_i (cos eta_i - cos(lambda_i + eta_i)) they give up there (mean,
    N), and the perturbations' spread, with R as the paper's and scaled (`R_SCALES`)."""
    results = {}
    for label, scale in R_SCALES.items():
        p = problem._replace(weights=problem.weights._replace(R=problem.weights.R * jnp.asarray(scale)))
        guess = ilqr.initial_guess(p, "lqr", config)
        inputs = _inputs(p)
        d = _TRACED(p, guess, *inputs, config)
        base = _record(p, d)
        signs, at_limit = np.sign(np.asarray(d.controls)[:, 2:]), base["clamped"][:, 2:]
        switches = np.sum(at_limit[1:] & at_limit[:-1] & (signs[1:] != signs[:-1]), axis=0)
        controls, states = np.asarray(d.controls), np.asarray(d.states)[:len(d.controls)]
        pitch = states[:, [State.ETA1, State.ETA2]]  # the thrust's direction is lambda_i + eta_i (Eq. 7)
        given_up = controls[:, :2] * (np.cos(pitch) - np.cos(controls[:, 2:] + pitch))
        shed = np.where(at_limit, given_up, np.nan)  # the vertical force the thrust angle gives up, N
        spread = _perturbations(p, inputs, lambda moved: _TRACED(p, guess, *moved, config), base,
                                EPSILONS[:2])
        worst = max(abs(v["J_relative_difference"]) for v in spread.values())
        results[label] = {"R_scale": list(scale), "J": base["J"], "status": base["status"],
                          "thrust_angles_at_a_limit": [int(n) for n in at_limit.sum(axis=0)],
                          "sign_switches_at_the_limit": [int(n) for n in switches],
                          "vertical_force_shed_at_the_limit_N": [
                              float(np.nanmean(c)) if np.any(np.isfinite(c)) else None for c in shed.T],
                          "perturbations": spread, "largest_J_relative_difference": worst}
        log(f"chattering, {label}: {results[label]['thrust_angles_at_a_limit']} thrust angles at a limit, "
            f"{results[label]['sign_switches_at_the_limit']} sign switches between limits; perturbations' "
            f"largest |dJ|/J {worst:.2e}")
    return results


def _speed(problem, guess, config, sharpness, repeats, log) -> dict:
    """Run time of the jitted box-limited and smooth designs (compiled already), median of `repeats`."""
    inputs = _inputs(problem)
    out = {}
    for name, call in (("box", lambda: _TRACED(problem, guess, *inputs, config)),
                       ("smooth", lambda: _TRACED(problem, guess, *inputs, config, sharpness))):
        jax.block_until_ready(call())
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(call())
            samples.append(time.perf_counter() - start)
        out[name] = summary(samples)
    out["smooth_over_box"] = out["smooth"]["median_s"] / out["box"]["median_s"]
    log(f"speed: box {out['box']['median_s']:.2f} s, smooth {out['smooth']['median_s']:.2f} s "
        f"({out['smooth_over_box']:.2f}x)")
    return out


def _finite_differences(problem, config, sharpness, log, labels=("smooth",)) -> dict:
    """Central differences of the closed-loop tuning objective along the log-weights vs its gradient.

    Each step's two objectives are designed twice: from the LQR guess (as the
    gradient's own design) and warm-started at the unperturbed design (a
    continuation's last sharpness alone), which keeps a re-solve on that
    design's branch of local minima.
    """
    guess = ilqr.initial_guess(problem, "lqr", config)
    stack = lambda tree: jax.tree.map(lambda a: jnp.asarray(a)[None], tree)  # noqa: E731
    problems, initial = stack(problem), stack(guess)
    payloads = jnp.asarray([330.0])
    coefficients = ObjectiveCoefficients()
    weights = LogWeights.from_weights(problem.weights)
    rng = np.random.default_rng(0)
    direction = LogWeights(*(jnp.asarray(rng.standard_normal(np.shape(v))) for v in weights))
    norm = float(np.sqrt(sum(float(jnp.sum(v**2)) for v in direction)))
    direction = jax.tree.map(lambda v: v / norm, direction)
    out = {}
    for label in labels:
        b = sharpness if label == "smooth" else None
        (value, aux), grads = objective_and_grad(weights, problem.params, problems, initial, payloads,
                                                 coefficients, config=config, argnums=(0,), unverified="nan",
                                                 smooth_limits=b)
        slope = float(sum(jnp.sum(g * d) for g, d in zip(grads[0], direction)))

        def central(h, start, smooth_limits):
            f = [float(objective_value(jax.tree.map(lambda w, d: w + s * h * d, weights, direction),
                                       problem.params, problems, start, payloads, coefficients,
                                       config=config, smooth_limits=smooth_limits)[0]) for s in (1, -1)]
            return (f[0] - f[1]) / (2 * h)

        # Warm-started at the design, a continuation's earlier stages would leave it: its last stage alone.
        last = b[-1] if isinstance(b, tuple) else b
        rows = []
        for h in FD_STEPS:
            fd, warm = central(h, initial, b), central(h, aux["guess"], last)
            rows.append({"step": h, "central_difference": fd,
                         "relative_difference": abs(fd - slope) / abs(slope),
                         "central_difference_warm": warm,
                         "relative_difference_warm": abs(warm - slope) / abs(slope)})
        out[label] = {"objective": float(value), "gradient_along_direction": slope, "steps": rows,
                      "sharpness": None if b is None else _label(b),
                      "status": ilqr.status_name(aux["status"][0]),
                      "kkt_residual": float(aux["kkt_residual"][0])}
        log(f"finite differences, {label}: gradient {slope:.10g}; from the LQR guess " + ", ".join(
            f"h {r['step']:g}: {r['relative_difference']:.1e}" for r in rows) + "; warm-started " + ", ".join(
            f"h {r['step']:g}: {r['relative_difference_warm']:.1e}" for r in rows))
    return out


def main(argv=None) -> dict:
    args = parse_args(argv)
    started = provenance.start()
    command = (shlex.join(["python", "-m", "benchmarks.bench_optimum", *argv]) if argv is not None
               else provenance.command_line(output_dir=args.output.parent))
    log = lambda text: print(text, flush=True)  # noqa: E731
    config = ilqr.ILQRConfig(ts=args.ts, tolerance=args.tolerance, max_iterations=args.max_iterations)
    names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
    sharpness = [_sharpness(b) for b in args.sharpness.split(",")]
    problems = {n: scenarios.scenario_problem(n, duration=args.duration, ts=args.ts) for n in names}
    guesses = {n: ilqr.initial_guess(p, "lqr", config) for n, p in problems.items()}
    payload = {
        "suite": "duhsls_jax benchmarks", "section": "optimum", "command": command,
        "date_utc": started.date_utc, "machine": machine_info(),
        "settings": {"scenarios": names, "duration_s": args.duration, "ts": args.ts,
                     "steps": int(round(args.duration / args.ts)), "tolerance": args.tolerance,
                     "max_iterations": args.max_iterations, "sharpness": [_label(b) for b in sharpness],
                     "dtype": "float64",
                     "initial_guess": "lqr", "gradient": "implicit"},
        "notes": ("J_relative_difference: (J - J_ref)/J_ref, J the design's cost (Eq. 15), the reference "
                  "the eager design (contexts), the traced design at the unperturbed inputs "
                  "(perturbations) or "
                  "the box-limited design (against_box_design); clamped: controls at a limit; "
                  "clamped_set_difference: controls at a limit in one and not the other; first_call_s "
                  "includes the compile. The machine is shared: load averages are recorded."),
        "load_average_before": os.getloadavg(),
    }
    first, guess = problems[names[0]], guesses[names[0]]
    hover = problems.get("hover") or scenarios.scenario_problem("hover", duration=args.duration, ts=args.ts)
    def save():
        payload["load_average_after"] = os.getloadavg()
        payload["wall_s"] = time.perf_counter() - start
        write_json(args.output, payload, started, command=command)

    wanted = [p.strip() for p in args.parts.split(",") if p.strip()]
    contexts = {key: payload.setdefault(key, {}) if key in wanted else {}
                for key in ("contexts", "contexts_smooth")}
    parts = (("contexts", lambda: _contexts(problems, guesses, config, log, contexts["contexts"], save)),
             ("contexts_smooth", lambda: _contexts(problems, guesses, config, log,
                                                   contexts["contexts_smooth"], save, sharpness[0])),
             ("smooth", lambda: _smooth(problems, guesses, config, sharpness, log)),
             ("finite_differences", lambda: _finite_differences(first, config, sharpness[0], log)),
             ("parting", lambda: _parting(first, guess, config, log)),
             ("float32", lambda: _float32(problems, config, log)),
             ("speed", lambda: _speed(first, guess, config, sharpness[0], args.repeats, log)),
             ("finite_differences_box",
              lambda: _finite_differences(first, config, sharpness[0], log, ("box",))),
             ("active_set_polish", lambda: _active_set_polish(problems, guesses, config, log)),
             ("chattering", lambda: _chattering(hover, config, log)))
    start = time.perf_counter()
    for key, part in parts:
        if key not in wanted:
            continue
        payload[key] = part()
        save()
        log(f"wrote {args.output} ({key})")
    return payload


if __name__ == "__main__":
    main()
