"""Tuning the cost weights Q, R, F by gradient descent through the iLQR solve and the closed loop: the run.

`objective` holds the objective (closed-loop scores of iLQR designs,
differentiable in the log-weights) and its optax loop; this module runs a
tuning as `duhsls tune` does: the training set (`TuningConfig`), the held-out
evaluation, the checkpoints, report and figure.

On the nominal plant without disturbance the closed loop reproduces the open
loop, so the gains only matter on perturbed plants: the training set flies
every design on plants with other payload masses too (`TuningConfig`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ... import provenance
from ...control import ilqr, mpc
from ...control.ilqr.gradient import GRADIENTS, design, sharpness_stages
from ...control.ilqr.kkt import UNVERIFIED
from ...model.geometry import ANGLES, NUM_STATES, POSITION
from ...model.params import DEG, Params
from ...model.wind import paper_wind_profiles
from ...validation import check_memory, horizon_steps, solve_memory_bytes
from .. import run_folder, scenarios
from ..files import strict_json, write_json, write_text
from ..progress import ProgressCallback, notify
from . import mpc as mpc_tuning
from .objective import (
    LogWeights,
    ObjectiveCoefficients,
    OptimiserState,
    StepRecord,
    closed_loop_objective,
    objective_and_grad,
    optimise,
    paper_log_weights,
)
from .step import TrainingState, training_step, unverified_designs

CONTROLLERS = ("ilqr", "mpc")
# The receding horizon of a `controller="mpc"` tuning: `MPCConfig()` (horizon 200, a re-plan every 10
# samples, one iteration each, 50 for the first plan) with every re-plan an unrolled scan, so that the
# closed loop is differentiable (its line search tries every step size at once: `ILQRConfig.differentiable`).
TUNED_MPC = mpc.MPCConfig(solver=ilqr.ILQRConfig(integrator=mpc.PREDICTION_INTEGRATOR, differentiable=True))


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """Settings of `run_tuning` (all written into tuning.json).

    Attributes:
        controller: "ilqr" (default): the weights of the paper's iLQR
            design, flown with its online law; "mpc": the weights Q, R of
            the receding horizon `mpc` (F is its LQR value), flown as it
            re-plans, the gradient through its whole closed loop
            (`tuning.mpc`; `gradient`, `unverified`, `retries`,
            `max_iterations`, `tolerance` and `unrolled_iterations` are then
            unused).
        mpc: the receding horizon's settings (`controller="mpc"`); its
            solver must be `differentiable`, its ts is replaced by `ts`, its
            horizon and re-plan interval are cut to the flight's length.
        scenarios: training scenarios (`scenarios.SCENARIOS` names), each
            solved and differentiated on its own (one compiled program for
            all: they have the same shapes). At the paper's 50 s, Ts = 0.01 s
            the tracking problems' solves reach no stationary point (after
            300 iterations J still falls by 1e-7 of itself per iteration and
            the relative KKT residual is 4: docs/tuning.md), so their designs
            have no exact implicit gradient: see `unverified`.
        heldout_scenarios: the scenarios evaluated held out (each on the
            `heldout_payloads`; the training scenarios are added).
        plant_payloads: m3 of the training plants, kg: every design flies on
            each (nominal 300 kg and +-10 %; the held-out set keeps 240 and 380).
        duration, ts, integrator: horizon (s), sampling time (s), integrator.
        gradient: "implicit" or "unrolled".
        unverified: the reverse pass of a design that is not a verified
            optimum ("implicit" only; `ilqr.design`): "gauss_newton" (default),
            the Gauss-Newton KKT system's cotangents, an approximate descent
            direction (its cosine with the exact gradient on the 50 s
            hover: benchmarks/results/gauss_newton.json); "nan", no gradient (the
            step is retried, then skipped). Which designs got it is in
            `design_status_per_step` and the progress output.
        steps, learning_rate, patience, checkpoint_every: the optax loop.
        max_iterations, tolerance: the forward solver ("implicit").
        retries: a step whose design has no gradient (the solve from the
            previous step's design stopped short of a verified optimum, so
            its cotangents are NaN) but a finite objective is solved again
            at the same weights from the design it reached, up to this many
            times, before the step is skipped ("implicit" only; every
            attempt's statuses and KKT residuals are in tuning.json's
            `design_status_per_step`, for the steps this run made).
        unrolled_iterations: K of the unrolled solve ("unrolled").
        smooth_limits: None (box-limited designs) or the sharpness of the
            smooth squashing of the control limits, or a tuple of increasing
            ones (a continuation, run once for the first warm starts; the
            steps design at its last sharpness; `ilqr.design`'s
            `smooth_limits`): the training designs, and the held-out
            evaluation's, are then differentiable maps of the weights
            (docs/solver.md, "Which optimum").
        coefficients: the outer objective.
        heldout_payloads: plant m3 of the held-out payload cases, kg.
        montecarlo_payloads, montecarlo_draws: the reduced Monte Carlo
            (hover, nominal design, payloads x random initial disturbances).
        montecarlo_position, montecarlo_angle: disturbance half-widths, m and rad.
        winds: evaluate the paper's wind profiles (hover) too.
        seed: of the Monte Carlo disturbances.
    """

    controller: str = "ilqr"
    mpc: mpc.MPCConfig = TUNED_MPC
    scenarios: tuple[str, ...] = ("hover", "tracking1", "tracking2")
    heldout_scenarios: tuple[str, ...] = ("hover", "tracking1", "tracking2")
    plant_payloads: tuple[float, ...] = (300.0, 270.0, 330.0)
    duration: float = 50.0
    ts: float = 0.01
    integrator: str = "rk4"
    gradient: str = "implicit"
    unverified: str = "gauss_newton"
    steps: int = 15
    learning_rate: float = 0.1
    patience: int = 8
    checkpoint_every: int = 5
    max_iterations: int = 100
    retries: int = 1
    tolerance: float = 1e-9
    unrolled_iterations: int = 15
    smooth_limits: float | tuple[float, ...] | None = None
    coefficients: ObjectiveCoefficients = ObjectiveCoefficients()
    heldout_payloads: tuple[float, ...] = (240.0, 380.0)
    montecarlo_payloads: tuple[float, ...] = (250.0, 320.0, 370.0)
    montecarlo_draws: int = 3
    montecarlo_position: float = 1.0
    montecarlo_angle: float = 3.0 * DEG
    winds: bool = True
    seed: int = 0

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller {self.controller!r} is unknown: use one of {CONTROLLERS}")
        if self.controller == "mpc" and not self.mpc.solver.differentiable:
            raise ValueError("an MPC tuning needs mpc.solver.differentiable = True: the gradient goes "
                             "through every re-plan's unrolled iterations")
        if self.controller == "mpc" and self.smooth_limits is not None:
            raise ValueError(f"smooth_limits = {self.smooth_limits!r} shapes iLQR designs; the receding "
                             "horizon's plans have box limits: leave it None with controller='mpc'")
        if self.gradient not in GRADIENTS:
            raise ValueError(f"gradient {self.gradient!r} is unknown: use one of {GRADIENTS}")
        if self.unverified not in UNVERIFIED:
            raise ValueError(f"unverified {self.unverified!r} is unknown: use one of {UNVERIFIED}")
        horizon_steps(self.duration, self.ts, at_least=2)
        if self.smooth_limits is not None:
            sharpness_stages(self.smooth_limits)
        for name in ("scenarios", "heldout_scenarios"):
            unknown = [n for n in getattr(self, name) if n not in scenarios.SCENARIOS]
            if unknown or not self.scenarios:
                raise ValueError(f"{name} = {getattr(self, name)!r}: use some of {scenarios.SCENARIOS}")
        # A repeated scenario or payload would count the same case twice in a mean taken over cases.
        for name in ("scenarios", "heldout_scenarios", "plant_payloads", "heldout_payloads",
                     "montecarlo_payloads"):
            values = getattr(self, name)
            repeated = [v for i, v in enumerate(values) if v in values[:i]]
            if repeated:
                raise ValueError(f"{name} = {values!r} repeat {repeated[0]!r}: give each once")

    @property
    def training_sharpness(self) -> float | None:
        """The training steps' smooth_limits: the continuation's last sharpness (each step is warm-started
        from the designs before it; the continuation runs once, for the first warm starts), or None."""
        return None if self.smooth_limits is None else sharpness_stages(self.smooth_limits)[-1]

    def solver(self) -> ilqr.ILQRConfig:
        """The iLQR settings of the designs ("unrolled": `unrolled_iterations` of them)."""
        iterations = self.max_iterations if self.gradient == "implicit" else self.unrolled_iterations
        return ilqr.ILQRConfig(ts=self.ts, integrator=self.integrator, max_iterations=iterations,
                               tolerance=self.tolerance)

    def mpc_config(self) -> mpc.MPCConfig:
        """The receding horizon flown (`controller="mpc"`): `mpc` at `ts`, cut to the flight's samples."""
        horizon = min(self.mpc.horizon, horizon_steps(self.duration, self.ts, at_least=2))
        return dataclasses.replace(self.mpc, horizon=horizon,
                                   replan_interval=min(self.mpc.replan_interval, horizon),
                                   solver=dataclasses.replace(self.mpc.solver, ts=self.ts))


