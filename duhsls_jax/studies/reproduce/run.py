"""`duhsls reproduce`: every scenario of the paper, with our numbers beside the paper's.

Stages (each timed, each written as soon as it is done): hover (Figures 8-10,
Table 5), payload robustness (Figure 11), wind (Figures 13-14), trajectory
tracking (Figures 15-19, Eq. 44), each flight with its smallest cable
tension, the payload, wind and tracking stages with the receding-horizon
iLQR (`control.mpc`, `mpc_flight.default_config`) beside the offline law,
and, when requested, the Monte Carlo stages (`table6`: the exact-model
sweeps, the sweeps on sampled plants, the robustness curve; Table 6,
Figure 12). Settings the paper leaves open are in
`ReproduceConfig` and are written into `results.json` and `report.md`.
"""

from __future__ import annotations

import dataclasses
import math
import time
import traceback
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ... import provenance
from ...control import ilqr, mpc
from ...control.cost import CostWeights, paper_weights
from ...control.lqr import design_lqr, lqr_policy
from ...control.lyapunov import LMCGains, lmc_policy
from ...model.dynamics import hover_control, hover_state
from ...model.geometry import State
from ...model.params import Params
from ...model.simulation import simulate
from ...model.tension import tension_history
from ...model.uncertainty import load_uncertainty
from ...model.wind import paper_wind_profiles, tabulate, with_wind
from ...validation import check_count, horizon_steps
from .. import metrics, mpc_flight, plotting, scenarios
from ..files import write_json, write_text
from ..montecarlo.permass import continuation_guess
from ..progress import ProgressCallback, notify
from . import table6
from .report import ANGLES, report_markdown

_ANGLE_INDEX = {"eps": 2, "theta1": 3, "theta2": 4, "eta1": 5, "eta2": 6}


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """Settings the paper leaves open (our defaults), stated beside every result.

    Attributes:
        duration: horizon and simulated time of every scenario, s.
        ts: sampling time, s (iLQR, LQR and the simulated controllers).
        integrator: the plant and design model integrator.
        terminal_scale: F = terminal_scale * Q.
        control_ref: "hover" (deviation cost) or "zero" (paper-literal).
        max_iterations, tolerance: iLQR stopping rule.
        wind_window_s: steady-state errors are means over the last window.
        tracking_steady_s: t_s of Eq. (44): e_ss and var_ss average over
            t >= t_s (the printed t in [0, 50] would average the 12 m start-up
            transient too; that whole-run value is reported beside it).
        gust_reading: "literal" or "smooth" (model.md).
        montecarlo: also run the Monte Carlo stages (`table6.STAGES`).
        montecarlo_runs_per_mass: runs per payload of every Monte Carlo sweep.
        montecarlo_uncertainty: the sampled plants of the Monte Carlo
            experiments 2 and 3: a preset name or a model file
            (`model.uncertainty.load_uncertainty`).
        robustness_spreads: the robustness curve's uniform spreads on every
            physical parameter (fractions).
        weights: None for the paper's Q and R (F = terminal_scale * Q), or
            the diagonals {"Q": 14, "R": 4, "F": 14 floats} of other weights
            (e.g. `duhsls tune`'s tuning.json), used by the iLQR and LQR
            designs of the hover, payload, wind and tracking stages; the Monte
            Carlo sweep keeps the paper's (its own settings).
        weights_source: where `weights` came from, stated in the report.
        memory_limit_gb: the most memory one solve or simulation may take, GB
            (`ilqr.solve`'s and `simulate`'s; None: their default).
    """

    duration: float = 50.0
    ts: float = 0.01
    integrator: str = "rk4"
    terminal_scale: float = 1.0
    control_ref: str = "hover"
    max_iterations: int = 100
    tolerance: float = 1e-6
    wind_window_s: float = 10.0
    tracking_steady_s: float = 10.0
    gust_reading: str = "literal"
    montecarlo: bool = True
    montecarlo_runs_per_mass: int = 20
    montecarlo_uncertainty: str = "standard"
    robustness_spreads: tuple[float, ...] = table6.SPREADS
    weights: dict | None = None
    weights_source: str = "the paper's Q and R"
    memory_limit_gb: float | None = None

    def __post_init__(self):
        if self.weights is not None:
            check_weight_diagonals(self.weights)
        horizon_steps(self.duration, self.ts)
        check_count("montecarlo_runs_per_mass", self.montecarlo_runs_per_mass)
        load_uncertainty(self.montecarlo_uncertainty)  # an unknown preset or a bad file fails here
        object.__setattr__(self, "robustness_spreads", tuple(self.robustness_spreads))
        for spread in self.robustness_spreads:
            if isinstance(spread, bool) or not 0 <= spread < math.inf:
                raise ValueError(f"robustness_spreads = {self.robustness_spreads!r}: each spread must be a "
                                 "finite fraction >= 0")
        if len(set(self.robustness_spreads)) < len(self.robustness_spreads):
            raise ValueError(f"robustness_spreads = {self.robustness_spreads!r} repeat a spread")
        for name in ("tracking_steady_s", "wind_window_s"):
            if not 0 <= getattr(self, name) < self.duration:
                raise ValueError(
                    f"{name} = {getattr(self, name)} s must lie in [0, duration = {self.duration} s)"
                )

    @property
    def steps(self) -> int:
        return horizon_steps(self.duration, self.ts)

    def montecarlo_sweeps(self) -> dict[str, table6.Sweep]:
        """Every Monte Carlo sweep of the stages, by name (`table6.sweeps` with these settings)."""
        return table6.sweeps(duration=self.duration, ts=self.ts, runs_per_mass=self.montecarlo_runs_per_mass,
                             uncertainty=self.montecarlo_uncertainty, spreads=self.robustness_spreads)

    def cost_weights(self) -> CostWeights:
        """The designs' weights: the paper's (F = terminal_scale * Q) or `weights`."""
        if self.weights is None:
            return paper_weights(self.terminal_scale)
        return CostWeights.from_diagonals(self.weights)

    def solver(self) -> ilqr.ILQRConfig:
        """The iLQR settings of every stage's designs."""
        return ilqr.ILQRConfig(
            ts=self.ts,
            integrator=self.integrator,
            max_iterations=self.max_iterations,
            tolerance=self.tolerance,
        )


