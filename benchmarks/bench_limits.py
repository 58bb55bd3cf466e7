"""The machine's limits, measured in the run, and one iLQR iteration against them (section "limits").

- Arithmetic: a large float64 matrix product (`jnp.dot`, n x n, 2 n^3 FLOP),
  jitted, in a fresh subprocess pinned to one core (`os.sched_setaffinity`
  before the process starts, so XLA's threads share that core) and in one
  with every core of this process's affinity. What a dense product attains
  is a lower bound on the peak FMA rate; the nominal peak from
  /proc/cpuinfo (clock x FLOP per cycle for the vector width, two FMA pipes
  assumed) is recorded beside it.
- Memory: a large in-place scale of a float64 array (`x * -1.0`, the input
  donated, so the output reuses its pages): 16 bytes moved per element, in
  the same two subprocesses.
- XLA's cost analysis of one iteration (`jax.jit(...).lower(...).compile()
  .cost_analysis()`: flops, bytes accessed) at each horizon. XLA counts a
  while loop's body once whatever its trip count, and every scan over time
  steps is a while loop, so that figure is the cost of one time step of
  each loop plus what lies outside them. `loop_aware_cost` corrects it:
  the compiled module's text is cut into its computations, each loop body
  analysed as a module of its own and multiplied by the loop's known trip
  count (XLA's `known_trip_count`); loops whose count is data-dependent
  (the line search, the regularisation) are counted once, and the line
  search is then scaled by the trials that iteration made.
- The same for the iteration's parts (`parts`: the linearisation, the
  backward pass, one feedback rollout with its cost, as `bench_ilqr`
  times them), so that the multiples say which part the remaining factor
  is made of.
- One iteration's time (median of repeats, this run) as a multiple of the
  time its FLOP would take at each measured rate and of the time its bytes
  accessed would take at the measured bandwidth. XLA's bytes accessed
  counts every operand and result of every operation, most of them in
  cache, so the memory multiple is a bound, not a measurement of traffic.

The probes run as `python -m benchmarks.bench_limits --probe --cores 1`
(one JSON line). The section is `python -m benchmarks --sections limits`.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from duhsls_jax.control import ilqr

from .common import time_calls, time_jitted

ROOT = Path(__file__).resolve().parents[1]
TS = 0.01  # s


# -- the probes ----------------------------------------------------------------------------------


def probe(matmul_n: int, copy_mb: float, repeats: int) -> dict[str, Any]:
    """Peak-FMA (matmul) and bandwidth (in-place scale) probes in this process, float64."""
    dtype = jnp.float64
    key_a, key_b = jax.random.split(jax.random.key(0))
    a = jax.random.normal(key_a, (matmul_n, matmul_n), dtype)
    b = jax.random.normal(key_b, (matmul_n, matmul_n), dtype)
    matmul, _ = time_jitted(lambda a, b: jnp.dot(a, b, precision="highest"), (a, b), repeats)
    flop = 2.0 * matmul_n**3
    elements = int(copy_mb * 2**20 / 8)
    scale = jax.jit(lambda x: x * -1.0, donate_argnums=0)
    start = time.perf_counter()
    scale = scale.lower(jax.ShapeDtypeStruct((elements,), dtype)).compile()
    copy_compile_s = time.perf_counter() - start
    state = {"x": jnp.ones(elements, dtype)}

    def call():
        state["x"] = jax.block_until_ready(scale(state["x"]))

    copy = time_calls(call, repeats, warmup=2)
    copy["compile_s"] = copy_compile_s
    moved = 16.0 * elements  # read and write 8 bytes per element
    return {
        "cores": len(os.sched_getaffinity(0)),
        "dtype": "float64",
        "matmul": {"n": matmul_n, "flop": flop, **matmul, "flop_per_s": flop / matmul["median_s"],
                   "best_flop_per_s": flop / matmul["min_s"]},
        "copy": {"elements": elements, "bytes_moved": moved, **copy, "bytes_per_s": moved / copy["median_s"],
                 "best_bytes_per_s": moved / copy["min_s"]},
    }


def probe_in_subprocess(cores: int | None, matmul_n: int, copy_mb: float, repeats: int,
                        timeout: float = 900) -> dict[str, Any]:
    """`probe` in a fresh process pinned to the first `cores` CPUs of this one's affinity (None: all)."""
    allowed = sorted(os.sched_getaffinity(0))
    cpus = set(allowed if cores is None else allowed[:cores])
    arguments = ["--probe", "--matmul-n", str(matmul_n), "--copy-mb", str(copy_mb), "--repeats", str(repeats)]
    # The affinity is set first thing in the new interpreter, before JAX is imported (a preexec_fn
    # would fork this multithreaded process).
    bootstrap = (f"import os, runpy, sys; os.sched_setaffinity(0, {sorted(cpus)!r}); "
                 f"sys.argv = ['bench_limits'] + {arguments!r}; "
                 "runpy.run_module('benchmarks.bench_limits', run_name='__main__')")
    done = subprocess.run([sys.executable, "-c", bootstrap], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(f"limits probe on {sorted(cpus)} failed: {done.stderr[-3000:]}")
    record = json.loads(done.stdout.strip().splitlines()[-1])
    record["cpus"] = sorted(cpus)
    return record


def nominal_peak() -> dict[str, Any]:
    """Clock x FLOP per cycle per core from /proc/cpuinfo: an upper bound that assumes two FMA pipes."""
    flags, mhz = set(), None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags") and not flags:
                    flags = set(line.split(":", 1)[1].split())
                elif line.startswith("cpu MHz") and mhz is None:
                    mhz = float(line.split(":", 1)[1])
    except OSError:
        pass
    width = 8 if "avx512f" in flags else 4 if "avx2" in flags else 2  # float64 lanes
    per_cycle = width * 2 * (2 if "fma" in flags or "avx512f" in flags else 1)  # 2 pipes, FMA = 2 FLOP
    per_core = None if mhz is None else mhz * 1e6 * per_cycle
    return {"cpu_mhz": mhz, "float64_flop_per_cycle_assumed": per_cycle, "flop_per_s_per_core": per_core,
            "isa": "avx512f" if "avx512f" in flags else "avx2+fma" if {"avx2", "fma"} <= flags else "other",
            "note": "reported clock (not the boost clock), two FMA pipes of the widest vector assumed"}


# -- XLA's cost analysis, loop trip counts included ----------------------------------------------

_HEAD = re.compile(r"^(ENTRY )?%?([\w.\-]+) \(")
_WHILE = re.compile(r"=.*?\bwhile\(.*?condition=%?([\w.\-]+), body=%?([\w.\-]+)")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"')
_CALLED = re.compile(r"(?:branch_computations=\{([^}]*)\}|true_computation=%?([\w.\-]+), "
                     r"false_computation=%?([\w.\-]+)|\bcall\(.*?to_apply=%?([\w.\-]+))")


def _computations(text: str) -> tuple[dict[str, str], str]:
    """The computations of an HLO module's text, by name (ENTRY mark removed), and the entry's name."""
    blocks, entry, current, name = {}, None, None, None
    for line in text.splitlines():
        head = _HEAD.match(line)
        if current is None and head:
            name, current = head.group(2), [line[len("ENTRY "):] if head.group(1) else line]
            entry = name if head.group(1) else entry
        elif current is not None:
            current.append(line)
            if line == "}":
                blocks[name] = "\n".join(current)
                current = None
    return blocks, entry


def loop_aware_cost(compiled) -> dict[str, Any]:
    """XLA's flops and bytes accessed of a compiled function with every loop body times its trip count.

    Returns {"flops", "bytes_accessed"} (corrected), "xla_flops" and
    "xla_bytes_accessed" (`cost_analysis()` as XLA gives it), "loops" (each
    while: trip count or None, the body's corrected cost) and
    "unknown_trip_loops" (counted once).
    """
    from jax._src.lib import xla_client
    from jaxlib import _hlo

    options = _hlo.HloPrintOptions()
    options.print_metadata = False
    text = compiled.runtime_executable().hlo_modules()[0].to_string(options)
    blocks, entry = _computations(text)
    client = jax.devices()[0].client

    @functools.cache
    def raw(name):
        body = "\n\n".join(("ENTRY " + b) if n == name else b for n, b in blocks.items()
                           if n != entry or n == name)
        module = _hlo.hlo_module_from_text(f"HloModule cost_{name}\n\n{body}")
        cost = xla_client._xla.hlo_module_cost_analysis(client, module)
        return float(cost.get("flops", 0.0)), float(cost.get("bytes accessed", 0.0))

    def loops(name, seen=()):
        found = []
        for line in blocks[name].splitlines():
            loop = _WHILE.search(line)
            if loop:
                trip = _TRIP.search(line)
                found.append((loop.group(2), int(trip.group(1)) if trip else None,
                              line.split("=", 1)[0].strip()))
            for called in _CALLED.finditer(line):
                for group in called.groups():
                    for callee in (group or "").split(","):
                        callee = callee.strip().lstrip("%")
                        if callee in blocks and callee not in seen:
                            found += loops(callee, seen + (callee,))
        return found

    table = []

    @functools.cache
    def total(name):
        flops, moved = raw(name)
        for body, trip, instruction in loops(name):
            body_flops, body_moved = raw(body)
            inner_flops, inner_moved = total(body)
            table.append({"in": name, "while": instruction, "trip_count": trip,
                          "body_flops": inner_flops, "body_bytes_accessed": inner_moved})
            count = 1 if trip is None else trip
            flops += count * inner_flops - body_flops
            moved += count * inner_moved - body_moved
        return flops, moved

    flops, moved = total(entry)
    xla = compiled.cost_analysis()
    xla = xla[0] if isinstance(xla, (list, tuple)) else xla
    return {"flops": flops, "bytes_accessed": moved, "xla_flops": float(xla.get("flops", 0.0)),
            "xla_bytes_accessed": float(xla.get("bytes accessed", 0.0)), "loops": table,
            "unknown_trip_loops": [r for r in table if r["trip_count"] is None]}


# -- the section ----------------------------------------------------------------------------------


def _iteration_record(n: int, repeats: int, log=print) -> dict[str, Any]:
    """One iteration of the default solver at the LQR guess (hover, float64, RK4): time and cost."""
    from duhsls_jax.studies import scenarios

    config = ilqr.ILQRConfig(ts=TS)
    problem = scenarios.scenario_problem("hover", duration=n * TS, ts=TS, dtype=jnp.float64)
    guess = jax.block_until_ready(ilqr.initial_guess(problem, "lqr", config))
    loop = jax.block_until_ready(ilqr.initial_loop(problem, guess, config))
    fn = lambda p, state: ilqr.iteration(config, p, state)  # noqa: E731
    figures, new_loop = time_jitted(fn, (problem, loop), repeats)
    compiled = jax.jit(fn).lower(problem, loop).compile()
    cost = loop_aware_cost(compiled)
    trials = int(new_loop.rollouts)
    searches = [r for r in cost["unknown_trip_loops"] if r["in"] == _entry_name(compiled)] or \
        cost["unknown_trip_loops"]
    search = max(searches, key=lambda r: r["body_flops"]) if searches else None
    extra = (trials - 1) if search else 0
    flops = cost["flops"] + extra * (search["body_flops"] if search else 0.0)
    moved = cost["bytes_accessed"] + extra * (search["body_bytes_accessed"] if search else 0.0)
    log(f"limits: iteration N={n}: {figures['median_s'] * 1e3:.1f} ms, {flops / 1e6:.1f} MFLOP and "
        f"{moved / 1e6:.1f} MB accessed by XLA's count with trip counts ({trials} line-search trial(s); "
        f"XLA's own figure {cost['xla_flops'] / 1e6:.2f} MFLOP)")
    return {
        "horizon": n, "dtype": "float64", "integrator": "rk4", "scenario": "hover", "ts": TS,
        "config": "ILQRConfig(ts=0.01) (the default: limits enforced), from the LQR guess",
        "iteration": figures, "line_search_trials": trials,
        "parts": _parts_records(config, problem, loop, repeats),
        "flops": flops, "bytes_accessed": moved,
        "flops_per_step": flops / n, "bytes_accessed_per_step": moved / n,
        "xla_cost_analysis": {"flops": cost["xla_flops"], "bytes_accessed": cost["xla_bytes_accessed"],
                              "note": "as XLA gives it: every while-loop body counted once"},
        "loop_aware": {"flops": cost["flops"], "bytes_accessed": cost["bytes_accessed"],
                       "loops": cost["loops"]},
    }


def _parts_records(config, problem, loop, repeats: int) -> dict[str, Any]:
    """The iteration's parts at `loop` (`bench_ilqr._components`): time and loop-aware cost of each."""
    from .bench_ilqr import _components

    jacobians, backward, feedback_rollout, _ = _components(config)

    def record(fn, *args):  # one compile: timed, cost-analysed, and its output for the next part
        compiled = jax.jit(fn).lower(*args).compile()
        out = jax.block_until_ready(compiled(*args))
        figures = time_calls(lambda: jax.block_until_ready(compiled(*args)), repeats, warmup=0)
        cost = loop_aware_cost(compiled)
        return {"time": figures, "flops": cost["flops"], "bytes_accessed": cost["bytes_accessed"]}, out

    records = {}
    records["linearisation"], (A, B) = record(jacobians, problem, loop)
    records["backward_pass"], back = record(backward, problem, loop, A, B)
    records["feedback_rollout"], _ = record(feedback_rollout, problem, loop, back.K, back.k)
    return records


def _entry_name(compiled) -> str | None:
    from jaxlib import _hlo

    options = _hlo.HloPrintOptions()
    options.print_metadata = False
    return _computations(compiled.runtime_executable().hlo_modules()[0].to_string(options))[1]


def bench_limits(horizons, repeats: int, matmul_n: int = 2048, copy_mb: float = 256.0,
                 log=print) -> dict[str, Any]:
    """The probes on one core and on all, one iteration per horizon, and the multiples."""
    probes = {}
    for label, cores in (("one_core", 1), ("all_cores", None)):
        probes[label] = probe_in_subprocess(cores, matmul_n, copy_mb, repeats)
        p = probes[label]
        mm, cp = p["matmul"], p["copy"]
        log(f"limits: {label} ({len(p['cpus'])} CPU): matmul n={matmul_n} {mm['flop_per_s'] / 1e9:.1f} "
            f"GFLOP/s (best {mm['best_flop_per_s'] / 1e9:.1f}), copy {cp['bytes_per_s'] / 1e9:.1f} GB/s "
            f"(best {cp['best_bytes_per_s'] / 1e9:.1f})")
    iterations = []
    for n in horizons:
        record = _iteration_record(n, repeats, log=log)
        t = record["iteration"]["median_s"]
        record["multiples"] = {}
        for label, p in probes.items():
            record["multiples"][label] = {
                "arithmetic_limit_s": record["flops"] / p["matmul"]["best_flop_per_s"],
                "memory_limit_s": record["bytes_accessed"] / p["copy"]["best_bytes_per_s"],
                "time_over_arithmetic_limit": t / (record["flops"] / p["matmul"]["best_flop_per_s"]),
                "time_over_memory_limit": t / (record["bytes_accessed"] / p["copy"]["best_bytes_per_s"]),
            }
        one = probes["one_core"]
        for name, part in record["parts"].items():
            seconds = part["time"]["median_s"]
            arithmetic = part["flops"] / one["matmul"]["best_flop_per_s"]
            memory = part["bytes_accessed"] / one["copy"]["best_bytes_per_s"]
            part["one_core_multiples"] = {"arithmetic_limit_s": arithmetic, "memory_limit_s": memory,
                                          "time_over_arithmetic_limit": seconds / arithmetic,
                                          "time_over_memory_limit": seconds / memory}
            log(f"limits: N={n} {name}: {seconds * 1e3:.1f} ms, {part['flops'] / 1e6:.1f} MFLOP "
                f"({seconds / arithmetic:.1f}x the one-core arithmetic limit), "
                f"{part['bytes_accessed'] / 1e6:.1f} MB ({seconds / memory:.2f}x its memory limit)")
        m1, m2 = record["multiples"]["one_core"], record["multiples"]["all_cores"]
        log(f"limits: iteration N={n} is {m1['time_over_arithmetic_limit']:.0f}x the one-core and "
            f"{m2['time_over_arithmetic_limit']:.0f}x the all-core arithmetic limit, "
            f"{m1['time_over_memory_limit']:.1f}x / {m2['time_over_memory_limit']:.1f}x the memory limit")
        iterations.append(record)
    return {
        "probes": probes, "nominal_peak": nominal_peak(), "iterations": iterations,
        "notes": "limits from the best (min) time of each probe; iteration time is the median. "
                 "flops and bytes_accessed are XLA's cost analysis with loop trip counts "
                 "(module doc); bytes accessed is not DRAM traffic, so the memory multiple is a bound.",
    }


def _probe_main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_limits")
    parser.add_argument("--probe", action="store_true", help="run the probes here, print one JSON line")
    parser.add_argument("--matmul-n", type=int, default=2048)
    parser.add_argument("--copy-mb", type=float, default=256.0)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    if not args.probe:
        parser.error("use --probe (the section itself: python -m benchmarks --sections limits)")
    jax.config.update("jax_enable_x64", True)
    print(json.dumps(probe(args.matmul_n, args.copy_mb, args.repeats), default=float))


if __name__ == "__main__":
    _probe_main()