# A smoke run (`duhsls tune --quick`): the hover only, 1 s at Ts = 0.1 s, one plant, three steps, a small
# held-out set without the wind cases. The tests use the same setting, so they compile its objective once.
QUICK = TuningConfig(scenarios=("hover",), plant_payloads=(330.0,), duration=1.0, ts=0.1, steps=3,
                     checkpoint_every=1, max_iterations=40, tolerance=1e-12, unrolled_iterations=10,
                     heldout_scenarios=("hover",), heldout_payloads=(240.0,), montecarlo_payloads=(300.0,),
                     montecarlo_draws=1, winds=False,
                     mpc=dataclasses.replace(TUNED_MPC, horizon=4, replan_interval=2, warmup_iterations=5))
# `duhsls tune --controller mpc` without --quick: the hover's first 10 s on the training plants, ten steps.
# A gradient of the 50 s closed loop takes minutes per plant on one core (docs/tuning.md).
MPC_TUNING = TuningConfig(controller="mpc", scenarios=("hover",), duration=10.0, steps=10)


def stack_trees(trees):
    """Stack pytrees of the same structure along a new leading axis (a batch of problems)."""
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


_design_jit = jax.jit(design, static_argnames=("config", "gradient"))

def skipped_wind_cases(config: TuningConfig) -> list[str]:
    """The held-out wind cases left out because their disturbance starts (`onset`) at or after the horizon.

    A wind that blows from t = 0 (onset 0) is never left out.
    """
    if not config.winds:
        return []
    return [f"hover_wind_{name}" for name, wind in paper_wind_profiles().items()
            if 0.0 < float(wind.onset) and float(wind.onset) >= config.duration]


