"""What every `duhsls` subcommand shares: JAX set-up, exit codes, strict whole-file JSON, progress bars.

The CLI (not the library) turns on float64 and, for the batched commands,
exposes the CPU cores as XLA host devices; both happen before JAX computes
anything. JAX's persistent compilation cache is on (in
~/.cache/duhsls_jax/jax, or $DUHSLS_CACHE_DIR) so a second run does not recompile.
"""

from __future__ import annotations

import argparse
import inspect
import math
import os
import sys
import time
from pathlib import Path

# Exit codes (README, "Errors and exit codes").
OK = 0
FAILED = 1  # a stage of the work failed (its error is in the outputs)
BAD_INPUT = 2  # a flag or an input file was refused (the message names it)
NOT_CONVERGED = 3  # the work finished, but a solve did not converge (its status is in the outputs)
OUTPUT_ERROR = 4  # a file could not be read or written (the message names it)
INTERRUPTED = 130  # Ctrl-C: what was written stays, a rerun resumes


def configure_jax(devices: int | None = None) -> None:
    """float64, `devices` CPU devices, and the persistent compilation cache."""
    import jax

    jax.config.update("jax_enable_x64", True)
    if devices:
        try:
            jax.config.update("jax_num_cpu_devices", int(devices))
        except RuntimeError:  # JAX already started in this process (`main` called from Python)
            say(f"--devices {devices}: JAX already has {jax.device_count()} device(s) here; using those")
    cache = os.environ.get("DUHSLS_CACHE_DIR", str(Path.home() / ".cache" / "duhsls_jax" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


# The one checker of every numeric option: argparse prefixes its message with "argument --flag:", so a
# refusal names the flag, the value given and the rule. nan and inf are refused, so neither reaches an
# integer conversion or a study.
MAX_COUNT = 2**31 - 1  # a count beyond int32 would overflow the arrays it sizes


def _number(text: str, rule: str, test) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number: it must be {rule}") from None
    if not math.isfinite(value) or not test(value):
        raise argparse.ArgumentTypeError(f"{text!r} must be {rule}")
    return value


def finite(text: str) -> float:
    """argparse type: a finite number."""
    return _number(text, "a finite number", lambda v: True)


def positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    return _number(text, "a finite number > 0", lambda v: v > 0)


def non_negative(text: str) -> float:
    """argparse type: a finite number >= 0."""
    return _number(text, "a finite number >= 0", lambda v: v >= 0)


def _whole(text: str, low: int) -> int:
    rule = f"a whole number >= {low} (at most {MAX_COUNT})"
    return int(_number(text, rule, lambda v: low <= v <= MAX_COUNT and v == int(v)))


def count(text: str) -> int:
    """argparse type: a whole number from 1 to `MAX_COUNT`."""
    return _whole(text, 1)


def index(text: str) -> int:
    """argparse type: a whole number from 0 to `MAX_COUNT` (a seed, a process index)."""
    return _whole(text, 0)


def no_repeats(flag: str, values):
    """`values` unchanged; ValueError naming `flag` and the first repeated value if one repeats.

    Runs counted as independent must be distinct: a repeated mass, scenario
    or controller would count the same runs twice.
    """
    seen = set()
    for value in values:
        if value in seen:
            shown = f"{value:g}" if isinstance(value, float) else value
            raise ValueError(f"{flag}: {shown} is given more than once; give each value once")
        seen.add(value)
    return values


def horizon(args, at_least: int = 1) -> int:
    """The steps of --duration / --ts (`validation.horizon_steps`); ValueError naming both flags."""
    from ..validation import horizon_steps

    try:
        return horizon_steps(args.duration, args.ts, at_least)
    except ValueError:
        ratio = args.duration / args.ts
        raise ValueError(f"--duration {args.duration:g} s and --ts {args.ts:g} s must give at least "
                         f"{at_least} whole step(s): --duration / --ts = {ratio:g}") from None


def check_solve_memory(args, dtype="float64") -> int:
    """The horizon's steps, after `validation.check_solve_memory` of one solve of them (named by the flags).

    From the arguments alone: call it before any problem, guess or trace is built.
    """
    from ..validation import check_solve_memory as check

    steps = horizon(args)
    check(steps, dtype, args.memory_limit_gb, what=f"--duration {args.duration:g} s at --ts {args.ts:g} s: ")
    return steps


def default_of(function, parameter: str):
    """The default of `function`'s argument `parameter`: the CLI's defaults are the library's."""
    return inspect.signature(function).parameters[parameter].default


def add_horizon(parser, duration: float, what: str, ts: float | None = None) -> None:
    """--duration (`what`, s) and --ts (sampling time, s; default the scenarios' Ts)."""
    from ..studies.scenarios import DEFAULT_TS

    parser.add_argument("--duration", type=positive, default=duration,
                        help=f"{what}, s (default %(default)s)")
    parser.add_argument("--ts", type=positive, default=DEFAULT_TS if ts is None else ts,
                        help="sampling time, s (default %(default)s)")


def add_plant(parser, integrator: str) -> None:
    """--integrator (one of the library's `INTEGRATORS`) and --payload (default the model's m3)."""
    from ..model.discretisation import INTEGRATORS
    from ..model.params import Params

    parser.add_argument("--integrator", choices=INTEGRATORS, default=integrator,
                        help="discretisation of the model (default %(default)s)")
    parser.add_argument("--payload", type=positive, default=Params().m3,
                        help="load mass m3, kg (default %(default)s)")


def output_folder(path) -> Path:
    """The --out folder, created; OSError with one clear line when it is a file or not writable."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise OSError(f"--out {out}: is a file, not a folder")
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK | os.X_OK):
        raise OSError(f"--out {out}: the folder is not writable")
    return out


def say(message: str) -> None:
    """One line for the user, on stderr."""
    print(message, file=sys.stderr, flush=True)


class ProgressBars:
    """Renders `studies.progress.ProgressEvent`s: one bar per task and unit, with elapsed and remaining time.

    tqdm draws the bars on stderr (a plain line per update when stderr is
    not a terminal); an event whose `total` is 0 is printed as a line.
    """

    def __init__(self):
        self._bars = {}
        self._start = time.perf_counter()

    def __call__(self, event) -> None:
        from tqdm import tqdm

        key = (event.task, event.unit)
        if event.total <= 0:
            tqdm.write(f"{event.task}: {event.message}", file=sys.stderr)
            return
        bar = self._bars.get(key)
        if bar is None:
            bar = self._bars[key] = tqdm(total=event.total, desc=f"{event.task} ({event.unit}s)",
                                         unit=event.unit, file=sys.stderr, dynamic_ncols=True,
                                         bar_format="{desc}: {n:g}/{total:g} |{bar}| {elapsed}<{remaining} "
                                                    "{postfix}")
        bar.set_postfix_str(event.message, refresh=False)
        bar.update(event.done - bar.n)
        if event.done >= event.total:
            bar.close()
            del self._bars[key]

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()


def tuned_weights(path) -> dict:
    """The "weights" of a `duhsls tune` result file; ValueError naming --weights and the path otherwise."""
    from ..studies.files import load_json
    from ..studies.reproduce.run import check_weight_diagonals

    tuned = load_json(path, "the --weights file")
    if not isinstance(tuned, dict) or not isinstance(tuned.get("weights"), dict):
        raise ValueError(f"--weights {path} holds no 'weights' diagonals (a tuning.json of `duhsls tune` "
                         "does)")
    try:
        check_weight_diagonals(tuned["weights"])
    except (ValueError, TypeError) as error:
        raise ValueError(f"--weights {path}: {error}") from None
    return tuned["weights"]
