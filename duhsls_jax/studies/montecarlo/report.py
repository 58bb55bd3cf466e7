"""A Monte Carlo sweep's report: per-run verdicts, per-mass statistics, Table 6, Figure 12, the files.

Works on what `run.run_sweep` gathers: per-run metrics as a dict of
NumPy arrays (the `batch.RunMetrics` fields, runs in `run_masses`
order) and the montecarlo.json content built from them. Verdicts are made
here from the stored metrics, so a changed threshold re-classifies a
finished sweep without rerunning it.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from ...control import ilqr
from .. import metrics
from ..files import strict_json, write_bytes, write_json, write_text
from .config import SweepConfig, run_masses

VERDICTS = ("stable", "offset", "marginally stable", "unstable")  # in order of severity
STABLE, OFFSET, MARGINAL, UNSTABLE = range(4)
TABLE6_MASSES = (200.0, 300.0, 400.0, 500.0, 510.0)
# Paper Table 6: position error mu, sigma, CI (m); theta1 error mu, sigma, CI (deg); status.
PAPER_TABLE6 = {
    200.0: (0.031, 0.005, (0.029, 0.033), 5.20e-4, 0.80e-4, (4.85e-4, 5.55e-4), "stable"),
    300.0: (0.042, 0.007, (0.039, 0.045), 6.00e-4, 1.00e-4, (5.56e-4, 6.44e-4), "stable"),
    400.0: (0.055, 0.009, (0.051, 0.059), 7.20e-4, 1.30e-4, (6.63e-4, 7.77e-4), "stable"),
    500.0: (0.064, 0.012, (0.059, 0.069), 8.60e-4, 1.80e-4, (7.81e-4, 9.39e-4), "stable"),
    510.0: (0.068, 0.018, (0.060, 0.076), 1.00e-3, 0.25e-3, (8.90e-4, 11.1e-4), "marginally stable"),
}
# The verdict rules in the order they are tried: (name, verdict); a run gets the first that applies.
RULES = (("diverged", UNSTABLE), ("tumbled", UNSTABLE), ("lost", UNSTABLE), ("saturated", MARGINAL),
         ("swung", MARGINAL), ("far", MARGINAL), ("position_offset", OFFSET), ("angle_offset", OFFSET),
         ("settled", STABLE))
_RULE_VERDICT = np.array([verdict for _, verdict in RULES])


def rule_descriptions(config: SweepConfig) -> dict:
    """{rule name: what it means with this sweep's thresholds}, in the order the rules are tried."""
    c = config
    texts = (
        "unstable: a non-finite state",
        f"unstable: an angle (eps, theta_i, eta_i) above {c.unstable_angle_deg:g} deg at some time",
        f"unstable: terminal position error above {c.unstable_position_error_m:g} m",
        f"marginally stable: a thrust at P_max for more than {100 * c.marginal_saturation_fraction:g} % "
        f"of the last {c.marginal_window_s:g} s",
        f"marginally stable: an angle above {c.marginal_angle_deg:g} deg at some time",
        f"marginally stable: terminal position error above {c.marginal_position_error_m:g} m",
        f"offset: terminal position error above {c.settled_position_error_m:g} m",
        f"offset: terminal |theta1| above {c.settled_angle_error_deg:g} deg",
        f"stable: settled within {c.settled_position_error_m:g} m and {c.settled_angle_error_deg:g} deg",
    )
    return {name: text for (name, _), text in zip(RULES, texts)}


def verdict_rules(config: SweepConfig, runs: dict) -> np.ndarray:
    """Per-run index into `RULES` of the rule that gives the run's verdict (the first that applies)."""
    error = np.asarray(runs["position_error_m"])
    angle, theta1 = np.asarray(runs["max_angle_deg"]), np.asarray(runs["theta1_error_deg"])
    with np.errstate(invalid="ignore"):
        applies = [
            np.asarray(runs["diverged"]) | ~np.isfinite(error),
            ~(angle <= config.unstable_angle_deg),
            error > config.unstable_position_error_m,
            np.asarray(runs["saturation_fraction"]) > config.marginal_saturation_fraction,
            angle > config.marginal_angle_deg,
            error > config.marginal_position_error_m,
            error > config.settled_position_error_m,
            ~(theta1 <= config.settled_angle_error_deg),
        ]
    return np.select(applies, np.arange(len(applies)), default=len(RULES) - 1)


def classify_runs(config: SweepConfig, runs: dict) -> np.ndarray:
    """Per-run verdict codes STABLE / OFFSET / MARGINAL / UNSTABLE (the rules of `SweepConfig`, `RULES`)."""
    return _RULE_VERDICT[verdict_rules(config, runs)]


def _stats(samples) -> dict:
    return metrics.summary_statistics(samples)._asdict()


def _finite_max(values) -> float:
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(values.max()) if values.size else math.nan


def summarise(config: SweepConfig, runs: dict) -> dict:
    """Per-mass statistics of per-run metrics (`RunMetrics` fields, runs in `run_masses` order).

    Returns {"<kg>": {...}} as in montecarlo.json's "masses": non-finite
    errors (diverged runs) are left out of the statistics and counted in
    "excluded" and in counts.diverged (a diverged run is also unstable).
    "status" is the worst run's verdict, "verdict_rule" the rule (`RULES`)
    that gave it (the most frequent among the runs with that verdict),
    "rules" how many runs each rule decided.
    """
    runs = {k: np.asarray(v) for k, v in runs.items()}
    rules = verdict_rules(config, runs)
    verdicts = _RULE_VERDICT[rules]
    masses = run_masses(config)
    per_mass = {}
    for mass in config.masses:
        sel = masses == mass
        counts = np.bincount(verdicts[sel], minlength=len(VERDICTS))
        worst = int(verdicts[sel].max())
        by_rule = np.bincount(rules[sel], minlength=len(RULES))
        deciding = int(np.argmax(np.where(_RULE_VERDICT == worst, by_rule, -1)))  # most frequent, then first
        per_mass[f"{mass:g}"] = {
            "position_error_m": _stats(runs["position_error_m"][sel]),
            "theta1_error_deg": _stats(runs["theta1_error_deg"][sel]),
            "max_thrust_N": {"P1": _finite_max(runs["max_thrust_N"][sel, 0]),
                             "P2": _finite_max(runs["max_thrust_N"][sel, 1])},
            "status": VERDICTS[worst],
            "verdict_rule": RULES[deciding][0],
            "rules": {RULES[r][0]: int(by_rule[r]) for r in np.flatnonzero(by_rule)},
            "counts": {"stable": int(counts[STABLE]), "offset": int(counts[OFFSET]),
                       "marginal": int(counts[MARGINAL]), "unstable": int(counts[UNSTABLE]),
                       "diverged": int(np.sum(runs["diverged"][sel]))},
            "runs": int(sel.sum()),
            "converged": int(np.sum(runs["converged"][sel])),
            "saturated": int(np.sum(runs["saturated"][sel])),
        }
    return strict_json(per_mass)


_CSV_COLUMNS = ("run_index", "payload_mass_kg", "run", "position_error_m", "theta1_error_deg", "max_P1_N",
                "max_P2_N", "max_angle_deg", "saturation_fraction", "saturated", "diverged", "converged",
                "solver_status", "solver_iterations", "design_mass_kg", "verdict", "verdict_rule")


def write_outputs(out: Path, config, runs, states0, masses, report) -> None:
    """montecarlo.json (`report`), montecarlo_runs.csv (a row per run: metrics, the mass its law was
    designed for, verdict and rule, initial state `states0` (num_runs, 14), mass `masses` (num_runs,)),
    figure12.png and table6.md, in `out`, each written whole (`studies.files`)."""
    write_json(out / "montecarlo.json", report)
    rules = verdict_rules(config, runs)
    header = ",".join(_CSV_COLUMNS) + "," + ",".join(f"initial_{i}" for i in range(states0.shape[1]))
    lines = [header]
    for i in range(config.num_runs):
        row = [i, f"{masses[i]:g}", i % config.runs_per_mass, repr(float(runs["position_error_m"][i])),
               repr(float(runs["theta1_error_deg"][i])), repr(float(runs["max_thrust_N"][i, 0])),
               repr(float(runs["max_thrust_N"][i, 1])), repr(float(runs["max_angle_deg"][i])),
               repr(float(runs["saturation_fraction"][i])), int(runs["saturated"][i]),
               int(runs["diverged"][i]), int(runs["converged"][i]),
               ilqr.status_name(runs["solver_status"][i]), int(runs["solver_iterations"][i]),
               f"{report['masses'][f'{masses[i]:g}']['design_mass_kg']:g}", VERDICTS[_RULE_VERDICT[rules[i]]],
               RULES[rules[i]][0]]
        lines.append(",".join(str(v) for v in row) + "," + ",".join(repr(float(x)) for x in states0[i]))
    write_text(out / "montecarlo_runs.csv", "\n".join(lines) + "\n")
    figure12(report, out / "figure12.png")
    write_text(out / "table6.md", table6_markdown(report) + "\n")


def _per_mass_series(report, *path):
    masses = sorted(report["masses"], key=float)
    values = []
    for m in masses:
        v = report["masses"][m]
        for key in path:
            v = v[key]
        values.append(math.nan if v is None else v)
    return np.array([float(m) for m in masses]), np.array(values, dtype=float)


def figure12(report: dict, path) -> Path:
    """Figure 12's four panels: position error, theta1 error, max thrusts, verdict against payload mass."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for ax, key, label in ((axes[0, 0], "position_error_m", "terminal position error (m)"),
                           (axes[0, 1], "theta1_error_deg", "terminal |theta1| (deg)")):
        x, mean = _per_mass_series(report, key, "mean")
        _, low = _per_mass_series(report, key, "ci95_low")
        _, high = _per_mass_series(report, key, "ci95_high")
        _, std = _per_mass_series(report, key, "std")
        ax.fill_between(x, mean - std, mean + std, alpha=0.2, label="mean +- std")
        ax.errorbar(x, mean, yerr=[mean - low, high - mean], fmt="o-", ms=3, capsize=2, label="mean, 95 % CI")
        ax.set_yscale("log", nonpositive="clip")  # errors span orders of magnitude across masses
        ax.set_ylabel(label)
        ax.legend(fontsize=8)
    for channel in ("P1", "P2"):
        x, thrust = _per_mass_series(report, "max_thrust_N", channel)
        axes[1, 0].plot(x, thrust, "o-", ms=3, label=f"max {channel}")
    limit = report["settings"]["params"]["thrust_max"]
    axes[1, 0].axhline(limit, color="k", ls="--", lw=1, label=f"P_max = {limit:g} N")
    axes[1, 0].set_ylabel("max rotor thrust (N)")
    axes[1, 0].legend(fontsize=8)
    x = np.array(sorted(float(m) for m in report["masses"]))
    codes = [VERDICTS.index(report["masses"][f"{m:g}"]["status"]) for m in x]
    axes[1, 1].step(x, codes, where="mid")
    axes[1, 1].scatter(x, codes, s=12)
    axes[1, 1].set_yticks(range(len(VERDICTS)), ["stable", "offset", "marginal", "unstable"])
    axes[1, 1].set_ylim(-0.3, len(VERDICTS) - 0.7)
    params = report["settings"]["params"]
    limit_mass = 2.0 * (params["thrust_max"] / params["g"] - max(params["m1"], params["m2"]))
    for ax in axes.ravel():
        ax.axvline(limit_mass, color="0.5", ls=":", lw=1)
        ax.grid(alpha=0.3)
    axes[1, 1].text(limit_mass, 1.5, f" max payload {limit_mass:.1f} kg", fontsize=8, color="0.4")
    for ax in axes[1]:
        ax.set_xlabel("payload mass m3 (kg)")
    s = report["settings"]
    fig.suptitle(f"Monte Carlo ({s['mode']}): {s['runs_per_mass']} runs per mass, {s['duration']:g} s at "
                 f"Ts = {s['ts']:g} s, offsets +-{s['position_disturbance_m']:g} m, "
                 f"+-{s['angle_disturbance_deg']:g} deg", fontsize=10)
    fig.tight_layout()
    image = io.BytesIO()
    fig.savefig(image, dpi=110, format="png")
    plt.close(fig)
    path = Path(path)
    write_bytes(path, image.getvalue())
    return path


def _pm(mean, std, scale=1.0, spec=".3g"):
    if mean is None or std is None:
        return "n/a"
    return f"{mean / scale:{spec}} ± {std / scale:{spec}}"


def _ci(low, high, scale=1.0, spec=".3g"):
    if low is None or high is None:
        return "n/a"
    return f"[{low / scale:{spec}}, {high / scale:{spec}}]"


def table6_markdown(report: dict, masses=TABLE6_MASSES) -> str:
    """Table 6's rows (the masses present in the report) as markdown, ours beside the paper's.

    Ours to 3 significant digits, the paper's as printed; theta1 errors in
    units of 1e-4 deg, like the paper's. Our status is the verdict (`VERDICTS`:
    the paper's words, and "offset" for a run that is neither unstable nor
    marginal but does not settle). Last lines: the masses not designed for
    (per-mass mode: infeasible) and what flew them, the verdict thresholds,
    our settings.
    """
    lines = ["| m3 (kg) | e_p ours (m) | 95 % CI ours | e_p paper | CI paper "
             "| theta1 ours (1e-4 deg) | CI ours | theta1 paper | CI paper | status ours | status paper |",
             "|---" * 11 + "|"]
    for mass in masses:
        row = report["masses"].get(f"{mass:g}")
        if row is None:
            continue
        p, t = row["position_error_m"], row["theta1_error_deg"]
        pm, ps, pci, tm, tsd, tci, status = PAPER_TABLE6.get(mass, (None,) * 7)
        paper = [_pm(pm, ps, spec=".3f"), _ci(*pci, spec=".3f") if pci else "n/a",
                 _pm(tm, tsd, 1e-4, ".2f"), _ci(*tci, 1e-4, ".2f") if tci else "n/a", status or "n/a"]
        ours = [_pm(p["mean"], p["std"]), _ci(p["ci95_low"], p["ci95_high"]),
                _pm(t["mean"], t["std"], 1e-4), _ci(t["ci95_low"], t["ci95_high"], 1e-4)]
        lines.append(f"| {mass:g} | {ours[0]} | {ours[1]} | {paper[0]} | {paper[1]} | {ours[2]} | {ours[3]} "
                     f"| {paper[2]} | {paper[3]} | {row['status']} | {paper[4]} |")
    s = report["settings"]
    for mass, row in report["masses"].items():
        design = row.get("design") or {}
        if design.get("reason"):
            lines.append(f"\n{mass} kg: {design['status']} ({design['reason']}); its runs fly the "
                         f"{row['design_mass_kg']:g} kg design.")
    lines.append(f"\nStatus: stable = settled within {s['settled_position_error_m']:g} m and "
                 f"{s['settled_angle_error_deg']:g} deg of theta1; offset = neither unstable nor marginal, "
                 "but not settled (montecarlo.json: each mass's verdict_rule).")
    lines.append(f"\nOurs: {s['mode']} mode, {s['runs_per_mass']} runs per mass, {s['duration']:g} s at "
                 f"Ts = {s['ts']:g} s ({s['integrator']}), uniform initial offsets "
                 f"+-{s['position_disturbance_m']:g} m on x_s, y_s and +-{s['angle_disturbance_deg']:g} deg "
                 f"on eps, theta, eta (seed {s['seed']}).")
    return "\n".join(lines)
