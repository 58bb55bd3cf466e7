"""Tuning the cost weights Q, R, F by gradient descent through the iLQR solve and the closed loop.

A design for a scenario is the iLQR solution of that scenario's problem with
candidate weights; the design is scored by closed-loop runs of its online law
(`ilqr.ilqr_policy`) on one or more plants (`closed_loop_terms`,
`ObjectiveCoefficients`). The weights are positive diagonals, optimised in
log coordinates (`LogWeights`) by optax.

Gradients of the score w.r.t. the weights (and the initial state and the
design model's parameters, e.g. the payload mass m3) go through the solve
by the implicit function theorem or by unrolled iterations
(`design_gradient.design(..., gradient=...)`).

On the nominal plant without disturbance the closed loop reproduces the open
loop, so the gains only matter on perturbed plants: the training set flies
every design on plants with other payload masses too (`TuningConfig`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import ilqr
from .cost import CostWeights, paper_weights
from .design_gradient import GRADIENTS, Design, design
from .dynamics import hover_control
from .params import DEG, Params, control_limits
from .simulation import simulate

_THETA1, _THETA2 = 3, 4  # state indices of the swing angles


class LogWeights(NamedTuple):
    """Log-diagonals of the cost weights: Q = diag(exp(log_q)), and so on (positive by construction)."""

    log_q: jnp.ndarray  # (14,), log of diag Q
    log_r: jnp.ndarray  # (4,), log of diag R
    log_f: jnp.ndarray  # (14,), log of diag F

    @classmethod
    def from_weights(cls, weights: CostWeights) -> LogWeights:
        """The log-diagonals of `weights` (off-diagonal entries are dropped)."""
        return cls(*(jnp.log(jnp.diag(m)) for m in weights))

    def to_weights(self) -> CostWeights:
        return CostWeights(*(jnp.diag(jnp.exp(v)) for v in self))

    def to_dict(self) -> dict[str, list[float]]:
        """The diagonals of Q, R, F as plain floats (for JSON)."""
        return {name: np.exp(np.asarray(v)).tolist() for name, v in zip(("Q", "R", "F"), self)}

    @classmethod
    def from_dict(cls, data: dict) -> LogWeights:
        return cls(*(jnp.log(jnp.asarray(data[name], dtype=float)) for name in ("Q", "R", "F")))


def paper_log_weights(dtype=None) -> LogWeights:
    """The starting point: the paper's Q and R, F = Q."""
    return LogWeights.from_weights(paper_weights(dtype=dtype))


class ObjectiveCoefficients(NamedTuple):
    """Coefficients of the outer objective (`weighted_objective`); defaults make each term 1 at its scale.

    Scales: 1 m RMS position error, 5 deg RMS swing error, a thrust peak 10 %
    of hover thrust above hover, 10 deg/s RMS thrust-angle rate.
    """

    tracking: float = 1.0  # per m^2 of mean squared position error
    swing: float = 1.0 / (5.0 * DEG) ** 2  # per rad^2 of mean squared theta1, theta2 error
    peak_thrust: float = 10.0  # per unit of smooth-max (P - P_hover) / P_hover
    thrust_angle_rate: float = 1.0 / (10.0 * DEG) ** 2  # per (rad/s)^2 of mean squared lambda rate
    temperature: float = 0.01  # of the smooth max, in units of hover thrust


class ClosedLoopTerms(NamedTuple):
    """The unweighted terms of the outer objective for one closed-loop run."""

    tracking: jnp.ndarray  # mean over k of |(x_s, y_s) - (x_c, y_c)|^2, m^2
    swing: jnp.ndarray  # mean over k of (theta1 - theta1c)^2 + (theta2 - theta2c)^2, rad^2
    peak_thrust: jnp.ndarray  # smooth max over k, i of (P_i - P_hover_i) / P_hover_i, -
    thrust_angle_rate: jnp.ndarray  # mean over k of |lambda_{k+1} - lambda_k|^2 / Ts^2, (rad/s)^2