QUICK = ReproduceConfig(
    duration=4.0, ts=0.05, max_iterations=15, tolerance=1e-4, wind_window_s=1.0, tracking_steady_s=1.0,
    montecarlo=False, robustness_spreads=(0.0, 0.01, 0.05),
)


def check_weight_diagonals(weights: dict) -> None:
    """Refuse weight diagonals of the wrong length, or not finite and positive (the message names them)."""
    for key, size in (("Q", 14), ("R", 4), ("F", 14)):
        if key not in weights:
            raise ValueError(f"the weights need a {key} diagonal of {size} entries; they have "
                             f"{sorted(weights)}")
        values = np.asarray(weights[key], dtype=float)
        if values.shape != (size,):
            raise ValueError(f"the {key} diagonal must have {size} entries, not {values.size}")
        bad = np.flatnonzero(~(np.isfinite(values) & (values > 0)))
        if bad.size:
            raise ValueError(f"{key}[{bad[0]}] = {values[bad[0]]}: weights must be finite and > 0")


def _problem(name, config: ReproduceConfig, params: Params):
    """The scenario's problem with `params` as the design model (its hover control as u_ref)."""
    return scenarios.scenario_problem(name, duration=config.duration, ts=config.ts, params=params,
                                      control_ref=config.control_ref,
                                      weights=config.cost_weights())


def _design(name, config: ReproduceConfig, params: Params):
    """The iLQR solution, the LQR controller and the problem for one scenario."""
    problem = _problem(name, config, params)
    ilqr_config = config.solver()
    initial = ilqr.initial_guess(problem, "lqr", ilqr_config)
    start = time.perf_counter()
    solution = jax.block_until_ready(ilqr.solve(problem, initial, ilqr_config,
                                                memory_limit_gb=config.memory_limit_gb))
    solve_s = time.perf_counter() - start
    controller = design_lqr(
        ilqr_config.step,
        problem.reference,
        problem.control_ref,
        problem.weights,
        params,
        hover_state(dtype=problem.initial_state.dtype),
        hover_control(params),
    )
    return problem, solution, controller, solve_s


