"""Write the tables of README.md and docs/ from the committed results files.

Each table sits between `<!-- generated:NAME -->` and `<!-- end:NAME -->` in
its Markdown file and ends with a line naming the file(s) and key(s) it was
read from, with the command, machine and date recorded in them. Timings are
the median with [min, max] and the number of repeats; every ratio is of
figures of one run on one machine, and the source line says which.

    python -m benchmarks.docs_tables            # rewrite every table whose files exist
    python -m benchmarks.docs_tables --check    # exit 1 if a committed table differs

A table whose files are absent (the committed `duhsls reproduce` run,
`benchmarks/results/reproduce/`) is left as it is, with a message.
tests/test_docs_tables.py runs the check.
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
REPRODUCE = RESULTS / "reproduce"


class Missing(Exception):
    """A table's results file is absent: the table is left as it is."""


def load(relative: str) -> dict[str, Any]:
    path = ROOT / relative
    if not path.exists():
        raise Missing(f"{relative} is absent")
    return json.loads(path.read_text())


# --- formatting ------------------------------------------------------------------------------------


def sig(value: float, digits: int = 3) -> str:
    """`value` to `digits` significant digits, without exponent where it reads well."""
    if value is None or not math.isfinite(value):
        return "-"
    if value == 0:
        return "0"
    magnitude = math.floor(math.log10(abs(value)))
    if -3 <= magnitude < 6:
        return f"{value:.{max(digits - 1 - magnitude, 0)}f}"
    return f"{value:.{digits - 1}e}"


def ms(figure: dict[str, Any], digits: int = 3) -> str:
    """A timing record in ms: median [min, max] (repeats)."""
    return (
        f"{sig(1e3 * figure['median_s'], digits)} [{sig(1e3 * figure['min_s'], digits)}, "
        f"{sig(1e3 * figure['max_s'], digits)}] ({figure['repeats']})"
    )


def seconds(figure: dict[str, Any], digits: int = 3) -> str:
    """A timing record in s: median [min, max] (repeats)."""
    return (
        f"{sig(figure['median_s'], digits)} [{sig(figure['min_s'], digits)}, "
        f"{sig(figure['max_s'], digits)}] s ({figure['repeats']})"
    )


def ratio(value: float) -> str:
    return f"{value:.1f}x" if value < 10 else f"{value:.0f}x"


def machine_of(data: dict[str, Any]) -> str:
    """'<cores>-core <CPU>, <device kind> x <count>' from a file's provenance (or its older `machine`)."""
    block = data.get("provenance")
    if block:
        m, j = block["machine"], block["jax"]
        if m.get("cpu_model") is None:
            return f"machine not recorded (device {j.get('device_kind') or 'not recorded'})"
        return f"{m['logical_cores']}-core {m['cpu_model']}, {j['device_kind']} x {j['device_count']}"
    m = data.get("machine") or {}
    return (
        f"{m.get('cpu_count', '?')}-core {m.get('cpu_model', '?')}, {m.get('device_kind', '?')} x "
        f"{m.get('num_devices', '?')}"
    )


def load_of(data: dict[str, Any]) -> str:
    block = data.get("provenance")
    if block:
        start, finish = block["load_average"]["start"], block["load_average"]["finish"]
        if not start:
            return "no load average recorded"
        at_end = f", {_load(finish)} at the end" if finish else ""
        return f"load average {_load(start)} at the start{at_end}"
    load = data.get("machine", {}).get("load_average_at_start")
    return f"load average {_load(load)} at the start" if load else "no load average recorded"


def _load(values) -> str:
    return " / ".join(f"{v:.1f}" for v in values) if values else "-"


def run_of(data: dict[str, Any]) -> str:
    """The run a file records: command, date and commit where recorded, machine, load."""
    block = data.get("provenance") or {}
    if not block and not data.get("command") and not data.get("machine"):
        return "the file records no command, date, commit or machine"
    command = (block.get("command") or data.get("command") or "command not recorded").strip()
    date = block.get("date_utc") or data.get("date_utc")
    git = block.get("git") or {}
    commit = git.get("commit")
    parts = [
        f"`{command}`",
        f"{date[:16].replace('T', ' ')} UTC" if date else "date not recorded",
        f"commit {commit[:10]}{_changes(git)}" if commit else "commit not recorded",
        machine_of(data),
        load_of(data),
    ]
    return ", ".join(parts)


def _changes(git: dict[str, Any]) -> str:
    """How the run's tree differed from its commit: nothing, results and docs only, or code too."""
    changed = git.get("changed") or []
    if not git.get("dirty"):
        return ""
    if changed and all(path.startswith(("benchmarks/results/", "docs/")) for path in changed):
        return " (its tree changed in results and docs files only)"
    return f" with uncommitted changes ({', '.join(changed) or 'unlisted'})"


def source(files: list[tuple[str, str]], run: dict[str, Any], note: str = "") -> str:
    """The line under a table: files and keys, then the run they come from."""
    named = "; ".join(f"`{f}` ({k})" for f, k in files)
    return f"Source: {named}. Run: {run_of(run)}.{(' ' + note) if note else ''}"


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


# --- the speed tables ------------------------------------------------------------------------------

ITERATION = "benchmarks/results/iteration.json"
BASELINES = "benchmarks/results/baselines.json"
LIMITS = "benchmarks/results/limits.json"
PARTS = "benchmarks/results/limits_parts/limits.json"
MONTE_CARLO = "benchmarks/results/monte_carlo.json"
PEERS = "benchmarks/results/peers.json"
SWEEPS = "benchmarks/results/sweeps.json"
TUNING = "benchmarks/results/tuning/tuning.json"
TUNING_MPC = "benchmarks/results/tuning_mpc/tuning.json"
TUNED_REPRODUCTION = "benchmarks/results/reproduce_tuned/results.json"
OPTIMUM = "benchmarks/results/optimum.json"
OPTIMUM_PAPER = "benchmarks/results/optimum_paper.json"
OPTIMUM_CHATTERING = "benchmarks/results/optimum_chattering.json"
OPTIMUM_SMOOTH = "benchmarks/results/optimum_smooth.json"
OPTIMUM_CONTEXTS_SMOOTH = "benchmarks/results/optimum_contexts_smooth.json"
TUNING_BOX_3S = "benchmarks/results/tuning_hover3s_box/tuning.json"
TUNING_SMOOTH_3S = "benchmarks/results/tuning_hover3s_smooth/tuning.json"
TUNING_BOX_10S = "benchmarks/results/tuning_hover10s_box/tuning.json"
TUNING_SMOOTH_10S = "benchmarks/results/tuning_hover10s_smooth/tuning.json"
REDESIGN = "benchmarks/results/montecarlo_redesign/montecarlo.json"
GAUSS_NEWTON = "benchmarks/results/gauss_newton.json"
TUNING_MPC_GRADIENT = "benchmarks/results/tuning_mpc_gradient.json"
TUNING_MPC_GRADIENT_10S = "benchmarks/results/tuning_mpc_gradient_10s.json"
GRADIENT = "benchmarks/results/gradient.json"
MPC = "benchmarks/results/mpc.json"
UNCERTAIN_MPC = "benchmarks/results/uncertain_mpc.json"
MPC_SWEEP = "benchmarks/results/mpc_montecarlo"


def _same_run(*files: dict[str, Any]) -> bool:
    return len({(f.get("command"), f.get("date_utc")) for f in files}) == 1


def _iteration_records(data) -> dict[tuple, dict]:
    return {(r["dtype"], r["integrator"], r["horizon"]): r for r in data["iteration"]}


def _parts_sum(record) -> float:
    return sum(record[p]["median_s"] for p in ("jacobians", "backward", "feedback_rollout"))


def numpy_ratio(iteration, baselines) -> tuple[dict, dict, float, float]:
    """The NumPy baseline's iteration over ours at its horizon: against our iteration and our parts' sum."""
    numpy = next(b for b in baselines["baselines"] if b.get("name") == "numpy_ilqr" and "iteration" in b)
    ours = _iteration_records(iteration)[("float64", "rk4", numpy["horizon"])]
    return (
        numpy,
        ours,
        numpy["iteration"]["median_s"] / ours["iteration"]["median_s"],
        numpy["iteration"]["median_s"] / _parts_sum(ours),
    )


def performance_iteration() -> str:
    data = load(ITERATION)
    rows = []
    for (dtype, integrator, n), r in sorted(
        _iteration_records(data).items(), key=lambda kv: (kv[0][0] != "float64", kv[0][1] != "rk4", kv[0][2])
    ):
        derived = r["iteration"]["median_s"] - _parts_sum(r)
        rows.append(
            [
                f"{dtype}, {integrator}, {n}",
                ms(r["iteration"]),
                sig(r["iteration"]["compile_s"], 2),
                ms(r["jacobians"]),
                ms(r["backward"]),
                ms(r["feedback_rollout"]),
                sig(1e3 * derived, 2) + (" (negative)" if derived < 0 else ""),
            ]
        )
    negative = sum(r["line_search_median_s_derived"] < 0 for r in data["iteration"])
    lines = table(
        [
            "dtype, integrator, N",
            "one iteration, ms",
            "its compile, s",
            "linearisation, ms",
            "backward pass, ms",
            "one rollout, ms",
            "iteration minus the three parts, ms",
        ],
        rows,
    )
    lines += [
        "",
        f"Each part is a program of its own, timed apart: in {negative} of {len(rows)} rows the "
        "whole iteration took less than its parts' sum (`line_search_median_s_derived` < 0), so "
        "the last column is no line-search time.",
        "",
        source(
            [
                (
                    ITERATION,
                    "`iteration[]`: `iteration`, `jacobians`, `backward`, "
                    "`feedback_rollout`, `line_search_median_s_derived`",
                )
            ],
            data,
        ),
    ]
    return "\n".join(lines)


def performance_baselines() -> str:
    iteration, baselines = load(ITERATION), load(BASELINES)
    numpy, ours, over_iteration, over_parts = numpy_ratio(iteration, baselines)
    rows = [["one iteration", ms(numpy["iteration"], 4), ms(ours["iteration"]), ratio(over_iteration)]]
    for theirs, mine, label in (
        ("jacobians", "jacobians", "Jacobians (linearisation)"),
        ("backward", "backward", "backward pass"),
        ("forward", "feedback_rollout", "one forward rollout"),
    ):
        rows.append(
            [
                label,
                ms(numpy[theirs], 4),
                ms(ours[mine]),
                ratio(numpy[theirs]["median_s"] / ours[mine]["median_s"]),
            ]
        )
    rows.append(
        [
            "one iteration against the sum of our three parts",
            ms(numpy["iteration"], 4),
            sig(1e3 * _parts_sum(ours)) + " (sum of medians)",
            ratio(over_parts),
        ]
    )
    same = "one run" if _same_run(iteration, baselines) else "two runs"
    lines = table(
        [f"hover, N = {numpy['horizon']}, float64, RK4", "NumPy iLQR, ms", "ours, ms", "NumPy / ours"], rows
    )
    lines += [
        "",
        f"Both files are sections of {same} (same command and date). Our whole iteration at this "
        f"N ({sig(1e3 * ours['iteration']['median_s'])} ms) is shorter than the sum of its parts "
        f"timed apart ({sig(1e3 * _parts_sum(ours))} ms), so the ratio is given both ways: "
        f"{ratio(over_iteration)} against the iteration (`baseline_ratios`), {ratio(over_parts)} "
        "against the parts.",
        "",
        source(
            [
                (BASELINES, f"`baselines[{numpy['name']}]`, `baseline_ratios`"),
                (ITERATION, f"`iteration[float64, rk4, {numpy['horizon']}]`"),
            ],
            baselines,
        ),
    ]
    return "\n".join(lines)