@functools.partial(jax.jit, static_argnames=("ts", "integrator"))
def _evaluate(controller, problem, plants, offsets, coefficients, *, ts, integrator, wind=None):
    """Closed-loop objectives (B,) of one controller on a batch of (plant, initial offset) pairs, and the
    batch's re-plan fallbacks (0 for a controller that does not re-plan)."""
    def one(plant, offset):
        value, _, run = closed_loop_objective(controller, problem, plant, coefficients, ts=ts,
                                              integrator=integrator, initial_offset=offset, wind=wind)
        fallbacks = (jnp.sum(run.controller_outputs.fallback)
                     if isinstance(controller, mpc.RecedingHorizon) else jnp.zeros((), jnp.int32))
        return value, fallbacks

    values, fallbacks = jax.vmap(one)(plants, offsets)
    return values, jnp.sum(fallbacks)


class HeldOut(NamedTuple):
    """`heldout_evaluation`'s result."""

    values: dict  # {case: objective}
    design_status: dict  # {scenario: the design's `SolverStatus` name; MPC: its flights' re-plan fallbacks}


def heldout_evaluation(log_weights: LogWeights, config: TuningConfig,
                       params: Params | None = None) -> HeldOut:
    """Objective values of the controller with `log_weights` on cases the tuning did not see.

    Cases: each held-out and training scenario on plants with m3 = `heldout_payloads`
    ("<scenario>_payload<m3>"), hover in each of the paper's wind profiles
    ("hover_wind_<name>", if `winds`), and a reduced Monte Carlo ("montecarlo":
    the mean over hover with m3 in `montecarlo_payloads` x `montecarlo_draws`
    uniform initial disturbances, the nominal design flown on all). A wind
    case whose disturbance starts at or after the horizon is left out
    (`skipped_wind_cases`): it would count a run that never met it. Each
    scenario's design is solved once with the tuning's solver settings; its
    status is returned with the values (a tracking design at 50 s stops at
    the iteration cap: its law is flown all the same and the status says so).
    With `controller="mpc"` the receding horizon (`config.mpc_config()`)
    flies every case instead, and the status counts its re-plan fallbacks.
    """
    params = params or Params()
    solver = dataclasses.replace(config.solver(), max_iterations=config.max_iterations, differentiable=False)
    weights = log_weights.to_weights()
    zero = jnp.zeros((1, NUM_STATES))
    out, status = {}, {}
    names = tuple(dict.fromkeys(config.scenarios + config.heldout_scenarios + ("hover",)))
    for name in names:
        problem = scenarios.scenario_problem(name, duration=config.duration, ts=config.ts, params=params,
                                             weights=weights)
        controller, status[name] = _controller(config, problem, solver)
        fallbacks = 0

        def evaluate(plants, offsets, wind=None):
            nonlocal fallbacks
            values, failed = _evaluate(controller, problem, plants, offsets, config.coefficients,
                                       ts=config.ts, integrator=config.integrator, wind=wind)
            fallbacks += int(failed)
            return values

        if name in config.scenarios + config.heldout_scenarios:
            for m3 in config.heldout_payloads:
                plant = stack_trees([params.replace(m3=m3)])
                out[f"{name}_payload{m3:g}"] = float(evaluate(plant, zero)[0])
        if name == "hover":
            out |= _hover_cases(config, params, evaluate)
        if config.controller == "mpc":
            status[name] = f"{fallbacks} re-plan fallbacks"
    return HeldOut(out, status)


