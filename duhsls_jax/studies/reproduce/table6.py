"""The Monte Carlo experiments of `duhsls reproduce`: three readings of Table 6 and a robustness curve.

The paper's Table 6 flies 20 runs per payload "with random initial
disturbances" and credits the controller's robustness to "parameter
perturbations", without saying what was perturbed, by how much, or whether
the design knew the payload (docs/montecarlo.md, "Table 6: what the paper
states"). Each experiment answers one question, with the paper's columns
beside the paper's numbers:

- `exact_floor`: a design per payload flown on the exact plant, only the
  start disturbed: how completely the loop forgets its start (a floor);
- `per_mass_uncertain`: the same designs flown on sampled plants (an
  uncertainty preset, `standard` by default): a design that knows its
  payload condition, on a plant it does not know exactly;
- `nominal_uncertain`: the one 300 kg design flown on sampled plants of
  every payload: the design the paper describes, under uncertainty.

Beside them stays the one 300 kg design on the exact plant of every payload
(`robust`: the payload alone varies). The robustness curve flies the 300 kg
design at 300 kg on plants with a uniform spread on every physical
parameter (what `duhsls montecarlo --param-spread` draws) at each of
`SPREADS`, and says at which spread the paper's centimetres appear.

Each sweep is a `montecarlo.run_sweep` in its own folder under
montecarlo/, resumable there; the sweeps on sampled plants fly the designs
of the exact-model sweeps (their design files, `design_source`), so no
design is solved twice.
"""

from __future__ import annotations

import dataclasses
import io
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ...model.uncertainty import load_uncertainty, parameter_spread
from ..files import write_bytes
from ..montecarlo import METRICS, SweepConfig, table6_markdown

SPREADS = (0.0, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.10)  # the curve's parameter spreads (fractions)
CURVE_MASS = 300.0  # kg: the paper's nominal payload
_PAPER = {metric.name: metric.table6.paper for metric in METRICS if metric.table6 is not None}


class Sweep(NamedTuple):
    """One Monte Carlo sweep of `duhsls reproduce`: its settings and folders."""

    config: SweepConfig
    folder: str  # relative to the reproduce output folder
    design_source: str | None  # the folder whose design file it flies (same designs), or None: its own
    stage: str  # the stage that runs it (`STAGES`)
    spread: float | None = None  # the robustness curve's spread (a fraction), None for the other sweeps


class Experiment(NamedTuple):
    """A labelled Monte Carlo experiment: a sweep and the question it answers."""

    title: str
    question: str
    sweep: str  # a key of `sweeps`


EXPERIMENTS = {
    "exact_floor": Experiment(
        "Experiment 1: a design per payload, exact plant (the floor)",
        "How completely does a design that knows its payload, flown on the plant it was made for, forget "
        "a disturbed start in 50 s? Only the start differs between runs.",
        "per_mass"),
    "per_mass_uncertain": Experiment(
        "Experiment 2: a design per payload, sampled plants",
        "How does a design that knows its payload condition do on a plant it does not know exactly "
        "(parameters, wind, sensors, thrust lag drawn per run)?",
        "per_mass_uncertain"),
    "nominal_uncertain": Experiment(
        "Experiment 3: the one 300 kg design, sampled plants",
        "How does the one nominal design the paper describes do on sampled plants of every payload?",
        "nominal_uncertain"),
}
# Beside the experiments: one design, the payload alone varies (the plant otherwise exact).
PAYLOAD_ONLY = Experiment(
    "Beside them: the one 300 kg design, exact plant",
    "What does the payload alone do to one design that does not know it (the start disturbed, the plant "
    "otherwise the design model)?",
    "robust")
SECTIONS = (EXPERIMENTS["exact_floor"], PAYLOAD_ONLY, EXPERIMENTS["per_mass_uncertain"],
            EXPERIMENTS["nominal_uncertain"])  # the order of report.md and table6.md
# The stages that run the sweeps, in order: the exact-model sweeps first (their designs serve the others).
STAGES = ("montecarlo", "montecarlo_uncertain", "robustness_curve")