def _limit_rows(limits) -> list[list[str]]:
    probes = limits["limits"]["probes"]
    rows = []
    for key, label in (("one_core", "one core"), ("all_cores", f"{probes['all_cores']['cores']} cores")):
        p = probes[key]
        rows.append(
            [
                f"matmul, {label} (n = {p['matmul']['n']})",
                f"{p['matmul']['flop_per_s'] / 1e9:.1f} GFLOP/s",
                seconds(p["matmul"]),
            ]
        )
        rows.append(
            [
                f"copy, {label} ({p['copy']['bytes_moved'] / 1e6:.0f} MB moved)",
                f"{p['copy']['bytes_per_s'] / 1e9:.1f} GB/s",
                seconds(p["copy"]),
            ]
        )
    return rows


def performance_limits() -> str:
    data = load(LIMITS)
    lines = table(["probe, float64", "rate (median)", "time"], _limit_rows(data))
    rows = []
    for it in data["limits"]["iterations"]:
        one = it["multiples"]["one_core"]
        rows.append(
            [
                str(it["horizon"]),
                ms(it["iteration"]),
                f"{it['flops'] / 1e6:.1f}",
                f"{it['bytes_accessed'] / 1e6:.0f}",
                f"{one['time_over_arithmetic_limit']:.1f}",
                f"{one['time_over_memory_limit']:.2f}",
            ]
        )
    lines += [""] + table(
        [
            "one iteration, N",
            "time, ms",
            "MFLOP",
            "MB accessed",
            "x one-core arithmetic limit",
            "x one-core memory limit",
        ],
        rows,
    )
    lines += [
        "",
        "FLOP and bytes are XLA's cost analysis with loop trip counts; the limits are the probes' "
        "rates of the same run, so each multiple is of one run on one machine.",
        "",
        source(
            [
                (
                    LIMITS,
                    "`limits.probes`, `limits.iterations[].iteration`, `.flops`, "
                    "`.bytes_accessed`, `.multiples.one_core`",
                )
            ],
            data,
        ),
    ]
    return "\n".join(lines)


def performance_parts() -> str:
    data = load(PARTS)
    it = next(i for i in data["limits"]["iterations"] if i["horizon"] == 5000)
    one = it["multiples"]["one_core"]
    rows = [
        [
            "whole iteration",
            ms(it["iteration"]),
            f"{it['flops'] / 1e6:.1f}",
            f"{one['time_over_arithmetic_limit']:.1f}",
            f"{it['bytes_accessed'] / 1e6:.0f}",
            f"{one['time_over_memory_limit']:.1f}",
        ]
    ]
    for key, label in (
        ("linearisation", "linearisation, alone"),
        ("backward_pass", "backward pass"),
        ("feedback_rollout", "one feedback rollout with its cost"),
    ):
        p = it["parts"][key]
        m = p["one_core_multiples"]
        rows.append(
            [
                label,
                ms(p["time"]),
                f"{p['flops'] / 1e6:.1f}",
                f"{m['time_over_arithmetic_limit']:.1f}",
                f"{p['bytes_accessed'] / 1e6:.0f}",
                f"{m['time_over_memory_limit']:.1f}",
            ]
        )
    probes = data["limits"]["probes"]["one_core"]
    lines = table(
        ["N = 5000", "time, ms", "MFLOP", "x arithmetic limit", "MB accessed", "x memory limit"], rows
    )
    lines += [
        "",
        f"One-core limits of the same run: matmul {probes['matmul']['flop_per_s'] / 1e9:.1f} GFLOP/s, "
        f"copy {probes['copy']['bytes_per_s'] / 1e9:.1f} GB/s.",
        "",
        source(
            [(PARTS, "`limits.iterations[N = 5000].parts`, `.multiples.one_core`, `limits.probes.one_core`")],
            data,
        ),
    ]
    return "\n".join(lines)


def performance_monte_carlo() -> str:
    data = load(MONTE_CARLO)
    rows = [
        [
            r["mode"],
            str(r["batch_size"]),
            str(r["num_devices"]),
            seconds(r["evaluate"]),
            f"{r['runs_per_s']:.3g}",
            sig(r["compile_s_estimate"], 2),
        ]
        for r in data["monte_carlo"]
    ]
    n = data["monte_carlo"][0]["horizon"]
    lines = table(
        [
            "mode",
            "runs",
            "devices",
            f"closed loops of {n} steps (redesign: solves too)",
            "runs/s (median)",
            "compile, s (estimate)",
        ],
        rows,
    )
    lines += [
        "",
        source([(MONTE_CARLO, "`monte_carlo[]`: `evaluate`, `runs_per_s`, `compile_s_estimate`")], data),
    ]
    return "\n".join(lines)


def _first_at_or_below(costs, level) -> int | None:
    return next((i for i, c in enumerate(costs) if c <= level), None)


def equal_cost(record) -> dict[str, Any]:
    """Each solver's time to the worse of the two final costs (ours, diffilqrax), from one file.

    Timed where the file holds `equal_cost` (each solve capped where its cost
    history reaches that cost, then timed: `bench_peers._equal_cost`);
    otherwise estimated: the iterations each needs to reach that cost times
    its time per iteration inside its whole solve.
    """
    if "equal_cost" in record:
        timed = record["equal_cost"]
        ours, theirs = timed["ours"], timed["diffilqrax"]
        return {"level": timed["level"], "timed": True,
                "ours_iterations": ours["iterations"], "theirs_iterations": theirs["iterations"],
                "ours_s": ours["solve"]["median_s"], "theirs_s": theirs["solve"]["median_s"]}
    histories = record["stationarity"]["histories"]
    ours_costs, theirs_costs = histories["ours"]["cost"], histories["diffilqrax"]["cost"]
    level = max(ours_costs[-1], theirs_costs[-1])
    k_ours, k_theirs = _first_at_or_below(ours_costs, level), _first_at_or_below(theirs_costs, level)
    ours_per_iteration = record["ours"]["solve"]["median_s"] / record["ours"]["iterations"]
    theirs_per_iteration = record["diffilqrax"]["time_per_iteration_in_solve_s"]
    return {
        "level": level,
        "timed": False,
        "ours_iterations": k_ours,
        "theirs_iterations": k_theirs,
        "ours_s": k_ours * ours_per_iteration,
        "theirs_s": k_theirs * theirs_per_iteration,
    }


def _how(estimates) -> str:
    return "timed" if all(e["timed"] for e in estimates) else "estimate"


def _name(record) -> str:
    return f"{record['scenario'].replace('tracking1', 'tracking 1')}, {record['horizon']}"


def _peer_scaling(records) -> str:
    """How each solver's iteration grows with N, per problem, and the range of the iteration ratio."""
    def theirs(record):
        return record["diffilqrax"]["iteration_derived_median_s"]

    ratios = [theirs(r) / r["ours"]["iteration"]["median_s"] for r in records]
    parts = []
    for scenario in dict.fromkeys(r["scenario"] for r in records):
        runs = sorted((r for r in records if r["scenario"] == scenario), key=lambda r: r["horizon"])
        low, high = runs[0], runs[-1]
        growth = theirs(high) / theirs(low) / (high["horizon"] / low["horizon"])
        how = ("less than linearly" if growth < 0.8 else "more than linearly" if growth > 1.25
               else "about linearly")
        parts.append(f"{how} on {_name(low).split(',')[0]} ({sig(1e3 * theirs(low))} to "
                     f"{sig(1e3 * theirs(high))} ms from N = {low['horizon']} to {high['horizon']})")
    return (f"Per iteration ours is {ratio(min(ratios))} to {ratio(max(ratios))} faster; diffilqrax's "
            f"iteration grows {' and '.join(parts)} "
            "(`peers.comparison[].diffilqrax.iteration_derived_median_s`).")


def performance_peers() -> str:
    data = load(PEERS)
    rows, estimates = [], []
    for r in data["peers"]["comparison"]:
        ours, theirs = r["ours"], r["diffilqrax"]
        it_ratio = theirs["iteration_derived_median_s"] / ours["iteration"]["median_s"]
        eq = equal_cost(r)
        estimates.append(eq)
        rows.append(
            [
                _name(r),
                f"{ms(ours['iteration'])} / {sig(1e3 * theirs['iteration_derived_median_s'])}: "
                f"**{ratio(it_ratio)}**",
                f"{seconds(ours['solve'])} ({ours['iterations']} it.) / {seconds(theirs['solve'])} "
                f"({theirs['iterations']} it., cap): "
                f"{ratio(theirs['solve']['median_s'] / ours['solve']['median_s'])}",
                f"{eq['ours_s']:.2f} s ({eq['ours_iterations']} it.) / {eq['theirs_s']:.1f} s "
                f"({eq['theirs_iterations']} it.): {ratio(eq['theirs_s'] / eq['ours_s'])}",
            ]
        )
    lines = table(
        [
            "problem, N",
            "one iteration, ms: ours / diffilqrax",
            "whole solve: ours / diffilqrax",
            f"to the worse final cost: ours / diffilqrax ({_how(estimates)})",
        ],
        rows,
    )
    how = ("each solve capped at the first iterate of its own cost history at or below that cost, timed "
           "in the same alternating rounds (`equal_cost`)" if _how(estimates) == "timed" else
           "the iterations its cost history needs to reach it times its time per iteration within its solve "
           "(an estimate: this file predates the timed capped solves)")
    lines += ["", _peer_scaling(data["peers"]["comparison"])]
    lines += [
        "",
        "diffilqrax's iteration is the median of its solve capped at 2 iterations minus capped at 1 "
        "(`iteration_derived_median_s`: one median, no spread). The whole-solve ratio sets our converged "
        "solve against its 200 iterations at its cap, which end at a lower cost than ours on tracking 1; "
        f"the last column is each solver's time to the worse of the two final costs: {how}.",
        "",
        source(
            [
                (
                    PEERS,
                    "`peers.comparison[]`: `ours.iteration`, `ours.solve`, "
                    "`diffilqrax.iteration_derived_median_s`, `diffilqrax.solve`, "
                    "`diffilqrax.time_per_iteration_in_solve_s`, `stationarity.histories`",
                )
            ],
            data,
        ),
    ]
    return "\n".join(lines)