def _mpc(scenario, problem, config: ReproduceConfig):
    """The receding-horizon controller of `problem` (its design model, the stage's solver settings)."""
    return mpc.receding_horizon(problem, mpc_flight.default_config(scenario, config.solver(), config.steps))


def _mpc_summary(run) -> dict:
    """A receding-horizon flight's re-plans (`mpc_flight.replan_summary`) and its last estimates."""
    record = run["controller_outputs"]
    return {"replans": mpc_flight.replan_summary(record),
            "payload_mass_estimate_kg": float(record.payload_mass[-1]),
            "wind_speed_estimate_m_s": float(record.wind_speed[-1])}


def _policies(problem, solution, controller, params):
    return {
        "ilqr": ilqr.ilqr_policy(solution),
        "lqr": lqr_policy(controller),
        "lmc": lmc_policy(LMCGains(), problem.reference, params),
    }


@jax.jit
def _cable_minima(states, controls, params, wind, dt):
    """Each cable's smallest tension over a flight (2,), N (`model.tension.tension_history`)."""
    return jnp.min(tension_history(states, controls, params, wind, dt), axis=0)


def _run(policy, x0, params, config, wind=None):
    """A flight's arrays (`SimulationResult` fields, NumPy) and its cables' smallest tensions (2,), N."""
    run = simulate(policy, x0, params, steps=config.steps, dt=config.ts, wind=wind, method=config.integrator,
                   memory_limit_gb=config.memory_limit_gb)
    flight = {key: np.asarray(value) for key, value in run._asdict().items() if key != "controller_outputs"}
    flight["controller_outputs"] = jax.tree.map(np.asarray, run.controller_outputs)
    flight["cable_minima"] = np.asarray(_cable_minima(run.states, run.controls, params, wind, config.ts))
    return flight


def _tension(run) -> dict:
    """A flight's record of its cable tensions: the smallest of either cable, and each cable's, N."""
    minima = run["cable_minima"]
    return {"min_tension_N": float(np.min(minima)), "min_tension_per_cable_N": [float(v) for v in minima]}


def _terminal_error(run, command):
    return float(metrics.terminal_position_error(run["states"], command))


def _solver_summary(solution, solve_s):
    return {
        "status": ilqr.status_name(solution.status),
        "iterations": int(solution.iterations),
        "cost": float(solution.cost),
        "initial_cost": float(solution.cost_history[0]),
        "solve_s": solve_s,
    }


def stage_hover(config, out, params):
    problem, solution, controller, solve_s = _design("hover", config, params)
    runs = {
        name: _run(policy, problem.initial_state, params, config)
        for name, policy in _policies(problem, solution, controller, params).items()
    }
    command = scenarios.HOVER_COMMAND
    result = {"solver": _solver_summary(solution, solve_s)}
    for name, run in runs.items():
        peaks = {
            a: abs(metrics.table5_peaks(run["times"], np.degrees(run["states"][:, _ANGLE_INDEX[a]])).kappa)
            for a in ANGLES
        }
        u = metrics.peak_controls(run["controls"])
        result[name] = {
            "peaks_deg": peaks,
            "peak_control": {"P1": u.P1, "P2": u.P2, "lambda1_deg": u.lambda1, "lambda2_deg": u.lambda2},
            "terminal_position_error_m": _terminal_error(run, command),
            "finite": bool(np.all(np.isfinite(run["states"]))),
        } | _tension(run)
    labelled = {name.upper(): (run["times"], run["states"]) for name, run in runs.items()}
    reference = (runs["ilqr"]["times"], np.asarray(problem.reference))
    plotting.compare_states_figure(
        labelled,
        ("x_s", "y_s", "theta1", "theta2"),
        out / "fig08_hover_position_swing.png",
        "Hover: position and swing angles (Figure 8)",
        reference,
    )
    plotting.compare_states_figure(
        labelled, ("eta1", "eta2", "eps"), out / "fig09_hover_pitch.png", "Hover: pitch angles (Figure 9)"
    )
    plotting.controls_figure(
        {name.upper(): (run["times"][:-1], run["controls"]) for name, run in runs.items()},
        out / "fig10_hover_controls.png",
        "Hover: controls (Figure 10)",
    )
    return result, (problem, solution)