def closed_loop_terms(states, controls, reference, hover_thrust, ts, temperature) -> ClosedLoopTerms:
    """The objective's terms for states (N + 1, 14), applied controls (N, 4), reference (N + 1, 14).

    The smooth max is a log-mean-exp, T log(mean exp(z / T)): between the mean
    and the max of z, within T log(2N) of the max.
    """
    position = states[:, :2] - reference[:, :2]
    swing = states[:, _THETA1:_THETA2 + 1] - reference[:, _THETA1:_THETA2 + 1]
    excess = (controls[:, :2] - hover_thrust) / hover_thrust
    smooth_max = temperature * (jax.nn.logsumexp(excess / temperature) - math.log(excess.size))
    rate = jnp.diff(controls[:, 2:], axis=0) / ts
    return ClosedLoopTerms(
        tracking=jnp.mean(jnp.sum(position**2, axis=1)),
        swing=jnp.mean(jnp.sum(swing**2, axis=1)),
        peak_thrust=smooth_max,
        thrust_angle_rate=jnp.mean(jnp.sum(rate**2, axis=1)) if rate.shape[0] else jnp.zeros_like(smooth_max),
    )


def weighted_objective(terms: ClosedLoopTerms, coefficients: ObjectiveCoefficients):
    """c_e tracking + c_theta swing + c_P peak_thrust + c_lambda thrust_angle_rate."""
    return (coefficients.tracking * terms.tracking + coefficients.swing * terms.swing
            + coefficients.peak_thrust * terms.peak_thrust
            + coefficients.thrust_angle_rate * terms.thrust_angle_rate)


# ---------------------------------------------------------------------------- the design


def with_design_params(problem: ilqr.ILQRProblem, weights: CostWeights, params: Params) -> ilqr.ILQRProblem:
    """`problem` with new weights and design params (and their hover control reference and limits)."""
    dtype = problem.initial_state.dtype
    u_ref = jnp.broadcast_to(hover_control(params, dtype), problem.control_ref.shape)
    return problem._replace(weights=weights, params=params, control_ref=u_ref,
                            control_lower=control_limits(params, dtype)[0],
                            control_upper=control_limits(params, dtype)[1])


def closed_loop_objective(design_: Design, problem: ilqr.ILQRProblem, plant: Params, coefficients, *,
                          ts: float, integrator: str = "rk4", initial_offset=None, wind=None):
    """The weighted objective of one closed-loop run of the design's online law on `plant`.

    Returns (objective, ClosedLoopTerms). The plant starts at the problem's
    initial state plus `initial_offset` (14,), optionally in `wind`.
    """
    x0 = problem.initial_state if initial_offset is None else problem.initial_state + initial_offset
    run = simulate(ilqr.ilqr_policy(design_), x0, plant, steps=problem.control_ref.shape[0],
                   dt=ts, method=integrator, wind=wind)
    hover = hover_control(plant, x0.dtype)[:2]
    terms = closed_loop_terms(run.states, run.controls, problem.reference, hover, ts,
                              coefficients.temperature)
    return weighted_objective(terms, coefficients), terms


def training_objective(log_weights: LogWeights, design_params: Params, problems: ilqr.ILQRProblem,
                       initial_controls, plant_payloads, coefficients: ObjectiveCoefficients, *,
                       config: ilqr.ILQRConfig, gradient: str = "implicit"):
    """Sum over scenarios of the mean over plants of the closed-loop objective.

    Args:
        log_weights: the candidate weights.
        design_params: the design model's parameters (the plants are these
            with m3 replaced by each of `plant_payloads`).
        problems: the scenarios' problems stacked on a leading axis S (initial
            states, references; their weights, params, control references and
            limits are replaced).
        initial_controls: (S, N, 4) solver starts.
        plant_payloads: (P,) plant payload masses, kg.
        coefficients: the objective's coefficients.
        config: static solver settings; gradient: "implicit" or "unrolled".

    Returns:
        (objective, aux) with aux = {"per_scenario": (S,), "controls": (S, N, 4),
        "status": (S,)}.
    """
    weights = log_weights.to_weights()

    def one_scenario(problem, u0):
        problem = with_design_params(problem, weights, design_params)
        design_ = design(problem, u0, config, gradient)

        def one_plant(m3):
            plant = dataclasses.replace(design_params, m3=m3)
            return closed_loop_objective(design_, problem, plant, coefficients, ts=config.ts,
                                         integrator=config.integrator)[0]

        return jnp.mean(jax.vmap(one_plant)(plant_payloads)), design_.controls, design_.status

    per_scenario, controls, status = jax.vmap(one_scenario)(problems, initial_controls)
    return jnp.sum(per_scenario), {"per_scenario": per_scenario, "controls": controls, "status": status}