def performance_peer_minima() -> str:
    data = load(PEERS)
    rows = []
    for r in data["peers"]["comparison"]:
        m = r["minima"]
        hu = m["final_hu_max"]
        angles = m["thrust_angles"]
        rows.append(
            [
                _name(r),
                f"{m['ours']:.7g} ({r['ours']['iterations']}) / {m['ours_gauss_newton']:.7g} "
                f"({r['ours_gauss_newton']['iterations']}) / {m['diffilqrax']:.7g} "
                f"({r['diffilqrax']['iterations']})",
                f"{hu['ours']:.2g} / {hu['ours_gauss_newton']:.2g} / {hu['diffilqrax']:.2g}",
                " / ".join(
                    f"{max(angles[k]['max_abs_rad']):.3g}"
                    for k in ("ours", "ours_gauss_newton", "diffilqrax")
                ),
                f"{r['ours']['compile_s']['solve']:.1f} / {r['diffilqrax']['compile_s']['solve']:.1f} "
                f"(+ {r['diffilqrax']['compile_s']['iteration1']:.0f} + "
                f"{r['diffilqrax']['compile_s']['iteration2']:.0f} for its capped solves)",
            ]
        )
    lines = table(
        [
            "problem, N",
            "J (iterations): our default / our Gauss-Newton / diffilqrax",
            "final max_t abs(hu_t)",
            "max abs(thrust angle), rad",
            "compile of the solve, s: ours / diffilqrax",
        ],
        rows,
    )
    lines += [
        "",
        "max_t abs(hu_t) is diffilqrax's stationarity measure, its unregularised Gauss-Newton backward "
        "pass, applied to each final solution (0 at a stationary point of the Gauss-Newton model). "
        "Without control limits (`control_limits`) the hover's thrust angles wander to tens of radians "
        "(the limits are +-0.44 rad); the comparison is of unconstrained problems only, as diffilqrax "
        "takes no bounds.",
        "",
        source(
            [
                (
                    PEERS,
                    "`peers.comparison[]`: `minima`, `minima.final_hu_max`, "
                    "`minima.thrust_angles.*.max_abs_rad`, `*.iterations`, `ours.compile_s.solve`, "
                    "`diffilqrax.compile_s`",
                )
            ],
            data,
        ),
    ]
    return "\n".join(lines)


def performance_peer_gradients() -> str:
    data = load(PEERS)
    rows = []
    groups = ("Q", "R", "F", "x0")
    for g in data["peers"]["gradients"]:
        n = g["horizon"]
        ours = g["ours"]["agreement"]
        rows.append(
            [f"ours, implicit (KKT), N = {n}"]
            + [f"{ours[k]['relative_error']:.2g} ({ours[k]['fd_steps_relative_spread']:.2g})" for k in groups]
        )
        for key, label in (
            ("exact_hessian", "exact Hessian"),
            ("gauss_newton_hessian", "Gauss-Newton Hessian"),
        ):
            theirs = g["diffilqrax"][key]["agreement"]
            rows.append(
                [f"diffilqrax, {label}, N = {n}"]
                + [
                    f"{theirs[k]['relative_error']:.2g} ({theirs[k]['fd_steps_relative_spread']:.2g})"
                    for k in groups
                ]
            )
    lines = table(
        ["gradient (relative error against its own central differences; their step spread)"] + list(groups),
        rows,
    )
    lines += [
        "",
        source(
            [
                (
                    PEERS,
                    "`peers.gradients[]`: `ours.agreement.*`, "
                    "`diffilqrax.{exact_hessian,gauss_newton_hessian}.agreement.*`: `relative_error`, "
                    "`fd_steps_relative_spread`",
                )
            ],
            data,
        ),
    ]
    return "\n".join(lines)


def readme_speed() -> str:
    iteration, baselines, peers, limits, mc = (
        load(f) for f in (ITERATION, BASELINES, PEERS, LIMITS, MONTE_CARLO)
    )
    _, ours, over_iteration, over_parts = numpy_ratio(iteration, baselines)
    by = {(r["scenario"], r["horizon"]): r for r in peers["peers"]["comparison"]}
    it = {
        s: by[(s, 5000)]["diffilqrax"]["iteration_derived_median_s"]
        / by[(s, 5000)]["ours"]["iteration"]["median_s"]
        for s in ("hover", "tracking1")
    }
    eq = {s: equal_cost(by[(s, 5000)]) for s in ("hover", "tracking1")}
    lim = next(i for i in limits["limits"]["iterations"] if i["horizon"] == 5000)
    robust = max((r for r in mc["monte_carlo"] if r["mode"] == "robust"), key=lambda r: r["batch_size"])

    rows = [
        [
            f"a plain NumPy iLQR's iteration over ours, N = {ours['horizon']}",
            f"{ratio(over_iteration)} ({ratio(over_parts)} against our parts' sum)",
        ],
        [
            "diffilqrax's iteration over ours, N = 5000, hover / tracking 1",
            f"{ratio(it['hover'])} / {ratio(it['tracking1'])}",
        ],
        [
            f"diffilqrax's time to the worse final cost over ours, same ({_how(eq.values())})",
            f"{ratio(eq['hover']['theirs_s'] / eq['hover']['ours_s'])} / "
            f"{ratio(eq['tracking1']['theirs_s'] / eq['tracking1']['ours_s'])}",
        ],
        [
            "one iteration, N = 5000, over the one-core arithmetic / memory limit",
            f"{lim['multiples']['one_core']['time_over_arithmetic_limit']:.1f}x / "
            f"{lim['multiples']['one_core']['time_over_memory_limit']:.1f}x",
        ],
        [
            f"robust Monte Carlo, {robust['batch_size']} closed loops of {robust['horizon']} steps, "
            f"{robust['num_devices']} devices",
            seconds(robust["evaluate"]),
        ],
    ]
    m = iteration["machine"]

    def when(d):
        return d["date_utc"][:16].replace("T", " ")

    runs: dict[tuple, tuple[list[str], list[str], dict]] = {}  # a run -> its rows, its files, a file of it
    for row, name, data in (("1", "baselines", baselines), ("1", "iteration", iteration),
                            ("2-3", "peers", peers), ("4", "limits", limits), ("5", "monte_carlo", mc)):
        rows_of, names, _ = runs.setdefault((data.get("command"), data.get("date_utc")), ([], [], data))
        rows_of.extend(r for r in [row] if r not in rows_of)
        names.append(f"`{name}.json`")
    sources = "; ".join(f"row{'s' if len(r) > 1 or '-' in r[0] else ''} {', '.join(r)}: {', '.join(n)} "
                        f"({when(d)} UTC)" for r, n, d in runs.values())
    lines = table(["float64, RK4", "figure"], rows)
    lines += [
        "",
        f"Source (`benchmarks/results/`, one run per date, {m['cpu_count']}-core {m['cpu_model']}): "
        f"{sources}; every ratio is of one run's figures. Keys, spreads, caveats: `docs/performance.md`.",
    ]
    return "\n".join(lines)


GRADIENT_TUNED = "benchmarks/results/gradient_tracking_tuned.json"


def _gradient_summary(relative: str) -> tuple[dict, str, int, int, float, list[str]]:
    """(file, scenario, entries, entries within the bound, the bound, the others described)."""
    data = load(relative)
    record = data["records"][0]
    errors = {k: v["best_relative_error"] for k, v in record["finite_differences"].items()}
    outliers = [k for k, e in errors.items() if e > 1e-6]
    bound = max(e for k, e in errors.items() if k not in outliers)
    described = []
    for k in outliers:
        v = record["finite_differences"][k]
        fds = [abs(f["fd"]) for f in v["fd"]]
        if abs(v["kkt"]) < 1e-20 and max(fds) < 1e-8:
            described.append(
                f"{k} a zero derivative ({v['kkt']:.0e}; relative error 1.0, `fd_best_relative_error_max`)"
            )
        else:
            described.append(f"{k} at {errors[k]:.1e}")
    return data, record["scenario"], len(errors), len(errors) - len(outliers), bound, described


def tuning_gradient(relative: str) -> str:
    """docs/tuning.md's gradient at the paper's scale, one `bench_gradient` file: costs, accuracy, minima."""
    data = load(relative)
    record = data["records"][0]
    solve, forward, both = record["solve"], record["forward"], record["value_and_gradient"]
    base = record["base"]
    rows = [
        [f"solve from the LQR guess (tolerance {record['solver_tolerance']:g})",
         f"{seconds(solve)}, {solve['iterations']} iterations, {solve['status']}; "
         f"compile {solve['compile_s']:.1f} s"],
        ["forward: solve, Newton polish, gains, closed loop",
         f"{seconds(forward)}; compile {forward['compile_s']:.1f} s"],
        ["value and gradient", f"{seconds(both)} = {both['ratio_to_forward']:.2f} x the forward; compile "
                               f"{both['compile_s']:.1f} s"],
        ["peak RSS (compilation included)",
         f"{both['peak_rss_mb'] / 1e3:.1f} GB after the gradient (`value_and_gradient.peak_rss_mb`), "
         f"{record['peak_rss_mb_after_fd'] / 1e3:.1f} GB after the differences (`peak_rss_mb_after_fd`)"
         + (f", {data['peak_rss_mb'] / 1e3:.1f} GB at the end (`peak_rss_mb`)"
            if "peak_rss_mb" in data else "")],
        ["controls at a limit in the design (the gradient's)",
         str(base["gradient_program"]["controls_at_limit"])],
    ]
    shooting = record.get("shooting")
    if shooting:
        worst = max(max(e["relative_error_per_step"]) for e in shooting["entries"].values())
        rows.append(["single shooting (`gradient=\"shooting\"`), same objective",
                     f"{seconds(shooting)}, compile {shooting['compile_s']:.0f} s; objective "
                     f"{shooting['value']:.4g} (the open-loop replay of the controls); gradient off by up to "
                     f"{worst:.0e} (relative)"])
    s = record
    lines = [f"{s['scenario']}, {s['duration_s']:g} s at Ts = {s['ts']} s (N = {s['horizon']}), "
             f"{s['dtype']}, "
             f"the law flown on a {s['plant_payload_kg']:g} kg plant.", ""]
    lines += table(["figure", "measured"], rows)
    errors = {k: v["best_relative_error"] for k, v in record["finite_differences"].items()}
    changes = sum(f["active_set_changes"] for v in record["finite_differences"].values() for f in v["fd"])
    listed = ", ".join(f"{k} {e:.1e}" for k, e in errors.items())
    lines += ["", f"KKT gradient against central differences of re-solves, the best of "
              f"{len(next(iter(record['finite_differences'].values()))['fd'])} steps per entry (relative "
              f"error): {listed}; {changes} active-set changes in all the re-solves. The forward program "
              "from "
              f"the LQR guess ended at objective {base['forward_program_from_lqr_guess']['objective']:.7g} "
              f"({base['forward_program_from_lqr_guess']['controls_at_limit']} controls at a limit), the "
              f"gradient's program at {base['gradient_program']['objective']:.7g} "
              f"({base['gradient_program']['controls_at_limit']}); the differences are re-solves "
              "warm-started at the gradient's design (`base`).",
              "", source([(relative, "`records[0].solve`, `.forward`, `.value_and_gradient`, "
                                     "`.finite_differences.*.best_relative_error`, `.base`, `.shooting`")],
                         data)]
    return "\n".join(lines)