def _warm_solve(problem, solution, ilqr_config, memory_limit_gb, solution_params=None):
    """`problem` solved from `solution` by continuation: its law as the guess.

    With `solution_params` (the design model `solution` was solved for), the
    guess's thrusts are raised by the change of hover thrust
    (`montecarlo.permass.continuation_guess`), as the per-mass sweep does.
    """
    if solution_params is None:
        guess = ilqr.InitialGuess.from_solution(solution)
    else:
        guess = continuation_guess(solution, solution_params, problem.params)
    return jax.block_until_ready(ilqr.solve(problem, guess, ilqr_config, memory_limit_gb=memory_limit_gb))


def _design_summary(solution) -> dict:
    return solution.solver_status.to_dict() | {"iterations": int(solution.iterations),
                                               "cost": float(solution.cost)}


def stage_payload(config, out, design):
    """Figure 11: the 300 kg design on 240 / 300 / 380 kg plants, and beside it a design that knows the plant.

    "ilqr" is the paper's robustness reading (one design, unaware of the
    payload); "ilqr_aware" solves the problem again with the plant's mass in
    the design model, warm-started from the 300 kg design.
    """
    problem, solution = design
    ilqr_config = config.solver()
    receding = _mpc("hover", problem, config)
    runs, aware_runs, mpc_runs, result = {}, {}, {}, {}
    for mass in (240, 300, 380):
        plant = problem.params.replace(m3=float(mass))
        run = _run(ilqr.ilqr_policy(solution), problem.initial_state, plant, config)
        mpc_run = _run(receding, problem.initial_state, plant, config)
        aware = (solution if mass == 300 else _warm_solve(
            _problem("hover", config, plant), solution, ilqr_config, config.memory_limit_gb, problem.params))
        aware_run = _run(ilqr.ilqr_policy(aware), problem.initial_state, plant, config)
        runs[f"{mass} kg"] = (run["times"], run["states"])
        aware_runs[f"{mass} kg"] = (aware_run["times"], aware_run["states"])
        mpc_runs[f"{mass} kg"] = (mpc_run["times"], mpc_run["states"])
        result[str(mass)] = {
            name: {
                "terminal_position_error_m": _terminal_error(r, scenarios.HOVER_COMMAND),
                "finite": bool(np.all(np.isfinite(r["states"]))),
            } | _tension(r)
            for name, r in (("ilqr", run), ("ilqr_aware", aware_run), ("mpc", mpc_run))
        }
        result[str(mass)]["ilqr_aware"]["design"] = _design_summary(aware)
        result[str(mass)]["mpc"] |= _mpc_summary(mpc_run)
    plotting.compare_states_figure(
        runs,
        ("x_s", "y_s", "theta1", "theta2"),
        out / "fig11_payload.png",
        "iLQR designed for 300 kg, plants of 240 / 300 / 380 kg (Figure 11)",
    )
    plotting.compare_states_figure(
        aware_runs,
        ("x_s", "y_s", "theta1", "theta2"),
        out / "fig11_payload_aware.png",
        "iLQR designed for each plant's payload: 240 / 300 / 380 kg (Figure 11, payload known)",
    )
    plotting.compare_states_figure(
        mpc_runs,
        ("x_s", "y_s", "theta1", "theta2"),
        out / "fig11_payload_mpc.png",
        "Receding-horizon iLQR on the 300 kg design model, plants of 240 / 300 / 380 kg (Figure 11)",
    )
    return result


def _wind_errors(config, run) -> dict:
    x = metrics.steady_state_error(run["times"], run["states"][:, State.X_S], scenarios.HOVER_COMMAND[0],
                                   config.wind_window_s)
    th = metrics.steady_state_error(run["times"], np.degrees(run["states"][:, State.THETA1]), 0.0,
                                    config.wind_window_s)
    return {
        "x_ss_error_m": x.mean,
        "x_ss_error_percent": x.relative_percent,
        "theta1_ss_error_deg": th.mean,
        "theta1_ss_error_percent": th.relative_percent,
        "terminal_position_error_m": _terminal_error(run, scenarios.HOVER_COMMAND),
        "finite": bool(np.all(np.isfinite(run["states"]))),
    } | _tension(run)