def _controller(config: TuningConfig, problem, solver):
    """(controller, status) flown in the held-out cases: the receding horizon, or the design's online law."""
    if config.controller == "mpc":
        return mpc.receding_horizon(problem, config.mpc_config()), ""
    guess = ilqr.initial_guess(problem, "lqr", solver)
    design_ = _design_jit(problem, solver, "implicit", initial=guess, smooth_limits=config.smooth_limits)
    return ilqr.ilqr_policy(design_), ilqr.status_name(design_.status)


def _hover_cases(config: TuningConfig, params: Params, evaluate) -> dict:
    """The hover's held-out wind cases and reduced Monte Carlo (`heldout_evaluation`)."""
    out = {}
    zero = jnp.zeros((1, NUM_STATES))
    if config.winds:
        for wind_name, wind in paper_wind_profiles().items():
            if f"hover_wind_{wind_name}" in skipped_wind_cases(config):
                continue  # its disturbance starts after the horizon: not a test of it
            out[f"hover_wind_{wind_name}"] = float(evaluate(stack_trees([params]), zero, wind)[0])
    rng = np.random.default_rng(config.seed)
    n = config.montecarlo_draws
    offsets = np.zeros((n, NUM_STATES))
    offsets[:, POSITION] = rng.uniform(-config.montecarlo_position, config.montecarlo_position, (n, 2))
    offsets[:, ANGLES] = rng.uniform(-config.montecarlo_angle, config.montecarlo_angle, (n, 5))
    plants = stack_trees([params.replace(m3=m3) for m3 in config.montecarlo_payloads for _ in range(n)])
    offsets = jnp.asarray(np.tile(offsets, (len(config.montecarlo_payloads), 1)))
    out["montecarlo"] = float(jnp.mean(evaluate(plants, offsets)))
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
        f"{s['duration']} s at Ts {s['ts']} s, {_trained(s)}, {len(result['history'])} steps "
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
        "peak thrust, thrust-angle rate and Eq. (44) steady tracking terms, see "
        "`tuning.ObjectiveCoefficients`). Every held-out run "
        f"lasts the training horizon, {s['duration']} s"
        + (f"; left out because their disturbance starts after it: {', '.join(result['heldout_skipped'])}."
           if result.get("heldout_skipped") else ", which holds each wind case's disturbance (the step "
           "at 25 s, the gust at 20-25 s)." if s["winds"] else "; no wind cases (winds off)."),
        _gradient_line(result),
        ("Held-out flights (re-plan fallbacks): " if s.get("controller") == "mpc" else
         "Held-out designs (solver status): ") + "; ".join(
            f"{which} weights: " + ", ".join(f"{k} {v}" for k, v in statuses.items())
            for which, statuses in result["heldout_design_status"].items())
        + ("." if s.get("controller") == "mpc" else ". A design stopped at the iteration cap is flown as it "
           "stands."),
        "",
    ]
    return "\n".join(lines)