def readme_gradients() -> str:
    hover, name_h, n_h, ok_h, bound_h, out_h = _gradient_summary(GRADIENT)
    tuned, name_t, n_t, ok_t, bound_t, out_t = _gradient_summary(GRADIENT_TUNED)
    record = hover["records"][0]
    return (
        f"Gradients (KKT) through the {record['duration_s']:g} s {name_h} solve, N = {record['horizon']}, "
        f"against central differences of re-solves: {ok_h} of {n_h} entries within {bound_h:.0e}; "
        + "; ".join(out_h)
        + f" (`benchmarks/results/gradient.json`, `records[0].finite_differences`). Tracking 1, tuned "
        f"weights: {ok_t} of {n_t} within {bound_t:.0e} (`gradient_tracking_tuned.json`)."
    )


# --- the reproduction ------------------------------------------------------------------------------

REPRODUCE_FILES = (
    "benchmarks/results/reproduce/results.json",
    "benchmarks/results/reproduce/montecarlo/per_mass/montecarlo.json",
    "benchmarks/results/reproduce/montecarlo/robust/montecarlo.json",
)


def _within(case: dict, percent: float) -> bool:
    value = case.get("x_ss_error_percent")
    return value is not None and math.isfinite(value) and abs(value) <= percent


def readme_reproduction() -> str:
    results, per_mass, robust = (load(f) for f in REPRODUCE_FILES)
    t = results["tracking"]
    h = results["hover"]["solver"]

    def mass(report, m):
        return report["masses"][f"{m:g}"]

    sampled = results["montecarlo_uncertain"]["nominal_uncertain"]
    curve = results["robustness_curve"]
    aware = [v["ilqr_wind_aware"] for v in results["wind"].values() if "ilqr_wind_aware" in v]
    rows = [
        [
            "tracking e_ss, iLQR, condition 1 / 2",
            f"{t['condition1']['ilqr']['e_ss_m']:.3f} / {t['condition2']['ilqr']['e_ss_m']:.3f} m",
            "0.02 / 0.14 m",
        ],
        [
            "tracking e_ss, LQR, condition 1 / 2",
            f"{t['condition1']['lqr']['e_ss_m']:.3f} / {t['condition2']['lqr']['e_ss_m']:.3f} m",
            "3.57 / 4.13 m",
        ],
        [
            "hover solve from the LQR guess",
            f"{h['iterations']} iterations ({h['status']}), "
            f"J {100 * (h['cost'] / h['initial_cost'] - 1):+.0f} %",
            "1-2 iterations",
        ],
        [
            "Monte Carlo e_p, a design per payload, exact plant, 200 / 500 kg",
            f"{sig(mass(per_mass, 200)['position_error_m']['mean'], 2)} / "
            f"{sig(mass(per_mass, 500)['position_error_m']['mean'], 2)} m ({mass(per_mass, 200)['status']} / "
            f"{mass(per_mass, 500)['status']})",
            "0.031 / 0.064 m, stable (Table 6)",
        ],
        [
            "the same, the one 300 kg design on sampled plants "
            f"(`{results['settings']['montecarlo_uncertainty']}`), 200 / 300 / 500 kg",
            " / ".join(sig(mass(sampled, m)["position_error_m"]["mean"], 2) for m in (200, 300, 500)) + " m",
            "0.031 / 0.042 / 0.064 m",
        ],
        [
            "parameter spread at which the 300 kg design's mean e_p at 300 kg reaches 0.042 m",
            f"{sig(100 * curve['paper_mean_at_spread'], 2)} %",
            "(not stated)",
        ],
        [
            "wind, x_s error within 5 %, design with the drag in its model",
            f"{sum(_within(c, 5.0) for c in aware)} of {len(aware)} cases",
            "all within 5 %",
        ],
    ]
    lines = table(["", "ours", "paper"], rows)
    lines += [
        "",
        "Model invalid: a cable went slack in some run (the rigid-cable model no longer holds). Source: "
        "`benchmarks/results/reproduce/` (`results.json`: `tracking`, `hover.solver`, `wind`, "
        "`montecarlo_uncertain.nominal_uncertain.masses`, `robustness_curve.paper_mean_at_spread`; "
        f"`montecarlo/*/montecarlo.json`: `masses`). Run: {run_of(results)}.",
    ]
    return "\n".join(lines)


def reproduce_results() -> str:
    """docs/reproduce.md's results table: every headline of the committed reproduction, beside the paper."""
    from duhsls_jax.studies.montecarlo import METRICS
    from duhsls_jax.studies.reproduce.report import PAPER_TABLE5, PAPER_TRACKING_ESS, PAPER_TRACKING_VAR_LMC

    results, per_mass, robust = (load(f) for f in REPRODUCE_FILES)
    paper_table6 = next(m for m in METRICS if m.name == "position_error_m").table6.paper
    hover, h, t = results["hover"], results["hover"]["solver"], results["tracking"]
    rows = [["hover iLQR from the LQR guess",
             f"{h['status']}, {h['iterations']} iterations, "
             f"J {sig(h['initial_cost'], 4)} -> {sig(h['cost'], 5)}",
             "\"1-2 iterations\""]]
    for c in ("ilqr", "lqr", "lmc"):
        peaks, paper = hover[c]["peaks_deg"], PAPER_TABLE5[c]
        rows.append([f"Table 5 kappa theta1 / theta2 (deg), {c}",
                     f"{peaks['theta1']:.1f} / {peaks['theta2']:.1f}",
                     f"{paper['theta1']} / {paper['theta2']}"])
    control, paper = hover["ilqr"]["peak_control"], PAPER_TABLE5["ilqr"]
    rows += [["Table 5 peak P1 / P2 (N), ilqr", f"{control['P1']:.0f} / {control['P2']:.0f}",
              f"{paper['P1']} / {paper['P2']}"],
             ["Table 5 lambda1 / lambda2 extreme (deg), ilqr",
              f"{control['lambda1_deg']:.1f} / {control['lambda2_deg']:.1f} (limits +-25)",
              f"{paper['lambda1_deg']} / {paper['lambda2_deg']}"]]
    payload = results["payload"]
    designs = (("ilqr", "the 300 kg iLQR design"), ("ilqr_aware", "a design that knows the payload"),
               ("mpc", "the receding-horizon iLQR on the 300 kg model (ours, not in the paper)"))
    for design, what in designs:
        if design not in payload["240"]:
            continue
        errors = [payload[m][design]["terminal_position_error_m"] for m in ("240", "380")]
        rows.append([f"payload 240 / 380 kg, terminal position error, {what}",
                     f"{sig(errors[0])} / {sig(errors[1])} m", "\"nearly identical\" curves"])
    wind = results["wind"]
    constant = [wind[k]["ilqr"] for k in ("constant5", "constant10")]
    rows.append(["wind, constant 5 / 10 m/s, steady x_s error, the no-wind design",
                 f"{sig(constant[0]['x_ss_error_m'], 2)} / {sig(constant[1]['x_ss_error_m'], 2)} m "
                 f"({abs(constant[0]['x_ss_error_percent']):.0f} % / "
                 f"{abs(constant[1]['x_ss_error_percent']):.0f} % of the initial deviation)",
                 "\"within 5 %\""])
    within = {d: sum(_within(v[d], 5.0) for v in wind.values() if d in v)
              for d in ("ilqr", "ilqr_wind_aware", "mpc")}
    receding = (f"; the receding-horizon iLQR on the no-wind model {within['mpc']} of {len(wind)}"
                if all("mpc" in v for v in wind.values()) else "")
    rows.append(["wind, the five profiles, x_s error within 5 %",
                 f"no-wind design {within['ilqr']} of {len(wind)}; design with the drag in its model "
                 f"{within['ilqr_wind_aware']} of {len(wind)}{receding}", "\"within 5 %\""])
    if all("mpc" in t[k] for k in ("condition1", "condition2")):
        ours = [t[k]["mpc"]["e_ss_m"] for k in ("condition1", "condition2")]
        rows.append(["tracking e_ss, condition 1 / 2, the receding-horizon iLQR (ours, not in the paper)",
                     f"{ours[0]:.3f} / {ours[1]:.3f} m", "-"])
    for c in ("ilqr", "lqr", "lmc"):
        ours = [t[k][c]["e_ss_m"] for k in ("condition1", "condition2")]
        paper = [PAPER_TRACKING_ESS[k][c] for k in ("condition1", "condition2")]
        variances = [t[k][c]["var_ss_m2"] for k in ("condition1", "condition2")]
        extra = f" (variance {variances[0]:.2f} / {variances[1]:.2f} m^2)" if c == "lmc" else ""
        paper_extra = (f" (variance {PAPER_TRACKING_VAR_LMC['condition1']} / "
                       f"{PAPER_TRACKING_VAR_LMC['condition2']})" if c == "lmc" else "")
        rows.append([f"tracking e_ss, condition 1 / 2, {c}", f"{ours[0]:.3f} / {ours[1]:.3f} m{extra}",
                     f"{paper[0]} / {paper[1]} m{paper_extra}"])
    sampled = results.get("montecarlo_uncertain") or {}
    sweeps = [(per_mass, "experiment 1, a design per payload, exact plant"),
              (robust, "one 300 kg design, exact plant")]
    sweeps += [(sampled[key], what) for key, what in (
        ("per_mass_uncertain", "experiment 2, a design per payload, sampled plants"),
        ("nominal_uncertain", "experiment 3, one 300 kg design, sampled plants")) if key in sampled]
    for report, what in sweeps:
        errors = [report["masses"][f"{m:g}"]["position_error_m"]["mean"] for m in TABLE6_MASSES]
        statuses = " / ".join(report["masses"][f"{m:g}"]["status"] for m in TABLE6_MASSES)
        rows.append([f"Table 6 e_p, {what}, 200 / 300 / 400 / 500 / 510 kg",
                     " / ".join(sig(e, 2) for e in errors) + f" m ({statuses})",
                     " / ".join(f"{paper_table6[m][0]:g}" for m in TABLE6_MASSES)
                     + " m, stable, marginal at 510 kg"])
    curve = results.get("robustness_curve")
    if curve:
        crossing = curve["paper_mean_at_spread"]
        rows.append(["robustness curve, 300 kg design at 300 kg: parameter spread where our mean e_p "
                     "rises through the paper's",
                     "not within the spreads flown" if crossing is None else f"about {100 * crossing:.2g} %",
                     "0.042 m (a spread it does not state)"])
    lines = table(["result", "ours", "paper"], rows)
    named = "{per_mass,robust" + (",per_mass_uncertain,nominal_uncertain" if sampled else "") + "}"
    lines += ["", "Source: `benchmarks/results/reproduce/results.json` (`hover`, `payload`, `wind`, "
              "`tracking`" + (", `robustness_curve`" if curve else "") + f") and `montecarlo/{named}/"
              "montecarlo.json` (`masses.*.position_error_m.mean`, `.status`). "
              f"Run: {run_of(results)}."]
    return "\n".join(lines)