def stage_wind(config, out, design):
    """Figures 13-14: the no-wind design flown in each wind, and beside it a design whose model has the drag.

    "ilqr" is the design without aerodynamic force (the paper's Eq. 10 model)
    flown in Appendix A's drag; "ilqr_wind_aware" solves again with that drag
    under the same wind profile in the design model (the profile tabulated at
    the horizon's RK4 stage times, `wind.tabulate`: exact there, and one
    compiled solve for every profile), warm-started from the no-wind one.
    "mpc" is the receding-horizon iLQR on the no-wind model with its estimate
    of a steady wind, flown in the same tabulated wind (the plant's RK4 reads
    the wind at those times only, so the flight is the profile's; one
    compiled flight for every profile).
    """
    problem, solution = design
    aware_config = config.solver()
    receding = _mpc("hover", problem, config)
    runs, aware_runs, mpc_runs, result = {}, {}, {}, {}
    for name, profile in paper_wind_profiles(config.gust_reading).items():
        run = _run(ilqr.ilqr_policy(solution), problem.initial_state, problem.params, config, wind=profile)
        table = tabulate(profile, config.steps, config.ts, problem.initial_state.dtype)
        mpc_run = _run(receding, problem.initial_state, problem.params, config, wind=table)
        mpc_runs[name] = (mpc_run["times"], mpc_run["states"])
        aware = _warm_solve(problem._replace(params=with_wind(problem.params, table)), solution, aware_config,
                            config.memory_limit_gb)
        aware_run = _run(ilqr.ilqr_policy(aware), problem.initial_state, problem.params, config, wind=profile)
        runs[name] = (run["times"], run["states"])
        aware_runs[name] = (aware_run["times"], aware_run["states"])
        aware_errors = _wind_errors(config, aware_run) | {"design": _design_summary(aware)}
        result[name] = {"ilqr": _wind_errors(config, run), "ilqr_wind_aware": aware_errors,
                        "mpc": _wind_errors(config, mpc_run) | _mpc_summary(mpc_run)}
    reference = np.asarray(problem.reference)
    plotting.trajectory_figure(
        runs, reference, out / "fig13a_wind_trajectory.png", "Load path in wind (Figure 13a)"
    )
    plotting.compare_states_figure(
        runs, ("x_s", "y_s"), out / "fig13_wind_position.png", "iLQR in wind: position (Figure 13)"
    )
    plotting.compare_states_figure(
        runs, ("theta1", "theta2"), out / "fig14_wind_swing.png", "iLQR in wind: swing angles (Figure 14)"
    )
    plotting.compare_states_figure(
        aware_runs, ("x_s", "y_s", "theta1", "theta2"), out / "fig13_wind_aware.png",
        "iLQR designed with the drag of each wind: position and swing (Figures 13-14, wind known)"
    )
    plotting.compare_states_figure(
        mpc_runs, ("x_s", "y_s", "theta1", "theta2"), out / "fig13_wind_mpc.png",
        "Receding-horizon iLQR on the no-wind design model in each wind: position and swing (Figures 13-14)"
    )
    return result


def stage_tracking(config, out, params):
    result = {}
    errors = {}
    for condition, figures in (("condition1", ("fig15", "fig16")), ("condition2", ("fig17", "fig18"))):
        name = "tracking" + condition[-1]
        problem, solution, controller, solve_s = _design(name, config, params)
        laws = _policies(problem, solution, controller, params) | {"mpc": _mpc(name, problem, config)}
        runs = {c: _run(p, problem.initial_state, params, config) for c, p in laws.items()}
        reference = np.asarray(problem.reference)
        result[condition] = {"solver": _solver_summary(solution, solve_s)}
        for c, run in runs.items():
            e = metrics.tracking_error(run["states"], reference)
            stats = metrics.steady_state_stats(run["times"], e, config.tracking_steady_s)
            whole = metrics.steady_state_stats(run["times"], e)
            result[condition][c] = {
                "e_ss_m": stats.mean,
                "var_ss_m2": stats.variance,
                "e_ss_whole_run_m": whole.mean,
                "var_ss_whole_run_m2": whole.variance,
                "finite": bool(np.all(np.isfinite(run["states"]))),
            } | _tension(run) | (_mpc_summary(run) if c == "mpc" else {})
            errors[f"{c.upper()} {condition}"] = (run["times"], e)
        labelled = {c.upper(): (run["times"], run["states"]) for c, run in runs.items()}
        plotting.trajectory_figure(
            labelled,
            reference,
            out / f"{figures[0]}a_{condition}_path.png",
            f"Tracking {condition}: load path",
        )
        plotting.compare_states_figure(
            labelled,
            ("x_s", "y_s"),
            out / f"{figures[0]}_{condition}_position.png",
            f"Tracking {condition}: position",
            (runs["ilqr"]["times"], reference),
        )
        plotting.compare_states_figure(
            labelled,
            ("theta1", "theta2", "eps"),
            out / f"{figures[1]}_{condition}_angles.png",
            f"Tracking {condition}: swing and load pitch",
            (runs["ilqr"]["times"], reference),
        )
    plotting.series_figure(
        errors, out / "fig19_tracking_error.png", "t (s)", "e(t) (m)", "Tracking error, Eq. (44) (Figure 19)"
    )
    return result


