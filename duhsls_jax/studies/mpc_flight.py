"""One receding-horizon flight beside the offline law's: a plant that differs from the 300 kg design model.

`fly` builds the scenario's problem on the design model, the receding-horizon
controller (`control.mpc`) and, for comparison, the paper's offline law (the
iLQR solve of the whole flight on the design model, flown with its gains),
flies both on the same plant (another payload, a wind) and measures them
alike (`flight_metrics`). The flight is one compiled `simulate`: plant,
estimator and re-plans in one `lax.scan`; its compilation is timed apart.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..control import ilqr, mpc
from ..control.cost import CostWeights
from ..model.geometry import POSITION, State
from ..model.params import Params, require_feasible_payload
from ..model.simulation import simulate_unchecked
from ..model.wind import PAPER_WIND_CASES, paper_wind_profiles
from . import metrics, scenarios

STEADY_WINDOW_S = 10.0  # the wind table's window: means over the last 10 s
TRACKING_STEADY_S = 10.0  # e_ss of Eq. (44) over t >= 10 s, as `duhsls reproduce` reports it
ESTIMATE_EVERY_S = 0.1  # the estimates over time are written at this spacing
# The tracking flights' iteration cap per re-plan (each re-plan stops earlier when it converges). On the
# 380 kg plant, horizon 200, a re-plan every 10 samples: tracking 2's e_ss is 0.23 m with one iteration
# and 0.030 m with five (benchmarks/results/mpc.json, `compared.iterations_1_tracking2_380`,
# `targets.tracking2_380`); the hover flights keep the real-time iteration.
TRACKING_ITERATIONS = 5
WINDS = ("none",) + PAPER_WIND_CASES
_FROZEN = {"mass_variance": 0.0, "mass_drift": 0.0}
# The estimators compared: name -> (`mpc.estimator_settings` arguments, `MPCConfig.estimate_wind`).
ESTIMATORS = {"mass-wind": ({}, True), "mass": ({}, False),
              "integral": (_FROZEN | {"integral_gain": 0.2}, False), "off": (_FROZEN, False)}


def flight_metrics(scenario: str, times, states, reference) -> dict:
    """Terminal position error (m) and the steady-state block of one flight (NumPy inputs).

    `steady_state`: the mean x_s error over the last `STEADY_WINDOW_S` s in m
    and in % of the initial deviation (the wind table's measure), and for the
    tracking scenarios e_ss and var_ss of Eq. (44) over t >= `TRACKING_STEADY_S`.
    """
    times, states, reference = (np.asarray(a) for a in (times, states, reference))
    finite = bool(np.all(np.isfinite(states)))
    terminal = float(np.hypot(*(states[-1, POSITION] - reference[-1, POSITION])))
    x = states[:, State.X_S]
    error = x - reference[:, State.X_S]
    window = times >= times[-1] - STEADY_WINDOW_S
    deviation = abs(float(error[0]))
    mean = float(np.mean(error[window]))
    steady = {"window_s": STEADY_WINDOW_S, "x_s_error_m": mean,
              "x_s_error_percent": 100.0 * mean / deviation if deviation else float("nan"),
              "initial_deviation_m": deviation}
    if scenario != "hover":
        stats = metrics.steady_state_stats(times, np.asarray(metrics.tracking_error(states, reference)),
                                           TRACKING_STEADY_S)
        steady |= {"e_ss_m": stats.mean, "var_ss_m2": stats.variance, "t_steady_s": stats.t_steady}
    return {"terminal_position_error_m": terminal, "steady_state": steady, "finite": finite}


def replan_summary(record: mpc.MPCRecord) -> dict:
    """Re-plan counts by status, the fallbacks and the iterations of a flight's `MPCRecord` (NumPy)."""
    replanned = np.asarray(record.replanned)
    status = np.asarray(record.status)[replanned]
    counts = {ilqr.status_name(code): int(np.sum(status == code)) for code in np.unique(status)}
    return {"replans": int(np.sum(replanned)), "statuses": counts,
            "fallbacks": int(np.sum(np.asarray(record.fallback))),
            "mean_iterations": float(np.mean(np.asarray(record.iterations)[replanned]))}


COMPILED_FLIGHTS: dict = {}


def _timed_flight(controller, x0, plant, steps, ts, wind, integrator):
    """(run, compile_s, run_s) of one compiled flight; the plant integrates with `integrator`.

    Compiled once per process for each structure (the controller's settings,
    the kind of wind, the shapes); compile_s is 0 when it was compiled before.
    """
    args = (controller, x0, plant, wind)
    shapes = [(np.shape(a), str(jnp.result_type(a))) for a in jax.tree.leaves(args)]
    key = (str(jax.tree.structure(args)), str(shapes), steps, ts, integrator)
    compile_s = 0.0
    if key not in COMPILED_FLIGHTS:
        start = time.perf_counter()
        COMPILED_FLIGHTS[key] = jax.jit(
            lambda c, x, p, w: simulate_unchecked(c, x, p, steps=steps, dt=ts, wind=w, substeps=1,
                                                  method=integrator)
        ).lower(*args).compile()
        compile_s = time.perf_counter() - start
    start = time.perf_counter()
    run = jax.block_until_ready(COMPILED_FLIGHTS[key](*args))
    return run, compile_s, time.perf_counter() - start


def default_config(scenario: str = "hover", solver: ilqr.ILQRConfig | None = None,
                   steps: int | None = None) -> mpc.MPCConfig:
    """The receding horizon's settings for `scenario`: `MPCConfig()` with `solver` (default
    `ILQRConfig()`) predicting with `mpc.PREDICTION_INTEGRATOR`, `TRACKING_ITERATIONS` per re-plan on
    the tracking scenarios, the horizon and the re-plan interval cut to `steps` for a flight shorter
    than the horizon."""
    default = mpc.MPCConfig()
    horizon = default.horizon if steps is None else min(default.horizon, steps)
    return dataclasses.replace(default, horizon=horizon,
                               replan_interval=min(default.replan_interval, horizon),
                               iterations=1 if scenario == "hover" else TRACKING_ITERATIONS,
                               solver=dataclasses.replace(solver or ilqr.ILQRConfig(),
                                                          integrator=mpc.PREDICTION_INTEGRATOR))


def fly(scenario: str = "hover", *, payload: float = 380.0, wind: str = "none", duration: float = 50.0,
        ts: float = scenarios.DEFAULT_TS, config: mpc.MPCConfig | None = None,
        estimator: mpc.EstimatorSettings | None = None, offline: bool = True,
        integrator: str = "rk4", weights: CostWeights | None = None) -> dict:
    """The receding horizon (and the offline law) flown on a plant with `payload` kg in the `wind` case.

    Args:
        scenario: a name of `scenarios.SCENARIOS`.
        payload: the plant's m3, kg (the design model's is 300 kg).
        wind: "none" or a case of `wind.PAPER_WIND_CASES`; the design model has no wind.
        duration: flight time, s.
        ts: sampling time, s (the design model's and the plant's).
        config: the controller's settings; default `default_config(scenario, ts)`.
        estimator: default `mpc.estimator_settings()`.
        offline: also fly the offline iLQR law of the whole flight (designed
            with `integrator`).
        integrator: the plant's integrator (and the offline design's);
            the plans predict with `config.solver.integrator`.
        weights: Q, R (the plans' and the offline design's) and F (the
            offline design's); default the paper's (`scenarios.scenario_problem`).

    Returns:
        {"report": JSON-ready results, "arrays": NumPy histories}.

    Raises:
        ValueError: an unknown scenario or wind, a payload above the hover limit.
    """
    if wind not in WINDS:
        raise ValueError(f"wind {wind!r} is unknown: use one of {WINDS}")
    plant = Params(m3=payload)
    require_feasible_payload(plant)
    config = config or default_config(scenario, ilqr.ILQRConfig(ts=ts))
    problem = scenarios.scenario_problem(scenario, duration=duration, ts=ts, weights=weights)
    steps = problem.control_ref.shape[0]
    profile = None if wind == "none" else paper_wind_profiles()[wind]
    controller = mpc.receding_horizon(problem, config, estimator)
    run, compile_s, run_s = _timed_flight(controller, problem.initial_state, plant, steps, ts, profile,
                                          integrator)
    record = run.controller_outputs
    every = max(1, int(round(ESTIMATE_EVERY_S / ts)))
    report = {
        "scenario": scenario, "payload_kg": payload, "design_payload_kg": float(problem.params.m3),
        "wind": wind, "duration_s": duration, "ts": ts, "steps": steps,
        "settings": {"horizon": config.horizon, "horizon_s": config.horizon * ts,
                     "replan_interval": config.replan_interval, "iterations": config.iterations,
                     "warmup_iterations": config.warmup_iterations, "terminal": config.terminal,
                     "estimate_wind": config.estimate_wind,
                     "prediction_integrator": config.solver.integrator, "plant_integrator": integrator,
                     "estimator": {k: np.asarray(v).tolist()
                                   for k, v in controller.estimator._asdict().items()}},
        "mpc": flight_metrics(scenario, run.times, run.states, problem.reference) | replan_summary(record),
        "timing": {"compile_s": compile_s, "flight_s": run_s, "per_sample_ms": 1e3 * run_s / steps,
                   "per_replan_ms": 1e3 * run_s / max(1, int(np.sum(np.asarray(record.replanned)))),
                   "real_time_factor": duration / run_s,
                   "note": "per_replan_ms is the flight's time per re-plan, the plant and the estimator "
                           "included"},
        "estimates": {"times_s": np.asarray(run.times[:-1:every]).tolist(),
                      "payload_mass_kg": np.asarray(record.payload_mass[::every]).tolist(),
                      "wind_speed_m_s": np.asarray(record.wind_speed[::every]).tolist(),
                      "position_bias_m": np.asarray(record.position_bias[::every]).tolist()},
    }
    arrays = {"times": np.asarray(run.times), "states": np.asarray(run.states),
              "controls": np.asarray(run.controls), "reference": np.asarray(problem.reference),
              "payload_mass": np.asarray(record.payload_mass), "wind_speed": np.asarray(record.wind_speed),
              "position_bias": np.asarray(record.position_bias),
              "status": np.asarray(record.status), "replanned": np.asarray(record.replanned)}
    if offline:
        solver = ilqr.ILQRConfig(ts=ts, integrator=integrator)
        solution = ilqr.solve(problem, ilqr.initial_guess(problem, "lqr", solver), solver)
        law = simulate_unchecked(ilqr.ilqr_policy(solution), problem.initial_state, plant, steps=steps, dt=ts,
                                 wind=profile, substeps=1, method=solver.integrator)
        report["offline"] = flight_metrics(scenario, law.times, law.states, problem.reference) | {
            "solver_status": ilqr.status_name(solution.status), "iterations": int(solution.iterations)}
        arrays["offline_states"] = np.asarray(law.states)
    return {"report": report, "arrays": arrays}