TABLE6_MASSES = (200.0, 300.0, 400.0, 500.0, 510.0)


def montecarlo_experiments() -> str:
    """docs/montecarlo.md's experiments: e_p at Table 6's masses in each, and the robustness curve."""
    from duhsls_jax.studies.montecarlo import METRICS

    results = load(REPRODUCE_FILES[0])
    if "montecarlo_uncertain" not in results or "robustness_curve" not in results:
        raise Missing(f"{REPRODUCE_FILES[0]} holds no Monte Carlo experiments on sampled plants")
    paper = next(m for m in METRICS if m.name == "position_error_m").table6.paper
    exact, sampled = results["montecarlo"], results["montecarlo_uncertain"]
    reports = {"1. a design per payload, exact plant": exact["per_mass"],
               "beside 1: one 300 kg design, exact plant": exact["robust"],
               "2. a design per payload, sampled plants": sampled["per_mass_uncertain"],
               "3. one 300 kg design, sampled plants": sampled["nominal_uncertain"]}

    def cell(row):
        if row is None:
            return "-"
        e = row["position_error_m"]
        return f"{sig(e['mean'], 2)} ± {sig(e['std'], 2)} ({row['status']})"

    rows = [[name, *(cell(report["masses"].get(f"{m:g}")) for m in TABLE6_MASSES)]
            for name, report in reports.items()]
    rows.append(["the paper", *(f"{paper[m][0]:g} ± {paper[m][1]:g}" for m in TABLE6_MASSES)])
    lines = ["e_p (m), mean ± std over the runs of each mass (status):", ""]
    lines += table(["experiment", *(f"{m:g} kg" for m in TABLE6_MASSES)], rows)
    curve = results["robustness_curve"]
    rows = [[f"{100 * p['spread']:g} %", f"{sig(p['position_error_m']['mean'], 2)} ± "
             f"{sig(p['position_error_m']['std'], 2)}", sig(p["over_paper"], 3),
             sig(p["std_over_mean"], 2), p["status"]] for p in curve["points"]]
    crossing = curve["paper_mean_at_spread"]
    lines += ["", f"Robustness curve, the 300 kg design at {curve['payload_mass_kg']:g} kg, uniform spread "
              "on every physical parameter (the paper: 0.042 ± 0.007 m, sigma / mu 0.17):", ""]
    lines += table(["spread", "e_p (m)", "ours / paper", "sigma / mu", "status"], rows)
    lines += ["", ("Our mean e_p rises through the paper's at about "
                   f"{100 * crossing:.2g} % spread." if crossing is not None else
                   "Our mean e_p does not rise through the paper's within the spreads flown."),
              "", "Source: `benchmarks/results/reproduce/results.json` (`montecarlo.{per_mass,robust}`, "
              "`montecarlo_uncertain.*`: `masses.*.position_error_m`, `.status`; `robustness_curve.points`, "
              f"`.paper_mean_at_spread`). Run: {run_of(results)}."]
    return "\n".join(lines)


def reproduce_timing() -> str:
    """docs/reproduce.md's timing sentence: the committed run's `timing_s`, stage by stage."""
    results = load(REPRODUCE_FILES[0])
    timing = results["timing_s"]
    stages = ", ".join(f"{name} {timing[name]:.1f} s" for name in timing if name != "total")
    return (f"The committed run took {timing['total']:.0f} s in all ({stages}; `results.json`, `timing_s`). "
            f"Run: {run_of(results)}.")


# --- studies ---------------------------------------------------------------------------------------


def montecarlo_redesign() -> str:
    """docs/montecarlo.md's redesign sweep at 2 runs per mass: its stages, solves and the 700-run estimate."""
    data = load(REDESIGN)
    timing, design, solves = data["timing_s"], data["design"], data["solves"]
    iterations = solves["iterations"]
    runs = data["settings"]["num_runs"]
    scale = 700 / runs
    rows = [
        [f"designs ({design['solved']} of {design['designs']} masses solved, "
         f"{data['settings']['design_chains']} chains; `timing_s.design`)", f"{timing['design']:.1f} s",
         f"{timing['design']:.0f} s"],
        ["compile (`timing_s.compile`)", f"{timing['compile']:.1f} s", f"{timing['compile']:.0f} s"],
        ["solving and flying the runs (`timing_s.simulate`)", f"{timing['simulate']:.1f} s",
         f"about {timing['simulate'] * scale:.0f} s"],
        ["whole sweep (`timing_s.total`)", f"{timing['total']:.1f} s",
         f"about {timing['total'] + timing['simulate'] * (scale - 1):.0f} s"],
    ]
    lines = table(["", f"{runs} runs, measured", "700 runs, the flying scaled by " + f"{scale:g}"], rows)
    statuses = ", ".join(f"{v} {k}" for k, v in solves["statuses"].items())
    lines += [
        "",
        f"The solves (`solves`): {solves['solved']} of {solves['runs']} runs solved ({statuses}), "
        f"{iterations['total']} iterations (mean {iterations['mean']:.1f}, median {iterations['median']:g}, "
        f"max {iterations['max']}), {iterations['at_cap']} at the cap; {solves['not_solved']} runs not "
        "solved (payloads above the hover limit), flown by the heaviest feasible design. That is "
        f"{timing['simulate'] / iterations['total']:.3f} s of wall clock per iteration on the "
        f"{data['settings']['devices']} devices, flights and rollouts included.",
        "",
        source([(REDESIGN, "the keys named")], data),
    ]
    return "\n".join(lines)


def montecarlo_per_mass() -> str:
    """docs/montecarlo.md's per-mass sweep of record: the committed reproduction's, its stages and designs."""
    data = load(REPRODUCE_FILES[1])
    timing, design = data["timing_s"], data["design"]
    iterations = design["iterations"]
    statuses = ", ".join(f"{v} {k}" for k, v in design["statuses"].items())
    return (f"The committed reproduction's per-mass sweep ({data['settings']['num_runs']} runs, "
            f"{data['settings']['devices']} devices; `{REPRODUCE_FILES[1]}`): whole sweep "
            f"{timing['total']:.1f} s (`timing_s.total`), designs {timing['design']:.1f} s, compile "
            f"{timing['compile']:.1f} s (of it the designs' {timing['design_compile']:.1f} s), flying "
            f"{timing['simulate']:.1f} s; {design['designs']} designs ({statuses}), iterations mean "
            f"{iterations['mean']:.1f}, median {iterations['median']:g}, max {iterations['max']} (`design`). "
            f"Run: {run_of(data)}.")


def montecarlo_sweeps() -> str:
    data = load(SWEEPS)
    s = data["sweeps"]
    rows = []
    for group, name in (
        ("per_mass", "two_chains"),
        ("per_mass", "one_chain"),
        ("per_mass", "cold"),
        ("redesign", "warm"),
        ("redesign", "cold"),
    ):
        r = s[group][name]
        timing = r.get("timing_s") or {}
        solves = r.get("solves") or {}
        iterations = solves.get("iterations") or r.get("iterations") or r["designs"].get("iterations") or {}
        rows.append(
            [
                f"{group.replace('_', '-')}, {name.replace('_', ' ')}",
                f"{r['wall_s']:.1f}",
                sig(timing.get("compile"), 3) if timing else "-",
                f"{iterations.get('mean', float('nan')):.1f} / {iterations.get('max', '-')}",
                f"{_load(r.get('load_average_before'))}",
            ]
        )
    st = s["settings"]
    lines = table(["sweep", "wall, s", "compile, s", "iterations mean / max", "load average before"], rows)
    lines += [
        "",
        f"{len(st['masses'])} masses x {st['runs_per_mass']} runs, {st['duration']:g} s, "
        f"Ts = {st['ts']:g} s; one wall time each (one run of each sweep).",
        "",
        source(
            [
                (
                    SWEEPS,
                    "`sweeps.{per_mass,redesign}.*`: `wall_s`, `timing_s.compile`, "
                    "`iterations` (or `solves.iterations`), `load_average_before`",
                )
            ],
            data,
        ),
    ]
    return "\n".join(lines)


def tuning_heldout(relative: str = TUNING) -> str:
    """docs/tuning.md's held-out table of one committed tuning (`relative`), with its run's timing."""
    data = load(relative)
    rows = [
        [case.replace("_", " "), f"{v['paper']:.6g}", f"{v['tuned']:.6g}", f"{v['tuned'] / v['paper']:.2f}"]
        for case, v in data["heldout"].items()
    ]
    better = sum(v["tuned"] < v["paper"] for k, v in data["heldout"].items() if k != "total")
    cases = sum(1 for k in data["heldout"] if k != "total")
    lines = table(["held-out case", "objective, paper's weights", "tuned", "tuned / paper"], rows)
    timing = data["timing_s"]
    steps = [h for h in data["history"] if not h["skipped"]]
    norms = [h["grad_norm"] for h in steps]
    lines += [
        "",
        f"Training objective (`history[].objective`) {sig(steps[0]['objective'], 6)} at the paper's weights, "
        f"best {sig(min(h['objective'] for h in steps), 6)} in {len(data['history'])} steps "
        f"({len(data['history']) - len(steps)} skipped); the gradient's norm (`history[].grad_norm`) from "
        f"{sig(min(norms))} to {sig(max(norms))}.",
        f"The tuned weights are lower on {better} of {cases} cases. Timing of this run: first step "
        f"with its compile {timing['first_step_with_compile']:.0f} s, later steps "
        f"{timing['per_step_after_first']:.1f} s each (mean), total {timing['total'] / 60:.1f} min.",
        "",
        source([(relative, "`heldout.*.paper`, `.tuned`, `timing_s`")], data),
    ]
    return "\n".join(lines)