@functools.partial(jax.jit, static_argnames=("config", "gradient"))
def objective_value(log_weights, design_params, problems, initial_controls, plant_payloads, coefficients,
                    *, config, gradient="implicit"):
    """Jitted `training_objective` (forward only)."""
    return training_objective(log_weights, design_params, problems, initial_controls, plant_payloads,
                              coefficients, config=config, gradient=gradient)


@functools.partial(jax.jit, static_argnames=("config", "gradient"))
def objective_and_grad(log_weights, design_params, problems, initial_controls, plant_payloads, coefficients,
                       *, config, gradient="implicit"):
    """((objective, aux), (d/d log_weights, d/d design_params, d/d problems)), jitted.

    Changing the weights, params or problems' values does not recompile.
    """
    return jax.value_and_grad(training_objective, argnums=(0, 1, 2), has_aux=True)(
        log_weights, design_params, problems, initial_controls, plant_payloads, coefficients,
        config=config, gradient=gradient,
    )


# ---------------------------------------------------------------------------- the optimiser


class StepRecord(NamedTuple):
    """One entry of the optimisation history."""

    step: int
    objective: float  # at the weights before this step's update
    grad_norm: float  # of d objective / d log-weights (NaN when skipped)
    skipped: bool  # True: a non-finite objective or gradient, no update made
    reason: str  # why it was skipped ("" when not)

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self._asdict().items()}


def optimise(value_and_grad, initial: LogWeights, *, steps: int, learning_rate: float, patience: int,
             optimizer=None, checkpoint=None, checkpoint_every: int = 5, progress=None):
    """Gradient descent on the log-weights with optax (Adam by default).

    Args:
        value_and_grad: log_weights -> (objective, gradient LogWeights).
        initial: the starting log-weights.
        steps: the most updates to try.
        learning_rate: Adam's step size (in log-weight units) when `optimizer` is None.
        patience: stop after this many steps without a new best objective.
        optimizer: an optax GradientTransformation (default `optax.adam`).
        checkpoint: called as checkpoint(step, best_log_weights, history)
            every `checkpoint_every` steps and at the end.
        progress: called with one line of text per step.

    Returns:
        (best log-weights, history: list of StepRecord). A non-finite
        objective or gradient skips the update and is recorded, never hidden.
    """
    import optax

    optimizer = optimizer or optax.adam(learning_rate)
    weights, state = initial, optimizer.init(initial)
    best, best_value, since_best, history = initial, math.inf, 0, []
    for step in range(steps):
        value, grad = value_and_grad(weights)
        value = float(value)
        grad_norm = float(jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree_util.tree_leaves(grad))))
        finite = math.isfinite(value) and math.isfinite(grad_norm)
        reason = ("" if finite else "non-finite objective" if not math.isfinite(value)
                  else "non-finite gradient")
        history.append(StepRecord(step, value, grad_norm, not finite, reason))
        if finite and value < best_value:
            best, best_value, since_best = weights, value, 0
        else:
            since_best += 1
        if progress:
            mark = f"  SKIPPED ({reason})" if reason else ""
            progress(f"tune: step {step:3d}  objective {value:.6g}  |grad| {grad_norm:.3g}  "
                     f"best {best_value:.6g}{mark}")
        if finite:
            # optax mixes weakly typed scalars with the weights; strict promotion refuses that.
            with jax.numpy_dtype_promotion("standard"):
                updates, state = optimizer.update(grad, state, weights)
                weights = optax.apply_updates(weights, updates)
        if checkpoint and (step + 1) % checkpoint_every == 0:
            checkpoint(step, best, history)
        if since_best >= patience:
            if progress:
                progress(f"tune: no improvement for {patience} steps: stopping")
            break
    if checkpoint:
        checkpoint(len(history) - 1, best, history)
    return best, history