def spread_label(spread: float) -> str:
    """The curve's folder name and label of a spread: its percentage ("0.5pct")."""
    return f"{100 * spread:g}pct"


def sweeps(*, duration: float, ts: float, runs_per_mass: int, uncertainty: str = "standard",
           spreads=SPREADS) -> dict[str, Sweep]:
    """Every sweep of the Monte Carlo stages, by name, in the order they run (`Sweep.stage`).

    Args:
        duration, ts: horizon and sampling time, s.
        runs_per_mass: runs per payload of every sweep.
        uncertainty: the sampled plants of experiments 2 and 3: a preset name
            or a model file (`model.uncertainty.load_uncertainty`).
        spreads: the robustness curve's uniform spreads on every physical
            parameter (fractions, `parameter_spread`).
    """
    exact = SweepConfig(mode="per-mass", duration=duration, ts=ts, runs_per_mass=runs_per_mass)
    nominal = dataclasses.replace(exact, mode="robust")
    sampled = load_uncertainty(uncertainty)
    found = {
        "per_mass": Sweep(exact, "montecarlo/per_mass", None, "montecarlo"),
        "robust": Sweep(nominal, "montecarlo/robust", None, "montecarlo"),
        "per_mass_uncertain": Sweep(dataclasses.replace(exact, uncertainty=sampled),
                                    "montecarlo/per_mass_uncertain", "montecarlo/per_mass",
                                    "montecarlo_uncertain"),
        "nominal_uncertain": Sweep(dataclasses.replace(nominal, uncertainty=sampled),
                                   "montecarlo/nominal_uncertain", "montecarlo/robust",
                                   "montecarlo_uncertain"),
    }
    for spread in spreads:
        config = dataclasses.replace(nominal, masses=(CURVE_MASS,), uncertainty=parameter_spread(spread))
        found[f"spread_{spread_label(spread)}"] = Sweep(config, f"montecarlo/spread/{spread_label(spread)}",
                                                        "montecarlo/robust", "robustness_curve", spread)
    return found


def _paper(metric: str, mass: float) -> dict | None:
    value = _PAPER[metric].get(float(mass))
    if value is None:
        return None
    mean, std, (low, high) = value
    return {"mean": mean, "std": std, "ci95_low": low, "ci95_high": high}


def _point(spread: float, report: dict, mass: float, folder: str) -> dict:
    row = report["masses"][f"{mass:g}"]
    e_p = row["position_error_m"]
    ratio = e_p["std"] / e_p["mean"] if e_p["mean"] else None
    return {"spread": spread, "sweep": folder, "position_error_m": e_p,
            "theta1_error_deg": row["theta1_error_deg"], "std_over_mean": ratio,
            "min_tension_N": row["min_tension_N"]["min"], "status": row["status"],
            "not_stable": row["failures"]["not_stable"], "runs": row["runs"]}


