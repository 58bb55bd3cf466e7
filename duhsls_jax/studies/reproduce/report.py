"""The paper's published numbers that `duhsls reproduce` compares with, and its report.md.

Table 5 (peak swing angles kappa and peak controls u_sigma of each controller
in hover), the steady-state tracking errors e_ss of Section 4.2 and the LMC
controller's tracking variance, as printed; `report_markdown` lays ours beside
them from the results that `reproduce.run_reproduce` gathers.
"""

from __future__ import annotations

import math

CONTROLLERS = ("ilqr", "lqr", "lmc")
ANGLES = ("theta1", "theta2", "eta1", "eta2")

PAPER_TABLE5 = {  # kappa (deg) and u_sigma; the second lambda row is lambda2 (model.md)
    "ilqr": {
        "theta1": 4.4,
        "theta2": 1.2,
        "eta1": 2.6,
        "eta2": 1.4,
        "P1": 5589,
        "lambda1_deg": -4,
        "P2": 5862,
        "lambda2_deg": 1.5,
    },
    "lqr": {
        "theta1": 7.7,
        "theta2": 5.1,
        "eta1": 4.3,
        "eta2": 3.2,
        "P1": 5585,
        "lambda1_deg": -8,
        "P2": 5673,
        "lambda2_deg": 1.7,
    },
    "lmc": {
        "theta1": 9.7,
        "theta2": 6.7,
        "eta1": 4.8,
        "eta2": 3.9,
        "P1": 5528,
        "lambda1_deg": -20,
        "P2": 6426,
        "lambda2_deg": -5.2,
    },
}
PAPER_TRACKING_ESS = {
    "condition1": {"ilqr": 0.02, "lqr": 3.57, "lmc": 3.86},
    "condition2": {"ilqr": 0.14, "lqr": 4.13, "lmc": 3.11},
}
PAPER_TRACKING_VAR_LMC = {"condition1": 2.02, "condition2": 0.64}


def _fmt(value, digits=2):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def _within(errors: dict, percent: float) -> bool:
    value = errors.get("x_ss_error_percent")
    return value is not None and math.isfinite(value) and abs(value) <= percent


def _resembles(rows: dict, field: str, aware_key: str, aware: str, unaware: str) -> str:
    """Which design's errors spread less across the plants (the paper's curves are "nearly identical")."""
    def spread(key):
        values = [row[key][field] for row in rows.values() if key in row and row[key][field] is not None]
        return max(values) - min(values) if values else math.inf

    aware_spread, unaware_spread = spread(aware_key), spread("ilqr")
    closer = aware if aware_spread < unaware_spread else unaware
    return (f"the spread across plants is {_fmt(unaware_spread, 3)} m for {unaware} and "
            f"{_fmt(aware_spread, 3)} m for {aware}: the paper's figure resembles {closer}")


def _montecarlo_sections(results: dict) -> list[str]:
    """The Monte Carlo experiments and the robustness curve (`table6.sections_markdown`)."""
    from .table6 import sections_markdown

    body = sections_markdown(results, "###")
    if not body:
        return []
    return ["## Monte Carlo over payloads (Section 4.1, Table 6, Figure 12)", "",
            "Three experiments, each beside the paper's numbers; none is the paper's own, which does not say "
            "what it perturbed (docs/montecarlo.md, \"Table 6: what the paper states\"). table6.md holds "
            "them with the robustness curve.", "", *body]


def _tensions(tree, path=()):
    """(flight path, smallest tension) of every flight record in a stage's results."""
    if not isinstance(tree, dict):
        return
    if "min_tension_N" in tree and not isinstance(tree["min_tension_N"], dict):
        yield "/".join(path), tree["min_tension_N"]
        return
    for key, value in tree.items():
        yield from _tensions(value, (*path, key))