def tuning_default_run() -> str:
    """docs/tuning.md's figures of the default tuning: time, exact gradients, objective, weights."""
    data = load(TUNING)
    timing, history = data["timing_s"], data["history"]
    statuses = [step[0] for step in data["design_status_per_step"]]  # per step, per scenario (one attempt)
    names = data["settings"]["scenarios"]
    exact = [[s.startswith("converged") for s in step] for step in statuses]
    per_scenario = []
    for i, name in enumerate(names):
        count = sum(step[i] for step in exact)
        first = next((k + 1 for k, step in enumerate(exact) if all(later[i] for later in exact[k:])), None)
        since = "" if count in (0, len(exact)) or first is None else f", all from step {first} on"
        per_scenario.append(f"{name.replace('tracking', 'tracking ')} {count} of {len(exact)}{since}")
    total = sum(map(sum, exact))
    designs = len(exact) * len(names)
    skipped = sum(h["skipped"] for h in history)
    last = [h["objective"] for h in history if not h["skipped"]][-2:]
    falling = (last[0] - last[1]) / last[0]
    rows = [
        ["wall clock, everything",
         f"{timing['total']:.0f} s, {timing['total'] / 60:.1f} min (`timing_s.total`)"],
        ["first step: compile, three solves from the LQR guess, their gradients",
         f"{timing['first_step_with_compile']:.1f} s (`timing_s.first_step_with_compile`)"],
        ["later steps",
         f"{timing['per_step_after_first']:.1f} s each on average (`timing_s.per_step_after_first`)"],
        ["held-out evaluation (paper's and tuned weights)",
         f"{timing['heldout']:.1f} s (`timing_s.heldout`)"],
        ["designs with an exact gradient (verified optima; `design_status_per_step`)",
         f"{total} of {designs}: " + "; ".join(per_scenario)
         + f"; the other {designs - total} Gauss-Newton"],
        ["steps skipped", f"{skipped} of {len(history)}"],
        ["training objective (`history[].objective`)",
         f"{sig(history[0]['objective'], 6)} (paper's weights) -> {sig(min(last), 6)}, the last step "
         f"{100 * falling:.0f} % lower than the one before"],
    ]
    weights, paper = data["weights"], data["paper_weights"]
    pairs = [("R on the thrusts", "R", (0, 1)), ("R on the thrust angles", "R", (2, 3)),
             ("Q on x_s", "Q", (0,)), ("Q on y_s", "Q", (1,)), ("Q on theta2", "Q", (4,))]
    for label, key, indices in pairs:
        tuned = " / ".join(sig(weights[key][i], 3) for i in indices)
        rows.append([f"{label} (`weights.{key}{list(indices)}`)",
                     f"{tuned} (paper {' / '.join(sig(paper[key][i], 3) for i in indices)})"])
    held = data["heldout_design_status"]
    rows.append(["held-out designs' status (`heldout_design_status`)",
                 "; ".join(f"{who}: " + ", ".join(f"{k} {v}" for k, v in held[who].items()) for who in held)])
    lines = table(["figure (`tuning.json` key)", "measured"], rows)
    lines += ["", source([(TUNING, "the keys named")], data)]
    return "\n".join(lines)


def tuning_reproduction() -> str:
    """docs/tuning.md's ellipse tracking with the tuned weights (`reproduce --weights`) and the paper's."""
    tuned, paper = load(TUNED_REPRODUCTION), load(REPRODUCE_FILES[0])
    rows = []
    for label, data in (("tuned (`reproduce_tuned/results.json`)", tuned),
                        ("paper's (`reproduce/results.json`)", paper)):
        t = data["tracking"]
        rows.append([label, *(f"{t[c]['ilqr']['e_ss_m']:.3f} m ({t[c]['solver']['status']}, "
                              f"{t[c]['solver']['iterations']} iterations)"
                              for c in ("condition1", "condition2")),
                     f"{data['hover']['solver']['iterations']} ({data['hover']['solver']['status']})"])
    lines = table(["weights", "iLQR e_ss (Eq. 44, t >= 10 s), condition 1", "condition 2",
                   "hover design's iterations"], rows)
    lines += ["", source([(TUNED_REPRODUCTION, "`tracking.condition*.ilqr.e_ss_m`, `.solver`, "
                           "`hover.solver`")], tuned),
              f"The paper's weights: the committed reproduction, run {run_of(paper)}. The paper printed "
              "0.02 / 0.14 m (its text on Fig. 19)."]
    return "\n".join(lines)


def tuning_smooth() -> str:
    """docs/tuning.md's small tuning with box-limited and smooth designs, side by side."""
    paths = {("3 s", "box limits"): TUNING_BOX_3S, ("3 s", "smooth (10, 30)"): TUNING_SMOOTH_3S,
             ("10 s", "box limits"): TUNING_BOX_10S, ("10 s", "smooth (10, 30)"): TUNING_SMOOTH_10S}
    runs = {key: load(path) for key, path in paths.items()}
    rows = []
    for (_, label), data in runs.items():
        steps = [h for h in data["history"] if not h["skipped"]]
        statuses = [s for step in data["design_status_per_step"] for attempt in step for s in attempt]
        exact = sum(s.startswith("converged") for s in statuses)
        total = data["heldout"]["total"]
        cases = [v for k, v in data["heldout"].items() if k != "total"]
        best = min(h["objective"] for h in steps)
        rows.append([f"{data['settings']['duration']:g} s", label,
                     f"{sig(steps[0]['objective'], 6)} -> {sig(best, 6)}",
                     f"{exact} of {len(statuses)}",
                     f"{sig(total['paper'], 6)} -> {sig(total['tuned'], 6)} "
                     f"({100 * (total['tuned'] / total['paper'] - 1):+.0f} %), lower on "
                     f"{sum(v['tuned'] < v['paper'] for v in cases)} of {len(cases)}",
                     f"{data['timing_s']['per_step_after_first']:.1f} s",
                     f"{data['timing_s']['total']:.0f} s"])
    lines = table(["hover (`settings.duration`)", "designs", "training objective (`history[].objective`)",
                   "exact gradients (`design_status_per_step`)",
                   "held-out total, paper's -> tuned (`heldout`)",
                   "a step after the first (`timing_s.per_step_after_first`)",
                   "wall clock (`timing_s.total`)"],
                  rows)
    lines += [""] + [source([(paths[key], "the keys named")], data) for key, data in runs.items()]
    return "\n".join(lines)


def tuning_gauss_newton() -> str:
    """docs/tuning.md's Gauss-Newton direction beside the exact gradient, per scenario, and its run."""
    data = load(GAUSS_NEWTON)
    rows = []
    for name, case in data["scenarios"].items():
        differences = ", ".join(f"{sig(v, 5)} (h = {h})" for h, v in sorted(case["differences"].items(),
                                                                           key=lambda item: float(item[0])))
        if case["exact"]:
            rows.append([f"{name} (verified optimum, KKT residual {case['kkt_residual']:.1e})",
                         f"{sig(case['slope'], 5)} along its own direction",
                         f"cosine {case['gauss_newton_cosine']:.3f} with the exact, "
                         f"{case['gauss_newton_length_ratio']:.2f} of its length", differences])
        else:
            rows.append([f"{name} ({case['status']}, KKT residual {case['kkt_residual']:.1f})",
                         "none (NaN: not a stationary point)",
                         f"{sig(case['slope'], 5)} along its own direction",
                         differences + ", re-solved from the same start"])
    lines = table(["", "exact (KKT)", "Gauss-Newton", "central difference of the objective along -g/\\|g\\|"],
                  rows)
    lines += ["", source([(GAUSS_NEWTON, "`scenarios.<name>.slope`, `.differences`, "
                                         "`.gauss_newton_cosine`, `.gauss_newton_length_ratio`, "
                                         "`.kkt_residual`")], data)]
    return "\n".join(lines)


def tuning_mpc_gradient() -> str:
    """docs/tuning.md's closed-loop gradient of the receding horizon against central differences, and its
    norm and cost at each flight length measured."""
    data = load(TUNING_MPC_GRADIENT)
    files = [(TUNING_MPC_GRADIENT, data)]
    if (ROOT / TUNING_MPC_GRADIENT_10S).exists():
        files.append((TUNING_MPC_GRADIENT_10S, load(TUNING_MPC_GRADIENT_10S)))
    steps = list(next(iter(data["entries"].values()))["central_differences"])
    s = data["settings"]
    lines = [f"Hover on a {s['plant_payload_kg']:g} kg plant at Ts = {s['ts']} s, the paper's weights, "
             f"horizon {s['mpc']['horizon']}, a re-plan every {s['mpc']['replan_interval']} samples, "
             f"{s['mpc']['iterations']} iteration each.", ""]
    for relative, run in files:
        rows = [[f"`{name}`", sig(entry["gradient"], 4)]
                + [sig(entry["central_differences"][h], 4) for h in steps]
                for name, entry in run["entries"].items()]
        lines += [f"{run['settings']['duration_s']:g} s flight (`{Path(relative).name}`):", ""]
        lines += table(["entry", "gradient"] + [f"central difference, step {h}" for h in steps], rows) + [""]
    rows = [[f"{run['settings']['duration_s']:g} s", sig(run["objective"], 6),
             f"{100 * run['thrust_angle_samples_at_a_limit']:.0f} %",
             sig(run.get("gradient_norm")), seconds(run["value"]), f"{run['value']['compile_s']:.0f} s",
             seconds(run["value_and_grad"]), f"{run['value_and_grad']['compile_s']:.0f} s"]
            for _, run in files]
    lines += table(["flight", "objective", "thrust angles at a limit, samples",
                    "gradient norm (log Q, log R)", "value", "its compile", "value and gradient",
                    "its compile"], rows)
    keys = "`entries`, `gradient_norm`, `value`, `value_and_grad`, `thrust_angle_samples_at_a_limit`"
    lines += [line for relative, run in files for line in ("", source([(relative, keys)], run))]
    return "\n".join(lines)


def performance_spread() -> str:
    """docs/performance.md's one N = 5000 iteration in three files, each against its own run's limit."""
    iteration, limits, parts = load(ITERATION), load(LIMITS), load(PARTS)
    own = _iteration_records(iteration)[("float64", "rk4", 5000)]["iteration"]

    def limited(data):
        record = next(i for i in data["limits"]["iterations"] if i["horizon"] == 5000)
        return record["iteration"], record["multiples"]["one_core"]["time_over_arithmetic_limit"]

    (lim, lim_x), (part, part_x) = limited(limits), limited(parts)
    compiles = [r["iteration"]["compile_s"] for r in iteration["iteration"]]
    return (f"The same N = 5000 iteration took {ms(own)} ms (`iteration.json`), {ms(lim)} ms "
            f"(`limits.json`, {lim_x:.1f}x its run's one-core arithmetic limit) and {ms(part)} ms "
            f"(`limits_parts/limits.json`, {part_x:.1f}x its run's); one iteration compiles in "
            f"{min(compiles):.1f}-{max(compiles):.1f} s "
            "(`iteration.json`, `iteration[].iteration.compile_s`).")


# --- the receding horizon --------------------------------------------------------------------------