def robustness_curve(reports: dict[float, dict], folders: dict[float, str], mass: float = CURVE_MASS) -> dict:
    """results.json's "robustness_curve": e_p at `mass` against the spread, beside the paper's.

    Args:
        reports: {spread: montecarlo.json content of its sweep}.
        folders: {spread: its folder, relative to the reproduce output folder}.

    Returns:
        {"payload_mass_kg", "model", "paper" ({"position_error_m",
        "theta1_error_deg"}: the paper's mean, std, CI at that mass), "points"
        (per spread, ascending: spread, sweep, the per-mass statistics of e_p
        and theta1, std_over_mean of e_p, min_tension_N, status, not_stable,
        runs, over_paper: our mean e_p over the paper's), "within_paper_ci"
        (the spreads whose mean e_p lies in the paper's 95 % CI),
        "paper_mean_at_spread" (the spread at which our mean e_p rises
        through the paper's mean, linear between the two spreads that
        bracket it, or None)}.
    """
    points = [_point(s, reports[s], mass, folders[s]) for s in sorted(reports)]
    paper = {name: _paper(name, mass) for name in _PAPER}
    target = paper["position_error_m"]
    means = [p["position_error_m"]["mean"] for p in points]
    within, crossing = [], None
    if target is not None:
        for point, mean in zip(points, means):
            point["over_paper"] = None if mean is None else mean / target["mean"]
        within = [p["spread"] for p, m in zip(points, means)
                  if m is not None and target["ci95_low"] <= m <= target["ci95_high"]]
        for a, b, ma, mb in zip(points, points[1:], means, means[1:]):
            if ma is not None and mb is not None and ma < target["mean"] <= mb:
                share = (target["mean"] - ma) / (mb - ma)
                crossing = a["spread"] + share * (b["spread"] - a["spread"])
                break
    return {"payload_mass_kg": mass,
            "model": "uniform +-spread on every physical parameter (model.uncertainty.parameter_spread, "
                     "duhsls montecarlo --param-spread), the one 300 kg design, initial offsets as in every "
                     "sweep",
            "paper": paper, "points": points, "within_paper_ci": within, "paper_mean_at_spread": crossing}


def _g(value, spec=".3g") -> str:
    return "n/a" if value is None or (isinstance(value, float) and not math.isfinite(value)) else \
        format(value, spec)