def _settings(config: ReproduceConfig) -> dict:
    return {
        "Ts_s": config.ts,
        "horizon_s": config.duration,
        "horizon_steps": config.steps,
        "integrator": config.integrator,
        "weights": config.weights_source + ("" if config.weights is None else
                                            " (iLQR and LQR designs; the Monte Carlo keeps the paper's)"),
        "F": f"{config.terminal_scale} * Q" if config.weights is None else "its own diagonal",
        "Q_diagonal": [float(v) for v in np.diag(np.asarray(config.cost_weights().Q))],
        "R_diagonal": [float(v) for v in np.diag(np.asarray(config.cost_weights().R))],
        "control_ref": config.control_ref,
        "ilqr_init": "lqr",
        "ilqr_variant": "robust",
        "ilqr_hessian": "Gauss-Newton plus the dynamics' curvature along each control (control_curvature)",
        "ilqr_stop": "relative decrease and predicted full-step decrease below the tolerance",
        "ilqr_tolerance": config.tolerance,
        "ilqr_max_iterations": config.max_iterations,
        "lqr": "finite-horizon tracking LQR, paper Q, R, F, linearised at hover",
        "lmc_gains": LMCGains()._asdict(),
        "online_law": "u = u_opt_k + K_k (x - x_opt_k), saturated",
        "wind_window_s": config.wind_window_s,
        "gust_reading": config.gust_reading,
        "drag": Params().to_dict() | {"note": "Cd, rho, S1..S3 are our defaults; the paper gives none"},
        "table5_kappa": "metrics.table5_peaks: |angle| at the last significant peak of the deviation "
        "from the final value (10 % of the largest peak after the first crossing)",
        "tracking_e_ss": f"Eq. (44) over t >= t_s = {config.tracking_steady_s} s (whole run beside it)",
        "min_tension_N": "the smaller cable's smallest tension over each flight, from the flown plant and "
                         "wind (model.tension; < 0: a cable would have to push, the rigid-cable model fails)",
        "montecarlo_runs_per_mass": config.montecarlo_runs_per_mass,
        "montecarlo_uncertainty": config.montecarlo_uncertainty,
        "robustness_spreads": list(config.robustness_spreads),
    }


def montecarlo_results(reports: dict) -> dict:
    """results.json's "montecarlo": the exact-model sweeps' reports {"per_mass", "robust"}, each with its
    Table 6 rows as markdown.

    The per-mass sweep is experiment 1, the exact-model floor (`table6`);
    the robust sweep (one 300 kg design flown on every payload's exact
    plant) is the payload-only robustness study beside it. The robust
    report's keys also stay at the top level, where they were before the
    per-mass sweep existed (CHANGELOG: to be removed in the next version).
    """
    tables = {mode: table6.with_table6(report) for mode, report in reports.items()}
    return tables.get("robust", {}) | {"per_mass": tables.get("per-mass"), "robust": tables.get("robust")}


