"""A Monte Carlo sweep's report: per-run verdicts, per-mass statistics, Table 6, Figure 12, the files.

Works on what `run.run_sweep` gathers: per-run metrics as a dict of
NumPy arrays (the `tables.RunMetrics` fields, runs in `run_masses`
order) and the montecarlo.json content built from them. Verdicts are made
here from the stored metrics, so a changed threshold re-classifies a
finished sweep without rerunning it. The CSV columns, the per-mass keys,
Table 6's columns and the rules are those of `tables.METRICS` and
`tables.RULES`.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from ...model.uncertainty import PlantUncertainty, uncertainty_to_dict
from .. import metrics
from ..files import strict_json, write_bytes, write_json, write_text
from ..metrics import failure_upper_bound
from .config import SweepConfig, run_masses
from .tables import INVALID, MARGINAL, METRICS, OFFSET, RULES, STABLE, UNSTABLE, VERDICTS, Metric

TABLE6_MASSES = (200.0, 300.0, 400.0, 500.0, 510.0)
PAPER_STATUS = {200.0: "stable", 300.0: "stable", 400.0: "stable", 500.0: "stable",
                510.0: "marginally stable"}  # paper Table 6's status column
_RULE_VERDICT = np.array([rule.verdict for rule in RULES])


def rule_descriptions(config: SweepConfig) -> dict:
    """{rule name: what it means with this sweep's thresholds}, in the order the rules are tried."""
    return {rule.name: rule.describe(config) for rule in RULES}


def row_runs(config: SweepConfig) -> np.ndarray:
    """The run of each per-row result (num_runs * C,): rows are (run, controller) pairs, run-major."""
    return np.repeat(np.arange(config.num_runs), len(config.controllers))


def row_controllers(config: SweepConfig) -> np.ndarray:
    """The controller (index into `config.controllers`) of each per-row result (num_runs * C,)."""
    return np.tile(np.arange(len(config.controllers)), config.num_runs)


def verdict_rules(config: SweepConfig, runs: dict) -> np.ndarray:
    """Per-run index into `RULES` of the rule that gives the run's verdict (the first that applies)."""
    runs = {k: np.asarray(v) for k, v in runs.items()}
    with np.errstate(invalid="ignore"):
        applies = [rule.applies(runs, config.verdict) for rule in RULES]
    return np.select(applies, np.arange(len(RULES)))  # the last rule applies to every run


def classify_runs(config: SweepConfig, runs: dict) -> np.ndarray:
    """Per-run verdict codes STABLE / OFFSET / MARGINAL / UNSTABLE (`RULES`, `SweepConfig.verdict`)."""
    return _RULE_VERDICT[verdict_rules(config, runs)]


def _json_key(metric: Metric) -> tuple[str, ...]:
    return metric.json_key or (metric.name,)


_COUNT_KEYS = {STABLE: "stable", OFFSET: "offset", MARGINAL: "marginal", UNSTABLE: "unstable",
               INVALID: "invalid"}


def _failures(verdicts: np.ndarray) -> dict:
    """Runs of each verdict worse than stable, and of any ("not_stable"), with the exact 95 % upper bound
    on its probability (`metrics.failure_upper_bound`, Clopper-Pearson: 0 of 20 bounds it at 0.139)."""
    def bound(count):
        return {"count": int(count), "upper_bound_95": failure_upper_bound(int(count), verdicts.size)}

    return {**{_COUNT_KEYS[v]: bound(np.sum(verdicts == v)) for v in (OFFSET, MARGINAL, UNSTABLE, INVALID)},
            "not_stable": bound(np.sum(verdicts != STABLE))}


def _verdict_record(rules: np.ndarray) -> dict:
    """The verdict entries of a mass's record from its runs' rules (indices into `RULES`)."""
    verdicts = _RULE_VERDICT[rules]
    counts = np.bincount(verdicts, minlength=len(VERDICTS))
    worst = int(verdicts.max())
    by_rule = np.bincount(rules, minlength=len(RULES))
    deciding = int(np.argmax(np.where(_RULE_VERDICT == worst, by_rule, -1)))  # most frequent, then first
    return {"status": VERDICTS[worst], "verdict_rule": RULES[deciding].name,
            "rules": {RULES[r].name: int(by_rule[r]) for r in np.flatnonzero(by_rule)},
            "counts": {key: int(counts[v]) for v, key in _COUNT_KEYS.items()},
            "failures": _failures(verdicts), "runs": int(rules.size)}


def summarise(config: SweepConfig, runs: dict, controller: int = 0) -> dict:
    """Per-mass records of one controller's runs (per-row metrics: `RunMetrics` fields, rows as `row_runs`).

    Returns {"<kg>": {...}} as in montecarlo.json's "masses" (`controller`
    0, the first of `config.controllers`) and "controllers": "status" is
    the worst run's verdict, "verdict_rule" the rule (`RULES`) that gave it
    (the most frequent among the runs with that verdict), "rules" how many
    runs each rule decided, "counts" how many runs got each verdict,
    "failures" the runs of each verdict worse than stable with the exact
    95 % upper bound on its probability, "runs" their number; then each
    metric's `per_mass` reduction at its `json_key` (`METRICS`): for the
    errors and the tension, statistics (with quantiles) that leave out the
    non-finite values of diverged runs and count them in "excluded" (a
    diverged run is also counted in counts.diverged, and is unstable).
    """
    runs = {k: np.asarray(v) for k, v in runs.items()}
    rules = verdict_rules(config, runs)
    masses = run_masses(config)[row_runs(config)]
    mine = row_controllers(config) == controller
    per_mass = {}
    for mass in config.masses:
        sel = (masses == mass) & mine
        record = _verdict_record(rules[sel])
        for metric in METRICS:
            if metric.per_mass is not None:
                *group, key = _json_key(metric)
                place = record
                for name in group:
                    place = place.setdefault(name, {})
                place[key] = metric.per_mass(runs[metric.name][sel])
        per_mass[f"{mass:g}"] = record
    return strict_json(per_mass)


PAIRED_METRICS = tuple(metric.name for metric in METRICS if metric.table6 is not None)


def paired_differences(config: SweepConfig, runs: dict) -> dict:
    """Controllers compared on the same draws: {"a - b": {"<kg>": {metric: statistics of a - b}}}.

    For every pair of `config.controllers` (a listed before b) and mass, the
    run by run differences of a's and b's Table 6 metrics (e_p and terminal
    theta1), with `metrics.summary_statistics` (mean, std, 95 % CI; a run
    that diverged under either law is excluded): a CI that excludes 0 says
    which law does better at that mass on these plants.
    """
    names, masses = config.controllers, run_masses(config)
    by_run = {name: np.asarray(runs[name], dtype=float).reshape(config.num_runs, len(names))
              for name in PAIRED_METRICS}  # (run, controller)
    paired = {}
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            paired[f"{names[a]} - {names[b]}"] = {
                f"{mass:g}": {name: metrics.summary_statistics(values[masses == mass, a]
                                                               - values[masses == mass, b])._asdict()
                              for name, values in by_run.items()}
                for mass in config.masses}
    return strict_json(paired)


def csv_columns(state_size: int = 14) -> tuple[str, ...]:
    """montecarlo_runs.csv's header: the run and its controller, each metric's `csv` columns (the flown
    plant's among them), its law and verdict, its start."""
    return ("run_index", "payload_mass_kg", "run", "controller",
            *(column for metric in METRICS for column in metric.csv),
            "design_mass_kg", "verdict", "verdict_rule", *(f"initial_{i}" for i in range(state_size)))


def _csv_cells(metric: Metric, value) -> list[str]:
    """A run's value of `metric` as its CSV cells: one, or one per entry of the last axis."""
    if len(metric.csv) == 1:
        return [metric.csv_format(value)]
    return [metric.csv_format(entry) for entry in np.asarray(value)]


def runs_csv(config: SweepConfig, runs: dict, states0, masses, report: dict) -> str:
    """montecarlo_runs.csv: a row per run and controller (`csv_columns`), run-major (`row_runs`).

    `runs` the per-row metrics, `states0` (num_runs, 14) the initial
    states, `masses` (num_runs,) the payloads (kg), `report` the
    montecarlo.json content (each mass's design_mass_kg: the iLQR law's;
    the other controllers are designed for `nominal_mass`).
    """
    rules = verdict_rules(config, runs)
    shown = [metric for metric in METRICS if metric.csv]
    lines = [",".join(csv_columns(states0.shape[1]))]
    for row_index, (i, c) in enumerate(zip(row_runs(config), row_controllers(config))):
        controller = config.controllers[c]
        design_mass = (report["masses"][f"{masses[i]:g}"]["design_mass_kg"] if controller == "ilqr"
                       else config.nominal_mass)
        row = [str(i), f"{masses[i]:g}", str(i % config.runs_per_mass), controller,
               *(cell for metric in shown for cell in _csv_cells(metric, runs[metric.name][row_index])),
               f"{design_mass:g}", VERDICTS[_RULE_VERDICT[rules[row_index]]], RULES[rules[row_index]].name,
               *(repr(float(x)) for x in states0[i])]
        lines.append(",".join(row))
    return "\n".join(lines) + "\n"


def write_outputs(out: Path, config, runs, states0, masses, report) -> None:
    """montecarlo.json (`report`), montecarlo_runs.csv (`runs_csv`), figure12.png and table6.md, in
    `out`, each written whole (`studies.files`)."""
    write_json(out / "montecarlo.json", report)
    write_text(out / "montecarlo_runs.csv", runs_csv(config, runs, states0, masses, report))
    figure12(report, out / "figure12.png")
    table = table6_markdown(report)
    if "controllers" in report:
        table += "\n\n" + controllers_markdown(report)
    write_text(out / "table6.md", table + "\n")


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
    axes[1, 1].set_yticks(range(len(VERDICTS)), ["stable", "offset", "marginal", "unstable", "invalid"])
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


def _table6_cells(metric: Metric, row: dict, mass: float) -> list[str]:
    """A metric's four Table 6 cells for one mass: ours (from its per-mass statistics), the paper's."""
    columns, stats = metric.table6, row
    for key in _json_key(metric):
        stats = stats[key]
    mean, std, ci = columns.paper.get(mass, (None, None, None))
    return [_pm(stats["mean"], stats["std"], columns.scale),
            _ci(stats["ci95_low"], stats["ci95_high"], columns.scale),
            _pm(mean, std, columns.scale, columns.paper_spec),
            _ci(*ci, columns.scale, columns.paper_spec) if ci else "n/a"]


def table6_markdown(report: dict, masses=TABLE6_MASSES) -> str:
    """Table 6's rows (the masses present in the report) as markdown, ours beside the paper's.

    A metric's columns (`METRICS` entries with `table6`): ours to 3
    significant digits, the paper's as printed, both divided by the
    column's scale (theta1 errors in units of 1e-4 deg, like the paper's).
    Our status is the verdict (`VERDICTS`: the paper's words, and "offset"
    for a run that is neither unstable nor marginal but does not settle).
    Last lines: the masses not designed for (per-mass mode: infeasible) and
    what flew them, the verdict thresholds, our settings.
    """
    shown = [metric for metric in METRICS if metric.table6 is not None]
    headers = ["m3 (kg)", *(header for metric in shown for header in metric.table6.headers), "status ours",
               "status paper"]
    lines = ["| " + " | ".join(headers) + " |", "|---" * len(headers) + "|"]
    for mass in masses:
        row = report["masses"].get(f"{mass:g}")
        if row is None:
            continue
        cells = [f"{mass:g}", *(cell for metric in shown for cell in _table6_cells(metric, row, mass)),
                 row["status"], PAPER_STATUS.get(mass, "n/a")]
        lines.append("| " + " | ".join(cells) + " |")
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
    if s.get("uncertainty", _NO_UNCERTAINTY) != _NO_UNCERTAINTY:
        lines.append("\nPlants: each run's drawn from montecarlo.json's settings.uncertainty (parameters "
                     f"{', '.join(s['uncertainty']['parameters']) or 'exact'}); a row per run and controller "
                     "in montecarlo_runs.csv.")
    return "\n".join(lines)


_NO_UNCERTAINTY = uncertainty_to_dict(PlantUncertainty())


def controllers_markdown(report: dict) -> str:
    """The controllers flown on the same plants, per mass (montecarlo.json's "controllers" and "paired").

    Per mass and controller: e_p's mean ± std, 95 % CI and 95 % quantile,
    the smallest cable tension, the status, and the runs that were not
    stable with the exact 95 % upper bound on that probability; then each
    pair's mean difference of e_p with its 95 % CI over the paired runs.
    """
    headers = ["m3 (kg)", "controller", "e_p (m)", "95 % CI", "e_p q95 (m)", "min tension (N)", "status",
               "not stable (95 % bound)"]
    lines = ["| " + " | ".join(headers) + " |", "|---" * len(headers) + "|"]
    for mass in sorted(report["masses"], key=float):
        for name, per_mass in report["controllers"].items():
            row = per_mass[mass]
            e_p, failed = row["position_error_m"], row["failures"]["not_stable"]
            tension = row["min_tension_N"]["min"]
            lines.append("| " + " | ".join([
                mass, name, _pm(e_p["mean"], e_p["std"]), _ci(e_p["ci95_low"], e_p["ci95_high"]),
                "n/a" if e_p["q95"] is None else f"{e_p['q95']:.3g}",
                "n/a" if tension is None else f"{tension:.4g}", row["status"],
                f"{failed['count']} of {row['runs']} (<= {100 * failed['upper_bound_95']:.3g} %)"]) + " |")
    lines += ["", "| m3 (kg) | pair | mean e_p difference (m) | 95 % CI |", "|---|---|---|---|"]
    for pair, per_mass in report["paired"].items():
        for mass in sorted(per_mass, key=float):
            d = per_mass[mass]["position_error_m"]
            cells = [mass, pair, _pm(d["mean"], d["std"]), _ci(d["ci95_low"], d["ci95_high"])]
            lines.append("| " + " | ".join(cells) + " |")
    lines.append("\nSame plants, winds, noise and starts for every controller (common random numbers); a "
                 "difference's CI that excludes 0 says which law does better there.")
    return "\n".join(lines)
