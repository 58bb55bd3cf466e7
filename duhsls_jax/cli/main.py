"""The `duhsls` command line: simulate, solve, reproduce, montecarlo, tune, mpc (a module per subcommand)."""

from __future__ import annotations

import argparse
import sys
import traceback

from . import montecarlo, mpc, reproduce, simulate, solve, tune
from .common import BAD_INPUT, FAILED, INTERRUPTED, OUTPUT_ERROR, ProgressBars, configure_jax, positive, say

SUBCOMMANDS = (simulate, solve, reproduce, montecarlo, tune, mpc)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="duhsls", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show the traceback of an unexpected error")
    from ..validation import MEMORY_FRACTION

    parser.add_argument("--memory-limit-gb", type=positive, default=None,
                        help=f"most memory one solve or simulation may ask for, GB, checked before any "
                             f"work (default {100 * MEMORY_FRACTION:g} %% of the GPU's memory, or of the "
                             "machine's)")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in SUBCOMMANDS:
        command.add_parser(sub)
    return parser


def _failure(error: BaseException):
    """(exit code, one line) for an error that ends a command; (None, "") for one to pass on."""
    if isinstance(error, KeyboardInterrupt):
        return INTERRUPTED, "interrupted; what was written is kept, and the same command resumes"
    if isinstance(error, ValueError):
        return BAD_INPUT, f"error: {error}"
    if isinstance(error, OSError):
        return OUTPUT_ERROR, f"error: {error}"
    if isinstance(error, Exception):
        return FAILED, f"unexpected error: {type(error).__name__}: {error} (--debug shows the traceback)"
    return None, ""


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # --help (0) or a refused flag (2: argparse has said why)
        return int(stop.code or 0)
    configure_jax(getattr(args, "devices", None))
    progress = ProgressBars()
    try:
        return args.func(args, progress)
    except BaseException as error:  # noqa: BLE001 - one line for users, the traceback behind --debug
        if args.debug:
            traceback.print_exc()
        code, text = _failure(error)
        if code is None:
            raise
        say(f"duhsls {args.command}: {text}")
        return code
    finally:
        progress.close()


if __name__ == "__main__":
    sys.exit(main())