def _tension_section(results: dict) -> list[str]:
    """Each flight's smallest cable tension (the rigid-cable model holds while both cables pull)."""
    rows = [(stage, flight, value) for stage in ("hover", "payload", "wind", "tracking")
            for flight, value in _tensions(results.get(stage))]
    if not rows:
        return []
    slack = [f"{stage}/{flight}" for stage, flight, value in rows if value is not None and value < 0]
    lines = ["## Cable tension", "",
             "The smaller cable's smallest tension over each flight, from the flown plant and wind "
             "(`model.tension`): the model holds the cables rigid, valid only while both pull (> 0 N).", "",
             "| stage | flight | min tension (N) |", "|---|---|---|"]
    lines += [f"| {stage} | {flight} | {_fmt(value, 0)} |" for stage, flight, value in rows]
    lowest = min(rows, key=lambda row: math.inf if row[2] is None else row[2])
    verdict = (f"Slack (a cable would push): {', '.join(slack)}." if slack else
               f"No cable goes slack; the lowest is {_fmt(lowest[2], 0)} N ({lowest[0]}/{lowest[1]}).")
    lines += ["", verdict, ""]
    return lines


def report_markdown(results: dict) -> str:
    """report.md: every table and figure, ours beside the paper's, with the settings stated."""
    s = results["settings"]
    lines = [
        "# duhsls_jax reproduction of Han, Li & Zhang (Aerospace 2026, 13, 329)",
        "",
        "## Settings the paper leaves open (ours)",
        "",
    ]
    lines += [f"- {key}: {value}" for key, value in s.items() if key != "drag"]
    lines += [
        f"- drag constants: Cd = {s['drag']['Cd']}, rho = {s['drag']['rho']} kg/m^3, "
        f"S1 = {s['drag']['S1']}, S2 = {s['drag']['S2']}, S3 = {s['drag']['S3']} m^2 (paper gives none)",
        "",
    ]
    if "hover" in results:
        h = results["hover"]
        lines += [
            "## Hover (Section 4.1): Table 5, Figures 8-10",
            "",
            f"iLQR: {h['solver']['status']} after {h['solver']['iterations']} iterations from the LQR "
            f"guess (cost {h['solver']['initial_cost']:.6g} -> {h['solver']['cost']:.6g}).",
            "",
            "| quantity | iLQR (ours) | iLQR (paper) | LQR (ours) | LQR (paper) | LMC (ours) | LMC (paper) |",
            "|---|---|---|---|---|---|---|",
        ]
        for a in ANGLES:
            row = [f"kappa {a} (deg)"]
            for c in CONTROLLERS:
                row += [_fmt(h[c]["peaks_deg"][a], 1), _fmt(PAPER_TABLE5[c][a], 1)]
            lines.append("| " + " | ".join(row) + " |")
        for key, digits in (("P1", 0), ("lambda1_deg", 1), ("P2", 0), ("lambda2_deg", 1)):
            row = [f"u_sigma {key}"]
            for c in CONTROLLERS:
                row += [_fmt(h[c]["peak_control"][key], digits), _fmt(PAPER_TABLE5[c][key], digits)]
            lines.append("| " + " | ".join(row) + " |")
        row = ["terminal position error (m)"]
        for c in CONTROLLERS:
            row += [_fmt(h[c]["terminal_position_error_m"], 4), "-"]
        lines += [
            "| " + " | ".join(row) + " |",
            "",
            "Figures: figures/fig08_hover_position_swing.png, fig09_hover_pitch.png, "
            "fig10_hover_controls.png",
            "",
        ]
    if "payload" in results:
        lines += [
            "## Payload robustness (Figure 11)",
            "",
            "Terminal position error (m) on plants of each payload: the iLQR designed for 300 kg (the "
            "paper's robustness reading), a design that knows the plant's payload (solved again, "
            "warm-started), and the receding-horizon iLQR (MPC) on the 300 kg design model with its "
            "estimate of the payload (docs/mpc.md).",
            "",
            "| plant payload (kg) | 300 kg design | payload-aware design | aware design status, iterations "
            "| MPC | MPC payload estimate (kg), fallbacks |",
            "|---|---|---|---|---|---|",
        ]
        for m, v in results["payload"].items():
            aware = v.get("ilqr_aware", {})
            design = aware.get("design", {})
            receding = v.get("mpc", {})
            lines.append(f"| {m} | {_fmt(v['ilqr']['terminal_position_error_m'], 4)} | "
                         f"{_fmt(aware.get('terminal_position_error_m'), 4)} | "
                         f"{design.get('status', '-')}, {design.get('iterations', '-')} | "
                         f"{_fmt(receding.get('terminal_position_error_m'), 4)} | "
                         f"{_fmt(receding.get('payload_mass_estimate_kg'), 1)}, "
                         f"{receding.get('replans', {}).get('fallbacks', '-')} |")
        lines += ["", "The paper shows the 240 / 380 kg curves nearly identical to nominal (no numbers); "
                  + _resembles(results["payload"], "terminal_position_error_m", "ilqr_aware",
                               "the payload-aware design", "the 300 kg design") + ".", ""]
    if "wind" in results:
        lines += [
            "## Wind (Figures 13-14): steady-state errors of the iLQR controller",
            "",
            f"Means over the last {s['wind_window_s']} s; % of the initial deviation. "
            "The paper says all stay within 5 %. \"no-wind design\": the paper's Eq. (10) model, flown in "
            "Appendix A's drag; \"wind-aware\": the design model includes that drag under the same profile; "
            "\"MPC\": the receding-horizon iLQR on the no-wind design model with its estimate of a steady "
            "wind.",
            "",
            "| wind | design | x_ss error (m) | (%) | theta1_ss error (deg) | (%) |",
            "|---|---|---|---|---|---|",
        ]
        for name, v in results["wind"].items():
            for key, label in (("ilqr", "no-wind design"), ("ilqr_wind_aware", "wind-aware"), ("mpc", "MPC")):
                w = v.get(key)
                if w is None:
                    continue
                lines.append(
                    f"| {name} | {label} | {_fmt(w['x_ss_error_m'], 3)} | {_fmt(w['x_ss_error_percent'], 1)} "
                    f"| {_fmt(w['theta1_ss_error_deg'], 3)} | {_fmt(w['theta1_ss_error_percent'], 1)} |"
                )
        counts = []
        for key, label in (("ilqr", "no-wind design"), ("ilqr_wind_aware", "wind-aware design"),
                           ("mpc", "MPC")):
            cases = [v[key] for v in results["wind"].values() if key in v]
            counts.append(f"{label} {sum(_within(c, 5.0) for c in cases)} of {len(cases)}")
        lines += ["", "Within the paper's 5 % (x_ss): " + ", ".join(counts) + ".", ""]
    if "tracking" in results:
        lines += [
            "## Trajectory tracking (Section 4.2, Eq. 44, Figures 15-19)",
            "",
            f"e_ss and var_ss: {s['tracking_e_ss']}.",
            "",
            "| condition | controller | e_ss ours (m) | e_ss paper (m) | var_ss ours (m^2) "
            "| e_ss whole run (m) | var_ss whole run (m^2) |",
            "|---|---|---|---|---|---|---|",
        ]
        for cond, v in results["tracking"].items():
            for c in CONTROLLERS + (("mpc",) if "mpc" in v else ()):
                lines.append(
                    f"| {cond} | {c} | {_fmt(v[c]['e_ss_m'], 3)} | "
                    f"{_fmt(PAPER_TRACKING_ESS[cond].get(c), 2)} | "
                    f"{_fmt(v[c]['var_ss_m2'], 3)} | {_fmt(v[c]['e_ss_whole_run_m'], 3)} | "
                    f"{_fmt(v[c]['var_ss_whole_run_m2'], 3)} |"
                )
        paper_var = PAPER_TRACKING_VAR_LMC
        lines += ["", f"Paper: LMC variance {paper_var['condition1']} (condition 1) and "
                  f"{paper_var['condition2']} (condition 2); iLQR near zero.", ""]
    lines += _montecarlo_sections(results)
    lines += _tension_section(results)
    if results.get("failed_stages"):
        lines += ["## Failed stages", ""] + [
            f"- {name}: {results.get('errors', {}).get(name, 'skipped')}" for name in results["failed_stages"]
        ]
    lines += ["", "## Timing (s)", ""] + [f"- {k}: {v:.1f}" for k, v in results["timing_s"].items()]
    return "\n".join(lines) + "\n"