def _trained(settings: dict) -> str:
    """What was trained, for the summary's first line."""
    if settings.get("controller") != "mpc":
        return f"{settings['gradient']} gradients"
    m = settings["mpc"]
    return (f"the receding horizon's Q and R (horizon {m['horizon']}, a re-plan every {m['replan_interval']} "
            f"samples, {m['iterations']} iteration each)")


def _gradient_line(result: dict) -> str:
    """How many training designs had an exact gradient (verified optima), from `design_status_per_step`."""
    if result["settings"].get("controller") == "mpc":
        fallbacks = sum(int(d.split()[0]) for step in result["design_status_per_step"]
                        for attempt in step for d in attempt)
        return ("Gradients: through the receding horizon's whole closed loop (every re-plan unrolled); "
                f"{fallbacks} re-plan fallbacks in the training flights of the steps this run made.")
    if result["settings"]["gradient"] != "implicit":
        return f"Gradients: {result['settings']['gradient']}, through the solver's iterations."
    last = [attempts[-1] for attempts in result["design_status_per_step"] if attempts]
    pairs = [d.split(", KKT residual ") for step in last for d in step]
    statuses, residuals = zip(*pairs) if pairs else ((), ())
    designs = range(len(statuses))  # one rule for "verified": `unverified_designs`
    exact = len(designs) - len(unverified_designs(designs, statuses, [float(r) for r in residuals]))
    rest = ("Gauss-Newton (approximate)" if result["settings"].get("unverified") == "gauss_newton"
            else "none (the step skipped)")
    return (f"Gradients (the last attempt of each step this run made): exact for {exact} of {len(designs)} "
            f"training designs (verified optima), {rest} for the others.")


def settings_dict(config: TuningConfig, dtype) -> dict:
    """The settings that shape a tuning's result (tuning.json's `settings` without the device)."""
    settings = {k: (v._asdict() if isinstance(v, ObjectiveCoefficients) else v)
                for k, v in dataclasses.asdict(config).items()}
    if config.controller == "ilqr":  # an iLQR tuning's settings (and hash) name no receding horizon
        del settings["controller"], settings["mpc"]
    else:
        settings["mpc"] = dataclasses.asdict(config.mpc_config())
    return settings | {"coefficients": config.coefficients._asdict(), "dtype": str(np.dtype(dtype))}


CHECKPOINT = "checkpoint.npz"
# The tuning's result files; their settings say what differs from another tuning.
_RESULT_FILES = (CHECKPOINT, "tuning.json")


def _save_checkpoint(folder: run_folder.RunFolder, state: OptimiserState, carried: TrainingState) -> None:
    """checkpoint.npz, one file written whole: the optimiser's state, the warm start, and as JSON strings
    the settings and the rest (step, best value, history, solver status)."""
    leaves = jax.tree_util.tree_leaves(state.optimizer_state)
    record = {"step": state.step, "best_value": state.best_value, "since_best": state.since_best,
              "stopped": state.stopped, "solver_status": carried.status,
              "history": [r._asdict() for r in state.history], "best_weights": state.best.to_dict()}
    folder.save_npz(folder.path / CHECKPOINT, settings=_json_text(folder.settings), state=_json_text(record),
                    **{f"guess_{k}": np.asarray(v) for k, v in
                       (carried.guess._asdict() if carried.guess is not None else {}).items()},
                    **{f"weights_{i}": np.asarray(v) for i, v in enumerate(state.weights)},
                    **{f"best_{i}": np.asarray(v) for i, v in enumerate(state.best)},
                    **{f"optimizer_{i}": np.asarray(v) for i, v in enumerate(leaves)})