MPC_TARGETS = {  # target name -> (plant, the measure's words, its bound)
    "payload_240": ("240 kg, hover", "terminal position error, m", "<= 0.05"),
    "payload_380": ("380 kg, hover", "terminal position error, m", "<= 0.05"),
    "wind_constant10": ("10 m/s wind", "x_s error, last 10 s, % of 10 m", "within 5"),
    "wind_step": ("step wind", "x_s error, last 10 s, % of 10 m", "within 5"),
    "tracking1_380": ("380 kg, tracking 1", "e_ss (Eq. 44, t >= 10 s), m", "<= 0.05"),
    "tracking2_380": ("380 kg, tracking 2", "e_ss (Eq. 44, t >= 10 s), m", "<= 0.05"),
}


INTEGRATORS = {"rk4": "RK4", "euler": "Euler"}
MPC_COMPARED = {  # compared key -> (what differs from the default, the target it is compared with)
    "terminal_stage_payload_380": ("terminal cost F = Q (`terminal=\"stage\"`)", "payload_380"),
    "terminal_hold_tracking1_380": ("terminal target the command at the horizon's end (`\"lqr-hold\"`)",
                                    "tracking1_380"),
    "iterations_1_tracking1_380": ("one iteration per re-plan", "tracking1_380"),
    "iterations_1_tracking2_380": ("one iteration per re-plan", "tracking2_380"),
    "prediction_rk4_payload_380": ("plans predicting with RK4 steps", "payload_380"),
    "prediction_rk4_tracking1_380": ("plans predicting with RK4 steps", "tracking1_380"),
    "prediction_rk4_tracking2_380": ("plans predicting with RK4 steps", "tracking2_380"),
    "estimator_integral_payload_380": ("integral action on the load position, no estimate", "payload_380"),
    "estimator_integral_wind_constant10": ("integral action on the load position, no estimate",
                                           "wind_constant10"),
    "estimator_off_payload_380": ("no estimate, no integral action", "payload_380"),
    "estimator_off_wind_constant10": ("no estimate, no integral action", "wind_constant10"),
}


def mpc_compared() -> str:
    """docs/mpc.md's alternatives: each compared flight beside the default's flight of the same target."""
    data = load(MPC)["mpc"]
    compared, targets = data.get("compared", {}), data["targets"]
    rows = []
    for key, (what, target) in MPC_COMPARED.items():
        if key in compared and target in targets:
            flown = compared[key]
            rows.append([f"`{key}`", what, MPC_TARGETS[target][1], sig(flown["mpc"]),
                         sig(targets[target]["mpc"]),
                         ratio(flown["timing"]["real_time_factor"]),
                         ratio(targets[target]["timing"]["real_time_factor"])])
    lines = table(["compared (key under `compared`)", "what differs", "measure", "it", "default",
                   "its real time", "default's real time"], rows)
    rk4 = compared.get("latency_prediction_rk4")
    if rk4:
        lines += ["", f"One re-plan with RK4 plans (`compared.latency_prediction_rk4`): median "
                  f"{sig(rk4['median_ms'])} ms, 99th percentile {sig(rk4['p99_ms'])} ms, against "
                  f"{sig(data['latency']['median_ms'])} ms and {sig(data['latency']['p99_ms'])} ms with "
                  "Euler plans (`latency`), the same flight."]
    lines += ["", f"Source: `{MPC}` (`mpc.compared`, `mpc.targets`), the run above."]
    return "\n".join(lines)


def mpc_montecarlo() -> str:
    """docs/mpc.md's Monte Carlo: the receding horizon on the sampled plants of the paper's 700 runs."""
    data = load(UNCERTAIN_MPC)
    u = data["uncertain"]
    flown, baseline, s = u["controllers"], u["baseline"], u["settings"]
    t = flown["timing_s"]
    rules = ", ".join(f"{name} {count}" for name, count in flown["rules"].items())
    return "\n".join([
        f"{flown['runs']} runs ({len(s['masses'])} payloads x {s['runs_per_mass']}) of {s['duration']:g} s "
        "on "
        f"`{s['uncertainty']}` plants, the receding horizon alone, {flown['chunk_size']} runs per chunk on "
        f"{data['provenance']['jax']['device_count']} CPU devices: simulate {t['simulate']:.0f} s, compile "
        f"{t['compile']:.0f} s, {t['total']:.0f} s in all (target: at most 600 s); "
        f"{flown['replan_fallbacks']} re-plan fallbacks; verdict rules: {rules}. The exact-model iLQR sweep "
        f"of the same runs in the same run: simulate {baseline['timing_s']['simulate']:.1f} s.",
        "",
        f"Source: `{UNCERTAIN_MPC}` (`uncertain.controllers`: `timing_s`, `replan_fallbacks`, `rules`; "
        f"`uncertain.baseline`). Run: {run_of(data)}.",
        "", mpc_fallbacks()])


def mpc_fallbacks() -> str:
    """Which runs of the same sweep, run by the CLI with its files kept, re-planned in vain: their plants."""
    report = load(f"{MPC_SWEEP}/montecarlo.json")
    params = report["settings"]["params"]
    with (ROOT / MPC_SWEEP / "montecarlo_runs.csv").open() as handle:
        runs = list(csv.DictReader(handle))

    def above_hover_limit(run) -> bool:  # the plant's hover thrust (m_i + m3 / 2) g above P_max
        half = float(run["plant_m3"]) / 2
        return max(float(run["plant_m1"]), float(run["plant_m2"])) + half > params["thrust_max"] / params["g"]

    above = [run for run in runs if above_hover_limit(run)]
    fell_back = [run for run in runs if int(run["replan_fallbacks"])]
    rules = ", ".join(f"{rule} {sum(r['verdict_rule'] == rule for r in above)}"
                      for rule in sorted({r["verdict_rule"] for r in above}))
    where = "; ".join(f"{r['payload_mass_kg']} kg run {r['run']}: plant m3 {float(r['plant_m3']):.1f} kg, "
                      f"m1 {float(r['plant_m1']):.1f} kg, "
                      f"{'above' if above_hover_limit(r) else 'within'} the hover limit" for r in fell_back)
    feasible = sum(int(r["replan_fallbacks"]) for r in runs if not above_hover_limit(r))
    return (f"The same {len(runs)} runs flown by `duhsls montecarlo` with its files kept "
            f"(`{MPC_SWEEP}/`, `montecarlo_runs.csv`: `replan_fallbacks`, `plant_*`, `verdict_rule`): "
            f"{len(fell_back)} runs fell back ({where or 'none'}). {len(above)} of the drawn plants need a "
            f"hover thrust (m_i + m3 / 2) g above P_max = {params['thrust_max']:g} N ({rules}): no "
            f"controller can hold them. On the {len(runs) - len(above)} plants within the limit: {feasible} "
            f"fallbacks. Run: {run_of(report)}.")


def mpc_targets() -> str:
    """docs/mpc.md's targets: each flight's measure, MPC beside the offline law, its settings and speed."""
    data = load(MPC)["mpc"]
    rows = []
    for name, (plant, measure, bound) in MPC_TARGETS.items():
        target = data["targets"].get(name)
        if target is None:
            continue
        flight = target["mpc_flight"]
        iterations = target.get("iterations", data["settings"]["iterations"])
        rows.append([f"{plant} (`{name}`)", measure, sig(target["mpc"]), sig(target["offline"]), bound,
                     str(iterations), f"{flight['replans']} / {flight['fallbacks']}",
                     ratio(target["timing"]["real_time_factor"])])
    s = data["settings"]
    lines = [f"Horizon {s['horizon']} samples ({s['horizon'] * s['ts']:g} s), a re-plan every "
             f"{s['replan_interval']} samples, Ts = {s['ts']} s, {INTEGRATORS[s['integrator']]} plants, "
             "plans "
             f"predicting with {INTEGRATORS[s.get('prediction_integrator', s['integrator'])]} steps, "
             f"{s['dtype']}, "
             f"{s['duration_s']:g} s flights against the {s['design_model']} design model, "
             f"{s['cores']} core.", ""]
    lines += table(["plant (key under `targets`)", "measure", "MPC", "offline law", "target",
                    "iterations per re-plan (cap)", "re-plans / fallbacks", "real time"], rows)
    latency = data.get("latency")
    if latency:
        lines += ["", f"One re-plan (`latency`, {latency['replans']} re-plans of a {latency['flight_s']:g} s "
                  f"hover on the 380 kg plant, one iteration each): median {sig(latency['median_ms'])} ms, "
                  f"99th percentile {sig(latency['p99_ms'])} ms, from {sig(latency['min_ms'])} to "
                  f"{sig(latency['max_ms'])} ms; a sample between re-plans "
                  f"{sig(latency['between_replans_median_ms'])} ms (median)."]
    lines += ["", f"Source: `{MPC}` (`mpc.targets.<name>.mpc`, `.offline`, `.mpc_flight`, `.timing`, "
              f"`mpc.latency`). Run: {run_of(load(MPC))}."]
    return "\n".join(lines)


def solver_contexts(path: str, key: str = "contexts") -> str:
    """docs/solver.md's calling contexts: per problem the spread of J and of the active set over the contexts
    (against the eager design) and over the perturbations (against the traced design); `key`
    "contexts_smooth" for the smooth design's."""
    data = load(path)
    settings = data["settings"]
    design_name = f"smooth b = {settings['sharpness'][0]}, " if key == "contexts_smooth" else ""
    rows = []
    for name, record in data[key].items():
        contexts = {c: v for c, v in record.items() if c != "perturbations"}
        moved = record["perturbations"]
        tiny = [v for k, v in moved.items() if k.endswith(("1ulp", "1e-12"))]
        statuses = sorted({v["status"] for v in [*contexts.values(), *moved.values()]})
        clamped = [v["clamped"] for v in [*contexts.values(), *moved.values()]]
        rows.append([
            name,
            "; ".join(f"{c}: {v['J_relative_difference']:.1e} ({v['clamped_set_difference']})"
                      for c, v in contexts.items() if c != "eager"),
            f"{contexts['eager']['clamped']} ({min(clamped)} to {max(clamped)})",
            f"{max(abs(v['J_relative_difference']) for v in moved.values()):.1e} "
            f"({max(v['clamped_set_difference'] for v in moved.values())})",
            f"{max(abs(v['J_relative_difference']) for v in tiny):.1e} "
            f"({max(v['clamped_set_difference'] for v in tiny)})",
            ", ".join(statuses)])
    lines = table([f"problem ({design_name}{settings['duration_s']:g} s, N = {settings['steps']})",
                   "(J - J_eager) / J per context (controls whose clamping differs)",
                   "controls at a limit, eager (all runs)",
                   f"largest \\|dJ\\| / J, {len(moved)} perturbations (clamping differs)",
                   "of them 1 ulp and 1e-12", "statuses"], rows)
    lines += ["", source([(path, f"`{key}.<problem>.<context>.J_relative_difference`, "
                           f"`.clamped_set_difference`, `{key}.<problem>.perturbations`")], data)]
    return "\n".join(lines)