def _montecarlo_stage(stage, planned, out, figures, runner, results) -> dict:
    """One Monte Carlo stage: its sweeps (`table6.Sweep.stage`), each run or resumed by `runner`.

    Records each sweep's folder, design source, mode, size and `timing_s`
    in results["montecarlo_sweeps"]; returns the stage's results.json entry.
    """
    reports = {}
    for name in (name for name, sweep in planned.items() if sweep.stage == stage):
        sweep = planned[name]
        source = None if sweep.design_source is None else out / sweep.design_source
        reports[name] = runner(sweep.config, out / sweep.folder, source)
        results.setdefault("montecarlo_sweeps", {})[name] = {
            "folder": sweep.folder, "design_source": sweep.design_source, "mode": sweep.config.mode,
            "masses": len(sweep.config.masses), "runs": sweep.config.num_runs,
            "timing_s": reports[name]["timing_s"]}
    if stage == "montecarlo":
        return montecarlo_results({"per-mass": reports["per_mass"], "robust": reports["robust"]})
    if stage == "montecarlo_uncertain":
        return {name: table6.with_table6(report) for name, report in reports.items()}
    spreads = {planned[name].spread: name for name in reports}
    curve = table6.robustness_curve({s: reports[n] for s, n in spreads.items()},
                                    {s: planned[n].folder for s, n in spreads.items()})
    table6.curve_figure(curve, figures / "robustness_curve.png")
    return curve


def run_reproduce(out_dir, config: ReproduceConfig = ReproduceConfig(), *, montecarlo_runner=None,
                  progress: ProgressCallback | None = None,
                  started: provenance.Started | None = None) -> dict:
    """Run every stage, writing results.json after each; returns the results.

    Args:
        out_dir: output folder (created); figures go to out_dir/figures.
        config: settings.
        montecarlo_runner: `f(sweep_config, folder, design_source) -> dict`, which runs
            or resumes one Monte Carlo sweep in `folder` and returns its
            montecarlo.json content (`montecarlo.run_sweep`, `design_source`
            passed on), for the Monte Carlo stages (`table6`); None: no
            Monte Carlo.
        progress: called with a `ProgressEvent` as each stage starts and ends.
        started: `provenance.start()` of the calling command (default: now);
            results.json's `provenance` block is finished at each save.

    Raises:
        RuntimeError: after writing what it has, when a stage failed.
    """
    out = Path(out_dir)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    params = Params()
    results = {"settings": _settings(config), "timing_s": {}, "failed_stages": []}
    started = started or provenance.start()

    def save():
        results["provenance"] = provenance.finish(started, output_dir=out)
        if any(stage in results for stage in table6.STAGES):
            results["table6"] = table6.experiment_records(results)
            write_text(out / "table6.md", table6.table6_document(results))
        write_json(out / "results.json", results)
        write_text(out / "report.md", report_markdown(results))

    design = None
    stages = [
        ("hover", lambda: stage_hover(config, figures, params)),
        ("payload", lambda: stage_payload(config, figures, design)),
        ("wind", lambda: stage_wind(config, figures, design)),
        ("tracking", lambda: stage_tracking(config, figures, params)),
    ]
    if config.montecarlo and montecarlo_runner is not None:
        planned = config.montecarlo_sweeps()
        stages += [(stage, lambda stage=stage: _montecarlo_stage(stage, planned, out, figures,
                                                                 montecarlo_runner, results))
                   for stage in table6.STAGES if any(sweep.stage == stage for sweep in planned.values())]
    for index, (name, stage) in enumerate(stages):
        if name in ("payload", "wind") and design is None:
            results["failed_stages"].append(name)
            continue
        notify(progress, "reproduce", index, len(stages), "stage", f"{name} ...")
        start = time.perf_counter()
        try:
            value = stage()
        except Exception as error:  # noqa: BLE001 - report, keep what we have, go on
            results["failed_stages"].append(name)
            results.setdefault("errors", {})[name] = "".join(traceback.format_exception_only(error)).strip()
            notify(progress, "reproduce", index, len(stages), "stage", f"{name} FAILED: {error}")
        else:
            if name == "hover":
                value, design = value
            results[name] = value
        results["timing_s"][name] = time.perf_counter() - start
        notify(progress, "reproduce", index + 1, len(stages), "stage",
               f"{name} done in {results['timing_s'][name]:.1f} s")
        save()
    results["timing_s"]["total"] = sum(results["timing_s"].values())
    save()
    if results["failed_stages"]:
        raise RuntimeError(
            f"stages failed: {', '.join(results['failed_stages'])} (see {out / 'results.json'})"
        )
    return results