def _json_text(data) -> str:
    return json.dumps(strict_json(data), allow_nan=False)


def _load_checkpoint(folder: run_folder.RunFolder, template: OptimiserState, recompute_corrupt: bool = False,
                     warm_start: bool = True):
    """(OptimiserState, warm start, solver status) from checkpoint.npz; None when it holds no such run.

    `warm_start`: the checkpoint holds one (an iLQR tuning's designs); False: the warm start is None.
    """
    treedef = jax.tree_util.tree_structure(template.optimizer_state)
    guess_fields = ilqr.InitialGuess._fields if warm_start else ()
    names = ("state", *(f"guess_{k}" for k in guess_fields),
             *(f"{part}_{i}" for part in ("weights", "best") for i in range(3)),
             *(f"optimizer_{i}" for i in range(treedef.num_leaves)))
    arrays = folder.read_npz(folder.path / CHECKPOINT, names, recompute_corrupt)
    if arrays is None:
        return None
    data = json.loads(str(arrays["state"]))
    weights, best = (LogWeights(*(jnp.asarray(arrays[f"{part}_{i}"]) for i in range(3)))
                     for part in ("weights", "best"))
    leaves = [jnp.asarray(arrays[f"optimizer_{i}"]) for i in range(treedef.num_leaves)]
    guess = (ilqr.InitialGuess(*(jnp.asarray(arrays[f"guess_{k}"]) for k in guess_fields))
             if warm_start else None)
    history = tuple(StepRecord(**{k: (math.nan if v is None else v) for k, v in r.items()})
                    for r in data["history"])
    best_value = math.inf if data["best_value"] is None else data["best_value"]
    state = OptimiserState(data["step"], weights, jax.tree_util.tree_unflatten(treedef, leaves), best,
                           best_value, data["since_best"], history, data["stopped"])
    return state, guess, data["solver_status"]


def _continued_guess(problems, guess, solver: ilqr.ILQRConfig, smooth_limits: tuple):
    """The training's first warm starts with a continuation in the sharpness: each scenario's smooth
    design through all its stages from the LQR guess, at the paper's weights (the steps then design at the
    last sharpness alone, each from the one before: `TuningConfig.training_sharpness`)."""
    designs = [_design_jit(p, solver, "implicit", initial=jax.tree.map(lambda a: a[i], guess),
                           smooth_limits=smooth_limits) for i, p in enumerate(problems)]
    return stack_trees([ilqr.InitialGuess.from_solution(d) for d in designs])


def _training_objective(log_weights, guess, *, config: TuningConfig, solver, params, problems, payloads):
    """(objective, aux, gradient) summed over the training scenarios, one call each (one program).

    Scenario i is solved from its own warm start `guess[i]`; aux's arrays
    are concatenated over the scenarios (`objective_and_grad`).
    """
    def one_scenario(i):
        def pick(tree):
            return jax.tree.map(lambda a: a[i:i + 1], tree)

        return objective_and_grad(log_weights, params, pick(problems), pick(guess), payloads,
                                  config.coefficients, config=solver, gradient=config.gradient,
                                  unverified=config.unverified if config.gradient == "implicit" else "nan",
                                  smooth_limits=config.training_sharpness)

    parts = [one_scenario(i) for i in range(len(config.scenarios))]
    value = sum(float(value) for (value, _), _ in parts)
    aux = jax.tree.map(lambda *a: jnp.concatenate(a), *(aux for (_, aux), _ in parts))
    grads = jax.tree.map(lambda *g: sum(g), *(grads[0] for _, grads in parts))
    return value, aux, grads