# ---------------------------------------------------------------------------- the tuning run


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """Settings of `run_tuning` (all written into tuning.json).

    Attributes:
        scenarios: training scenarios (`scenarios.SCENARIOS` names).
        plant_payloads: m3 of the training plants, kg: every design flies on
            each (nominal 300 kg and +-10 %; the held-out set keeps 240 and 380).
        duration, ts, integrator: horizon (s), sampling time (s), integrator.
        gradient: "implicit" or "unrolled".
        steps, learning_rate, patience, checkpoint_every: the optax loop.
        max_iterations, tolerance: the forward solver ("implicit").
        unrolled_iterations: K of the unrolled solve ("unrolled").
        coefficients: the outer objective.
        heldout_payloads: plant m3 of the held-out payload cases, kg.
        montecarlo_payloads, montecarlo_draws: the reduced Monte Carlo
            (hover, nominal design, payloads x random initial disturbances).
        montecarlo_position, montecarlo_angle: disturbance half-widths, m and rad.
        winds: evaluate the paper's wind profiles (hover) too.
        seed: of the Monte Carlo disturbances.
    """

    scenarios: tuple[str, ...] = ("hover", "tracking1", "tracking2")
    plant_payloads: tuple[float, ...] = (300.0, 270.0, 330.0)
    duration: float = 10.0
    ts: float = 0.05
    integrator: str = "rk4"
    gradient: str = "implicit"
    steps: int = 30
    learning_rate: float = 0.1
    patience: int = 8
    checkpoint_every: int = 5
    max_iterations: int = 60
    tolerance: float = 1e-9
    unrolled_iterations: int = 15
    coefficients: ObjectiveCoefficients = ObjectiveCoefficients()
    heldout_payloads: tuple[float, ...] = (240.0, 380.0)
    montecarlo_payloads: tuple[float, ...] = (250.0, 320.0, 370.0)
    montecarlo_draws: int = 3
    montecarlo_position: float = 1.0
    montecarlo_angle: float = 3.0 * DEG
    winds: bool = True
    seed: int = 0

    def __post_init__(self):
        if self.gradient not in GRADIENTS:
            raise ValueError(f"gradient {self.gradient!r} is unknown: use one of {GRADIENTS}")
        if not self.ts > 0 or int(round(self.duration / self.ts)) < 2:
            raise ValueError(f"duration {self.duration} s must hold at least two steps of ts {self.ts} s")

    def solver(self) -> ilqr.ILQRConfig:
        iterations = self.max_iterations if self.gradient == "implicit" else self.unrolled_iterations
        return ilqr.ILQRConfig(ts=self.ts, integrator=self.integrator, max_iterations=iterations,
                               tolerance=self.tolerance)


QUICK = TuningConfig(duration=1.0, ts=0.1, steps=3, max_iterations=30, unrolled_iterations=8,
                     montecarlo_payloads=(260.0, 340.0), montecarlo_draws=2, winds=False)


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


_design_jit = jax.jit(design, static_argnames=("config", "gradient"))


@functools.partial(jax.jit, static_argnames=("ts", "integrator", "wind"))
def _evaluate(design_, problem, plants, offsets, coefficients, *, ts, integrator, wind=None):
    """Closed-loop objectives of one design on a batch of (plant, initial offset) pairs."""
    def one(plant, offset):
        return closed_loop_objective(design_, problem, plant, coefficients, ts=ts, integrator=integrator,
                                     initial_offset=offset, wind=wind)[0]

    return jax.vmap(one)(plants, offsets)


def heldout_evaluation(log_weights: LogWeights, config: TuningConfig, params: Params | None = None) -> dict:
    """Objective values of the design with `log_weights` on cases the tuning did not see.

    Cases: each training scenario on plants with m3 = `heldout_payloads`
    ("<scenario>_payload<m3>"), hover in each of the paper's wind profiles
    ("hover_wind_<name>", if `winds`), and a reduced Monte Carlo ("montecarlo":
    the mean over hover with m3 in `montecarlo_payloads` x `montecarlo_draws`
    uniform initial disturbances, the nominal design flown on all).
    Returns {case: objective}.
    """
    from . import scenarios
    from .wind import paper_wind_profiles

    params = params or Params()
    solver = dataclasses.replace(config.solver(), max_iterations=config.max_iterations, differentiable=False)
    weights = log_weights.to_weights()
    zero = jnp.zeros((1, 14))
    out = {}
    for name in config.scenarios + (() if "hover" in config.scenarios else ("hover",)):
        problem = scenarios.scenario_problem(name, duration=config.duration, ts=config.ts, params=params,
                                             weights=weights)
        guess = ilqr.initial_guess(problem, "lqr", solver).controls
        design_ = _design_jit(problem, guess, solver, "implicit")
        kwargs = {"ts": config.ts, "integrator": config.integrator}
        if name in config.scenarios:
            for m3 in config.heldout_payloads:
                plant = _stack([params.replace(m3=m3)])
                out[f"{name}_payload{m3:g}"] = float(_evaluate(design_, problem, plant, zero,
                                                               config.coefficients, **kwargs)[0])
        if name != "hover":
            continue
        if config.winds:
            for wind_name, wind in paper_wind_profiles().items():
                out[f"hover_wind_{wind_name}"] = float(_evaluate(
                    design_, problem, _stack([params]), zero, config.coefficients, wind=wind, **kwargs)[0])
        rng = np.random.default_rng(config.seed)
        n = config.montecarlo_draws
        offsets = np.zeros((n, 14))
        offsets[:, :2] = rng.uniform(-config.montecarlo_position, config.montecarlo_position, (n, 2))
        offsets[:, 2:7] = rng.uniform(-config.montecarlo_angle, config.montecarlo_angle, (n, 5))
        plants = _stack([params.replace(m3=m3) for m3 in config.montecarlo_payloads for _ in range(n)])
        offsets = jnp.asarray(np.tile(offsets, (len(config.montecarlo_payloads), 1)))
        values = _evaluate(design_, problem, plants, offsets, config.coefficients, **kwargs)
        out["montecarlo"] = float(jnp.mean(values))
    return out