def readme_optimum() -> str:
    """README's which-optimum sentence: the largest move of J under a 1 ulp or 1e-12 input change, hover
    and tracking (3 s), and the hover with the thrust angles weighted 1e8 times more."""
    data, chattering = load(OPTIMUM), load(OPTIMUM_CHATTERING)["chattering"]

    def tiny(name):
        moved = data["contexts"][name]["perturbations"]
        return max(abs(v["J_relative_difference"]) for k, v in moved.items() if k.endswith(("1ulp", "1e-12")))

    return (f"Which optimum (docs/solver.md): bit-reproducible per program and input; with the paper's "
            f"weights the hover's thrust angles flip +-25 deg per step, so a 1e-12 input change can "
            f"move J by {tiny('hover'):.1e} to another optimum (tracking 1 / 2: {tiny('tracking1'):.1e} / "
            f"{tiny('tracking2'):.1e}; angles weighted 1e8 x: "
            f"{chattering['thrust-angle R x 1e8']['largest_J_relative_difference']:.1e}; 3 s).")


def solver_chattering() -> str:
    """docs/solver.md's hover minima: thrust angles at a limit, their sign switches, the perturbations'
    spread, with R as the paper's and scaled."""
    data = load(OPTIMUM_CHATTERING)
    rows = [[label, " / ".join(f"{v:g}" for v in record["R_scale"]),
             f"{record['J']:.7g} ({record['status']})",
             " / ".join(str(n) for n in record["thrust_angles_at_a_limit"]),
             " / ".join(str(n) for n in record["sign_switches_at_the_limit"]),
             " / ".join("-" if f is None else f"{f:.0f}"
                        for f in record["vertical_force_shed_at_the_limit_N"]),
             f"{record['largest_J_relative_difference']:.1e}"]
            for label, record in data["chattering"].items()]
    steps = data["settings"]["steps"]
    lines = table([f"hover ({data['settings']['duration_s']:g} s, N = {steps})", "R scaled by (T1 / T2 / "
                   "thrust angles)", "J", "thrust angles at a limit (1 / 2)",
                   "of them switching sign from the step before (1 / 2)",
                   "vertical force they give up there, mean, N (1 / 2)",
                   "largest \\|dJ\\| / J, 1 ulp and 1e-12 perturbations"], rows)
    lines += ["", source([(OPTIMUM_CHATTERING, "`chattering.<variant>`")], data)]
    return "\n".join(lines)


def solver_smooth() -> str:
    """docs/solver.md's smooth design: per problem its perturbations, statuses and distance to the box
    design; the closed-loop objective's central differences against its gradient, smooth and box."""
    data = load(OPTIMUM_SMOOTH)
    rows = []
    for name, record in data["smooth"].items():
        moved = record["perturbations"].values()
        tiny = [v for k, v in record["perturbations"].items() if k.endswith(("1ulp", "1e-12"))]
        statuses = [f"{n} {status}" for status, n in
                    sorted(collections.Counter(v["status"] for v in moved).items())]
        residuals = [v["kkt_residual"] for v in moved]
        against = "; ".join(f"b {b}: {v['J_relative_difference']:.1e} ({v['status']})"
                            for b, v in record["against_box_design"].items())
        rows.append([name, f"{record['sharpness']:g}" if isinstance(record["sharpness"], float)
                     else record["sharpness"],
                     f"{max(abs(v['J_relative_difference']) for v in moved):.1e}",
                     f"{max(abs(v['J_relative_difference']) for v in tiny):.1e}",
                     f"{', '.join(statuses)}; {min(residuals):.0e} to {max(residuals):.0e}", against])
    lines = table(["problem (3 s)", "b", "largest \\|dJ\\| / J, 12 perturbations",
                   "of them 1 ulp and 1e-12", "their status; KKT residual", "J against the box design"], rows)
    runs = {label: data[key][label] for label, key in (("smooth", "finite_differences"),
                                                         ("box", "finite_differences_box")) if key in data}
    if runs:
        steps = [r["step"] for r in next(iter(runs.values()))["steps"]]
        header = ["step (log-weight units)"]
        for label, fd in runs.items():
            name = f"{label}" + (f" (b = {fd['sharpness']})" if fd["sharpness"] else "")
            header += [f"{name}, from the LQR guess", f"{name}, warm-started",
                       f"{name}, warm-started, extrapolated from h / 10 and h"]
        rows = [[f"{h:g}"] + [cell for fd in runs.values() for cell in
                              (_relative(fd["steps"][i]["relative_difference"]),
                               _relative(fd["steps"][i].get("relative_difference_warm")),
                               _extrapolated_error(fd, i))]
                for i, h in enumerate(steps)]
        lines += ["", "The central differences D of the closed-loop objective (the hover, "
                  "one 330 kg plant) along a random unit direction of the log-weights (gradient: "
                  + ", ".join(f"{label} {fd['gradient_along_direction']:.7g} ({fd.get('status', '-')})"
                              for label, fd in runs.items())
                  + "), |D - gradient| / |gradient| per step (`finite_differences*.steps[]`); the "
                  "extrapolated difference (100 D(h / 10) - D(h)) / 99 of the warm-started ones cancels "
                  "the central difference's h^2 term:", ""]
        lines += table(header, rows)
    lines += ["", source([(OPTIMUM_SMOOTH, "`smooth.<problem>.perturbations`, `.against_box_design`, "
                           "`finite_differences*`")], data)]
    return "\n".join(lines)


def _extrapolated_error(fd: dict, i: int) -> str:
    """|R - gradient| / |gradient| of the Richardson extrapolation R of the warm-started central differences
    at steps i - 1 and i (h / 10 and h), '-' for the first step."""
    rows = fd["steps"]
    if i == 0 or "central_difference_warm" not in rows[i]:
        return "-"
    ratio = (rows[i]["step"] / rows[i - 1]["step"]) ** 2
    smaller, larger = rows[i - 1]["central_difference_warm"], rows[i]["central_difference_warm"]
    extrapolated = (ratio * smaller - larger) / (ratio - 1)
    slope = fd["gradient_along_direction"]
    return _relative(abs(extrapolated - slope) / abs(slope))


def _relative(value) -> str:
    return "NaN" if value is None else f"{value:.1e}"


# --- the documents ---------------------------------------------------------------------------------


class Block(NamedTuple):
    document: str  # relative to the repository root
    name: str
    render: Callable[[], str]


BLOCKS = (
    Block("README.md", "reproduction", readme_reproduction),
    Block("README.md", "gradients", readme_gradients),
    Block("README.md", "speed", readme_speed),
    Block("README.md", "optimum", readme_optimum),
    Block("docs/performance.md", "iteration", performance_iteration),
    Block("docs/performance.md", "baselines", performance_baselines),
    Block("docs/performance.md", "limits", performance_limits),
    Block("docs/performance.md", "monte-carlo", performance_monte_carlo),
    Block("docs/performance.md", "peers", performance_peers),
    Block("docs/performance.md", "peer-minima", performance_peer_minima),
    Block("docs/performance.md", "peer-gradients", performance_peer_gradients),
    Block("docs/performance.md", "parts", performance_parts),
    Block("docs/performance.md", "spread", performance_spread),
    Block("docs/montecarlo.md", "sweeps", montecarlo_sweeps),
    Block("docs/montecarlo.md", "experiments", montecarlo_experiments),
    Block("docs/montecarlo.md", "redesign", montecarlo_redesign),
    Block("docs/montecarlo.md", "per-mass", montecarlo_per_mass),
    Block("docs/reproduce.md", "results", reproduce_results),
    Block("docs/reproduce.md", "timing", reproduce_timing),
    Block("docs/tuning.md", "gauss-newton", tuning_gauss_newton),
    Block("docs/tuning.md", "gradient-hover", lambda: tuning_gradient("benchmarks/results/gradient.json")),
    Block("docs/tuning.md", "gradient-tracking",
          lambda: tuning_gradient("benchmarks/results/gradient_tracking_tuned.json")),
    Block("docs/tuning.md", "default-run", tuning_default_run),
    Block("docs/tuning.md", "heldout", tuning_heldout),
    Block("docs/solver.md", "contexts", lambda: solver_contexts(OPTIMUM)),
    Block("docs/solver.md", "contexts-paper", lambda: solver_contexts(OPTIMUM_PAPER)),
    Block("docs/solver.md", "chattering", solver_chattering),
    Block("docs/solver.md", "contexts-smooth",
          lambda: solver_contexts(OPTIMUM_CONTEXTS_SMOOTH, "contexts_smooth")),
    Block("docs/solver.md", "smooth", solver_smooth),
    Block("docs/tuning.md", "tuned-reproduction", tuning_reproduction),
    Block("docs/tuning.md", "smooth", tuning_smooth),
    Block("docs/tuning.md", "heldout-mpc", lambda: tuning_heldout(TUNING_MPC)),
    Block("docs/tuning.md", "mpc-gradient", tuning_mpc_gradient),
    Block("docs/mpc.md", "targets", mpc_targets),
    Block("docs/mpc.md", "compared", mpc_compared),
    Block("docs/mpc.md", "montecarlo", mpc_montecarlo),
)


MARKER = re.compile(r"<!-- generated:([\w-]+) -->")


def _pattern(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- generated:{re.escape(name)} -->\n)(.*?)(<!-- end:{re.escape(name)} -->)", re.S)


def committed(text: str, name: str) -> str:
    """The text between a block's markers (ValueError if the markers are missing or doubled)."""
    found = _pattern(name).findall(text)
    if len(found) != 1:
        raise ValueError(f"markers of {name!r}: found {len(found)} pairs, want 1")
    return found[0][1]


def replace(text: str, name: str, body: str) -> str:
    committed(text, name)
    return _pattern(name).sub(lambda m: m.group(1) + body.rstrip("\n") + "\n" + m.group(3), text)


def generate(block: Block) -> str | None:
    """The block's text, or None (with the reason printed) where its files are absent."""
    try:
        return block.render().rstrip("\n") + "\n"
    except Missing as why:
        print(f"{block.document} {block.name}: skipped ({why}; left as committed)", file=sys.stderr)
        return None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.docs_tables", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 if a table differs")
    args = parser.parse_args(argv)
    texts = {b.document: (ROOT / b.document).read_text() for b in BLOCKS}
    stale = []
    for block in BLOCKS:
        body = generate(block)
        if body is None:
            continue
        if committed(texts[block.document], block.name) != body:
            stale.append(f"{block.document} {block.name}")
            texts[block.document] = replace(texts[block.document], block.name, body)
    if args.check:
        for line in stale:
            print(f"differs from what the files give: {line}", file=sys.stderr)
        return 1 if stale else 0
    for document, text in texts.items():
        if (ROOT / document).read_text() != text:
            (ROOT / document).write_text(text)
            print(f"wrote {document}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