def _mpc_training_objective(log_weights, *, config: TuningConfig, params, problems, payloads):
    """(objective, fallbacks (S, P), gradient) of an MPC tuning, summed over the scenarios (one call
    each, one program: they have the same shapes)."""
    parts = [mpc_tuning.objective_and_grad(log_weights, params, problem, payloads, config.coefficients,
                                           config=config.mpc_config(), integrator=config.integrator)
             for problem in problems]
    value = sum(float(value) for (value, _), _ in parts)
    fallbacks = np.stack([np.asarray(aux["fallbacks"]) for (_, aux), _ in parts])
    return value, fallbacks, jax.tree.map(lambda *g: sum(g), *(grads for _, grads in parts))


class _Steps:
    """`optimise`'s value_and_grad: a `training_step` per call, what it hands the next kept here.

    Attributes:
        state: the last step's `TrainingState` (the warm start, statuses).
        attempts: per step this run made, `StepOutcome.attempts`.
        seconds: per step this run made, its wall clock (s).
    """

    def __init__(self, evaluate, state: TrainingState, config: TuningConfig, progress):
        self.evaluate, self.state, self.config, self.progress = evaluate, state, config, progress
        self.attempts, self.seconds = [], []
        self.step = (mpc_tuning.training_step if config.controller == "mpc" else
                     functools.partial(training_step, gradient=config.gradient, retries=config.retries))

    def __call__(self, log_weights):
        t0 = time.perf_counter()
        outcome = self.step(self.evaluate, log_weights, self.state, names=self.config.scenarios)
        for message in outcome.messages:  # total 0: a line of its own, not a bar's text
            notify(self.progress, "tune", 0, 0, "step", message)
        self.state = outcome.state
        self.attempts.append(outcome.attempts)
        self.seconds.append(time.perf_counter() - t0)
        return outcome.value, outcome.grads

    def checkpoint(self, folder: run_folder.RunFolder):
        """`optimise`'s checkpoint: the optimiser's state with this run's warm start and statuses."""
        return lambda state: _save_checkpoint(folder, state, self.state)


def run_tuning(config: TuningConfig, out_dir, *, progress: ProgressCallback | None = None,
               overwrite: bool = False, recompute_corrupt: bool = False,
               started: provenance.Started | None = None, memory_limit_gb: float | None = None) -> dict:
    """Tune the weights, evaluate them held out, write DIR/tuning.json, objective.png, summary.md.

    The training scenarios' designs must fit in `memory_limit_gb` (GB; None:
    `validation.MEMORY_FRACTION` of the device's or the machine's memory),
    checked from the settings before anything is built (ValueError).

    A checkpoint (checkpoint.npz: the optimiser's whole state, one file
    written whole) is written every `checkpoint_every` steps; a rerun with
    the same settings into the same folder resumes from it and ends with
    the result of an uninterrupted run. A folder that holds another tuning
    is refused unless `overwrite`; a checkpoint that cannot be read raises
    ValueError unless `recompute_corrupt` (then the tuning starts afresh).
    The folder is locked for the run (`run_folder.lock`): a second run
    into it is refused while this one lasts.

    Returns the dict written to tuning.json: `weights` (Q, R, F diagonals,
    the best found), `history`, `heldout.<case>.<paper|tuned>` and
    `heldout.total.<paper|tuned>`, `settings`, `settings_hash`, `timing_s`,
    `solver_status`, `resumed_from_step`, `provenance` (`provenance.finish`:
    commit, versions, machine, load average, date, command; `started`, the
    `provenance.start()` of the calling command, defaults to now).
    """
    steps = horizon_steps(config.duration, config.ts, at_least=2)
    if config.controller == "mpc":
        check_memory(f"the closed-loop gradient of {len(config.plant_payloads)} receding-horizon flights of "
                     f"{steps} steps", mpc_tuning.memory_bytes(config.mpc_config(), steps,
                                                               len(config.plant_payloads)), memory_limit_gb)
    else:
        check_memory(f"the tuning's {len(config.scenarios)} designs of {steps} steps",
                     len(config.scenarios) * solve_memory_bytes(steps), memory_limit_gb)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = started or provenance.start()
    with run_folder.lock(out):
        return _tune(config, out, progress, overwrite, recompute_corrupt, started)