def curve_markdown(curve: dict) -> str:
    """The robustness curve as a table, ours beside the paper's, and the spread where they meet."""
    paper = curve["paper"]["position_error_m"]
    lines = ["| spread (uniform, every parameter) | e_p ours (m) | 95 % CI ours | ours / paper | sigma / mu "
             "| theta1 ours (deg) | min tension (N) | status | not stable (95 % bound) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for p in curve["points"]:
        e, th, failed = p["position_error_m"], p["theta1_error_deg"], p["not_stable"]
        lines.append(f"| {100 * p['spread']:g} % | {_g(e['mean'])} ± {_g(e['std'])} | "
                     f"[{_g(e['ci95_low'])}, {_g(e['ci95_high'])}] | {_g(p.get('over_paper'), '.3g')} | "
                     f"{_g(p['std_over_mean'], '.2f')} | "
                     f"{_g(th['mean'])} | {_g(p['min_tension_N'], '.4g')} | {p['status']} | "
                     f"{failed['count']} of {p['runs']} (<= {100 * failed['upper_bound_95']:.3g} %) |")
    mass = curve["payload_mass_kg"]
    if paper is not None:
        lines.append(f"\nPaper at {mass:g} kg: e_p {paper['mean']:g} ± {paper['std']:g} m, CI "
                     f"[{paper['ci95_low']:g}, {paper['ci95_high']:g}] (sigma / mu "
                     f"{paper['std'] / paper['mean']:.2f}).")
    within, crossing = curve["within_paper_ci"], curve["paper_mean_at_spread"]
    means = [m for m in (p["position_error_m"]["mean"] for p in curve["points"]) if m is not None]
    if paper is not None and crossing is not None:
        said = (f"Our mean e_p rises through the paper's {paper['mean']:g} m at about {100 * crossing:.2g} % "
                "spread (linear between the bracketing spreads)")
    elif paper is not None and means:
        side = "above" if min(means) > paper["mean"] else "below" if max(means) < paper["mean"] else "around"
        said = f"Our mean e_p is {side} the paper's {paper['mean']:g} m at every spread"
    else:
        said = "No spread to compare"
    inside = ", ".join(f"{100 * s:g} %" for s in within)
    lines.append(f"\n{said}; within the paper's 95 % CI at: {inside or 'no spread'}.")
    lines.append(f"\nOurs: {curve['model']}; {mass:g} kg.")
    return "\n".join(lines)


def curve_figure(curve: dict, path) -> Path:
    """e_p (mean, 95 % CI, +- std) against the spread, log scales, the paper's value as a band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = curve["points"]
    x = np.array([100 * p["spread"] for p in points])
    mean, std, low, high = (np.array([np.nan if p["position_error_m"][k] is None else p["position_error_m"][k]
                                      for p in points], dtype=float)
                            for k in ("mean", "std", "ci95_low", "ci95_high"))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.fill_between(x, np.maximum(mean - std, 1e-12), mean + std, alpha=0.2, label="ours, mean +- std")
    ax.errorbar(x, mean, yerr=[mean - low, high - mean], fmt="o-", ms=4, capsize=2,
                label="ours, mean, 95 % CI")
    paper = curve["paper"]["position_error_m"]
    if paper is not None:
        ax.axhspan(paper["ci95_low"], paper["ci95_high"], color="C3", alpha=0.25)
        ax.axhline(paper["mean"], color="C3", lw=1, label=f"paper, {paper['mean']:g} m (95 % CI)")
    ax.set_xscale("symlog", linthresh=0.1)  # 0 % and 0.1-10 % on one axis
    ax.set_xlim(left=0.0)
    ax.set_xticks(x, [f"{v:g}" for v in x])
    ax.minorticks_off()
    ax.set_yscale("log", nonpositive="clip")
    ax.set_xlabel("uniform spread on every physical parameter (%)")
    ax.set_ylabel("terminal position error e_p (m)")
    ax.set_title(f"Robustness: the 300 kg design at {curve['payload_mass_kg']:g} kg on spread plants")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    image = io.BytesIO()
    fig.savefig(image, dpi=110, format="png")
    plt.close(fig)
    write_bytes(Path(path), image.getvalue())
    return Path(path)


def sections_markdown(results: dict, level: str = "##") -> list[str]:
    """The experiments (`SECTIONS`, each with its question and Table 6 rows) and the curve, as markdown
    lines under headings of `level`, for the sweeps in `results` (results.json's content)."""
    reports = _sweep_reports(results)
    folders = results.get("montecarlo_sweeps", {})
    lines = []
    for experiment in SECTIONS:
        report = reports.get(experiment.sweep)
        if report is None:
            continue
        folder = folders.get(experiment.sweep, {}).get("folder", f"montecarlo/{experiment.sweep}")
        lines += [f"{level} {experiment.title}", "", experiment.question, "", report["table6_markdown"], "",
                  f"Files: {folder}/ (montecarlo.json, montecarlo_runs.csv, figure12.png).", ""]
    curve = results.get("robustness_curve")
    if curve:
        lines += [f"{level} Robustness curve: e_p against the parameter spread", "",
                  curve_markdown(curve), "", "Figure: figures/robustness_curve.png.", ""]
    return lines


def table6_document(results: dict) -> str:
    """table6.md of the reproduce folder: the experiments and the curve, each beside the paper's."""
    return "\n".join(["# Monte Carlo over payloads: experiments beside the paper's Table 6", "",
                      "The paper's numbers are in the 'paper' columns; no experiment is the paper's own "
                      "(what it states and leaves out: docs/montecarlo.md).", "",
                      *sections_markdown(results)]).rstrip("\n") + "\n"


def _sweep_reports(results: dict) -> dict:
    """{sweep name: its report (with table6_markdown)} from results.json's Monte Carlo keys."""
    exact = results.get("montecarlo") or {}
    found = {name: exact[name] for name in ("per_mass", "robust") if exact.get(name)}
    return found | {name: report for name, report in (results.get("montecarlo_uncertain") or {}).items()
                    if report}


def experiment_records(results: dict) -> dict:
    """results.json's "table6": {experiment: {title, question, sweep, folder}} for the sweeps that ran."""
    reports = _sweep_reports(results)
    folders = results.get("montecarlo_sweeps", {})
    return {key: {"title": e.title, "question": e.question, "sweep": e.sweep,
                  "folder": folders.get(e.sweep, {}).get("folder")}
            for key, e in EXPERIMENTS.items() if e.sweep in reports}


def with_table6(report: dict) -> dict:
    """A sweep's report with its Table 6 rows as markdown (`table6_markdown`), as results.json holds it."""
    return report | {"table6_markdown": table6_markdown(report)}