def _plot_objective(history, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r.step for r in history if not r.skipped]
    values = [r.objective for r in history if not r.skipped]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, values, "o-", ms=3)
    for r in history:
        if r.skipped:
            ax.axvline(r.step, color="tab:red", lw=0.8, ls=":")
    ax.set_xlabel("step")
    ax.set_ylabel("training objective")
    ax.set_title("Weight tuning (red: skipped, non-finite)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _summary(result: dict) -> str:
    held = result["heldout"]
    cases = [k for k in held if k != "total"]
    wins = [k for k in cases if held[k]["tuned"] < held[k]["paper"]]
    losses = [k for k in cases if held[k]["tuned"] > held[k]["paper"]]
    s = result["settings"]
    hist = [h for h in result["history"] if not h["skipped"]]
    lines = [
        "# Weight tuning",
        "",
        f"Training: {', '.join(s['scenarios'])} on plants m3 = {s['plant_payloads']} kg, "
        f"{s['duration']} s at Ts {s['ts']} s, {s['gradient']} gradients, {len(result['history'])} steps "
        f"({sum(h['skipped'] for h in result['history'])} skipped).",
        f"Training objective: {hist[0]['objective']:.6g} (paper weights) -> best "
        f"{min(h['objective'] for h in hist):.6g}." if hist else "No finite step.",
        "",
        "| held-out case | paper | tuned | change |",
        "|---|---|---|---|",
    ]
    for k in cases + ["total"]:
        p, t = held[k]["paper"], held[k]["tuned"]
        lines.append(f"| {k} | {p:.6g} | {t:.6g} | {100 * (t - p) / abs(p):+.1f} % |")
    lines += [
        "",
        f"The tuned weights win on {len(wins)} of {len(cases)} held-out cases"
        + (f" ({', '.join(wins)})" if wins else "") + f" and lose on {len(losses)}"
        + (f" ({', '.join(losses)})" if losses else "") + ".",
        "Lower is better; each value is the same outer objective as in training (tracking, swing, "
        "peak thrust, thrust-angle rate terms, see `tuning.ObjectiveCoefficients`). The held-out runs "
        f"last {s['duration']} s: wind events after that time (the step at 25 s, the gust at 20-25 s) "
        "are not in them.",
        "",
    ]
    return "\n".join(lines)


def run_tuning(config: TuningConfig, out_dir, *, progress=None) -> dict:
    """Tune the weights, evaluate them held out, write DIR/tuning.json, objective.png, summary.md.

    Returns the dict written to tuning.json: `weights` (Q, R, F diagonals,
    the best found), `history`, `heldout.<case>.<paper|tuned>` and
    `heldout.total.<paper|tuned>`, `settings`, `timing_s`, `solver_status`.
    """
    import json
    import time
    from pathlib import Path

    from . import scenarios

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    params = Params()
    solver = config.solver()
    problems = [scenarios.scenario_problem(n, duration=config.duration, ts=config.ts, params=params)
                for n in config.scenarios]
    guess_solver = dataclasses.replace(solver, differentiable=False)
    controls = jnp.stack([ilqr.initial_guess(p, "lqr", guess_solver).controls for p in problems])
    problems = _stack(problems)
    payloads = jnp.asarray(config.plant_payloads)
    state = {"controls": controls, "status": None, "step_s": []}

    def value_and_grad(log_weights):
        t0 = time.perf_counter()
        (value, aux), grads = objective_and_grad(log_weights, params, problems, state["controls"], payloads,
                                                 config.coefficients, config=solver, gradient=config.gradient)
        value = float(value)
        state["step_s"].append(time.perf_counter() - t0)
        state["status"] = [ilqr.status_name(s) for s in np.asarray(aux["status"]).round().astype(int)]
        # Warm start the next solve, implicit path only: an unrolled solve started at its optimum stops
        # after one Gauss-Newton step, and its derivative is then that step's, not the optimum's.
        finite = math.isfinite(value) and bool(jnp.all(jnp.isfinite(aux["controls"])))
        if config.gradient == "implicit" and finite:
            state["controls"] = aux["controls"]
        return value, grads[0]

    def checkpoint(step, best, history):
        data = {"step": step, "weights": best.to_dict(), "history": [r.to_dict() for r in history]}
        (out / "checkpoint.json").write_text(json.dumps(data, indent=2) + "\n")

    initial = paper_log_weights()
    best, history = optimise(value_and_grad, initial, steps=config.steps, learning_rate=config.learning_rate,
                             patience=config.patience, checkpoint=checkpoint,
                             checkpoint_every=config.checkpoint_every, progress=progress)
    tuning_s = time.perf_counter() - start
    if progress:
        progress("tune: held-out evaluation")
    t0 = time.perf_counter()
    paper, tuned = heldout_evaluation(initial, config, params), heldout_evaluation(best, config, params)
    heldout = {k: {"paper": paper[k], "tuned": tuned[k]} for k in paper}
    heldout["total"] = {"paper": sum(paper.values()), "tuned": sum(tuned.values())}
    heldout_s = time.perf_counter() - t0
    settings = {k: (v._asdict() if isinstance(v, ObjectiveCoefficients) else v)
                for k, v in dataclasses.asdict(config).items()}
    settings["coefficients"] = config.coefficients._asdict()
    settings["dtype"] = str(controls.dtype)
    settings["device"] = jax.devices()[0].device_kind
    result = {
        "weights": best.to_dict(),
        "paper_weights": initial.to_dict(),
        "history": [r.to_dict() for r in history],
        "heldout": heldout,
        "solver_status": state["status"],
        "settings": settings,
        "timing_s": {
            "first_step_with_compile": state["step_s"][0] if state["step_s"] else None,
            "per_step_after_first": float(np.mean(state["step_s"][1:])) if len(state["step_s"]) > 1 else None,
            "tuning": tuning_s,
            "heldout": heldout_s,
            "total": time.perf_counter() - start,
        },
    }
    (out / "tuning.json").write_text(json.dumps(result, indent=2) + "\n")
    _plot_objective(history, out / "objective.png")
    (out / "summary.md").write_text(_summary(result))
    return result


def add_arguments(parser) -> None:
    """The options of `duhsls tune`."""
    parser.add_argument("--out", default="tuning", help="output directory")
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps (default 30, quick 3)")
    parser.add_argument("--learning-rate", type=float, default=None, help="Adam step, log-weight units")
    parser.add_argument("--duration", type=float, default=None, help="horizon of every scenario, s")
    parser.add_argument("--ts", type=float, default=None, help="sampling time, s")
    parser.add_argument("--gradient", choices=GRADIENTS, default=None, help="gradient path")
    parser.add_argument("--quick", action="store_true", help="tiny settings for a smoke run")


def run(args) -> int:
    """`duhsls tune`: run `run_tuning` with the options; print the held-out totals."""
    import sys

    config = QUICK if args.quick else TuningConfig()
    changes = {"steps": args.steps, "learning_rate": args.learning_rate, "duration": args.duration,
               "ts": args.ts, "gradient": args.gradient}
    config = dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})
    result = run_tuning(config, args.out, progress=lambda m: print(m, file=sys.stderr, flush=True))
    total = result["heldout"]["total"]
    print(f"tune: held-out total objective: paper {total['paper']:.6g}, tuned {total['tuned']:.6g}; "
          f"wrote {args.out}/tuning.json, objective.png, summary.md")
    return 0