def _tune(config: TuningConfig, out: Path, progress, overwrite: bool, recompute_corrupt: bool,
          started: provenance.Started) -> dict:
    start = time.perf_counter()
    params = Params()
    solver = config.solver()
    problems = [scenarios.scenario_problem(n, duration=config.duration, ts=config.ts, params=params)
                for n in config.scenarios]
    if config.controller == "mpc":
        guess = None  # every flight starts its own plans: there is no warm start to carry
    else:
        guess_solver = dataclasses.replace(solver, differentiable=False)
        guess = stack_trees([ilqr.initial_guess(p, "lqr", guess_solver) for p in problems])
    settings = settings_dict(config, problems[0].initial_state.dtype)
    folder = run_folder.RunFolder(out, run_folder.settings_hash({"settings": settings}), settings, "tuning")
    folder.claim(_RESULT_FILES, overwrite)
    initial = paper_log_weights()
    import optax

    optimizer_state = optax.adam(config.learning_rate).init(initial)
    template = OptimiserState(0, initial, optimizer_state, initial, math.inf, 0, (), False)
    loaded = None if overwrite else _load_checkpoint(folder, template, recompute_corrupt, guess is not None)
    if loaded is None and isinstance(config.smooth_limits, tuple):
        guess = _continued_guess(problems, guess, guess_solver, config.smooth_limits)
    resume, carried = None, TrainingState(guess, None, [])
    if loaded is not None:
        resume, guess, status = loaded
        carried = TrainingState(guess, status, [])
        notify(progress, "tune", resume.step, config.steps, "step", f"resumed after step {resume.step}")
    payloads = jnp.asarray(config.plant_payloads)
    if config.controller == "mpc":
        evaluate = functools.partial(_mpc_training_objective, config=config, params=params, problems=problems,
                                     payloads=payloads)
    else:
        evaluate = functools.partial(_training_objective, config=config, solver=solver, params=params,
                                     problems=stack_trees(problems), payloads=payloads)
    steps = _Steps(evaluate, carried, config, progress)
    best, history = optimise(steps, initial, steps=config.steps, learning_rate=config.learning_rate,
                             patience=config.patience, checkpoint=steps.checkpoint(folder),
                             checkpoint_every=config.checkpoint_every, progress=progress, resume=resume)
    tuning_s = time.perf_counter() - start
    notify(progress, "tune", config.steps, config.steps, "step", "held-out evaluation")
    t0 = time.perf_counter()
    paper, tuned = heldout_evaluation(initial, config, params), heldout_evaluation(best, config, params)
    heldout = {k: {"paper": paper.values[k], "tuned": tuned.values[k]} for k in paper.values}
    heldout["total"] = {"paper": sum(paper.values.values()), "tuned": sum(tuned.values.values())}
    heldout_s = time.perf_counter() - t0
    result = {
        "weights": best.to_dict(),
        "paper_weights": initial.to_dict(),
        "history": [r.to_dict() for r in history],
        "heldout": heldout,
        "heldout_skipped": skipped_wind_cases(config),
        "heldout_design_status": {"paper": paper.design_status, "tuned": tuned.design_status},
        "design_status_per_step": steps.attempts,
        "solver_status": steps.state.status,
        "settings": settings | {"device": jax.devices()[0].device_kind},
        "settings_hash": folder.digest,
        "resumed_from_step": None if resume is None else resume.step,
        "timing_s": {
            "first_step_with_compile": steps.seconds[0] if steps.seconds else None,
            "per_step_after_first": float(np.mean(steps.seconds[1:])) if len(steps.seconds) > 1 else None,
            "tuning": tuning_s,
            "heldout": heldout_s,
            "total": time.perf_counter() - start,
        },
    }
    result["provenance"] = provenance.finish(started, output_dir=out)
    write_json(out / "tuning.json", result)
    _plot_objective(history, out / "objective.png")
    write_text(out / "summary.md", _summary(result))
    return result
