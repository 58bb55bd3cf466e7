"""Give results files their provenance block, or only make their paths relative.

For a results file written by code that does not record its provenance
itself, stamped right after the run, on the machine and checkout that made
it::

    python -m benchmarks.stamp_results results/reproduce/results.json \
        --command "duhsls reproduce --out results/reproduce"

adds `provenance` (`duhsls_jax.provenance`: this checkout's commit and
state, the versions, this machine, the date, the command given) with
`"stamped": true`, which says the block was taken after the run, not by it
(its load average and date are the stamping's). `--from-record` instead
builds the block from what the file itself recorded when it was made (its
`machine`, `command` and `date_utc` fields, or tuning.json's `settings.device`)
with `"backfilled": true`: nothing in it describes this checkout or machine,
and what the run did not record (its commit, for one) is null. A file that
already has a block is left alone unless `--force`. `--paths-only` stamps nothing: it
rewrites the file with every absolute path made relative (to the file's
folder, else the repository root, else its last component) and non-finite
numbers as null. Either way the file is rewritten strict, indented 2.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from duhsls_jax import provenance

from .common import BASELINE_PACKAGES, write_json


def recorded_block(payload: dict, command: str | None = None) -> dict:
    """A provenance block from a results file's own records (`machine`, `command`, `date_utc`), no more.

    `command` fills a command the file did not record (`command_recorded`: false says so).
    """
    machine = payload.get("machine") or {}
    device = machine.get("device_kind") or payload.get("settings", {}).get("device")
    return {
        "schema": provenance.SCHEMA,
        "backfilled": True,
        "command": payload.get("command") or command,
        "command_recorded": payload.get("command") is not None,
        "date_utc": payload.get("date_utc"),
        "git": {"commit": None, "dirty": None, "changed": None},
        "versions": {"python": machine.get("python_version"), "jax": machine.get("jax_version"),
                     "jaxlib": machine.get("jaxlib_version"), "numpy": machine.get("numpy_version")},
        "machine": {"cpu_model": machine.get("cpu_model"), "logical_cores": machine.get("cpu_count"),
                    "cores_available": machine.get("cpu_affinity")},
        "jax": {"platform": machine.get("platform"), "device_kind": device,
                "device_count": machine.get("num_devices"), "x64": machine.get("x64_enabled"),
                "xla_flags": machine.get("xla_flags")},
        "load_average": {"start": machine.get("load_average_at_start"), "finish": None},
    }


def stamp(path: Path, *, command: str | None, force: bool = False, paths_only: bool = False,
          from_record: bool = False) -> str:
    """Stamp (or, `paths_only`, only clean) one results file; returns what was done, in words."""
    payload = json.loads(Path(path).read_text())
    if paths_only:
        write_json(path, payload)
        return f"{path}: paths made relative"
    if "provenance" in payload and not force:
        return f"{path}: has a provenance block already (--force replaces it)"
    if from_record:
        write_json(path, payload | {"provenance": recorded_block(payload, command)})
        return f"{path}: provenance backfilled from its own records"
    if command is None:
        raise ValueError(f"{path}: --command is required: the command that made the file, not this one")
    block = provenance.finish(provenance.start(), command=command, output_dir=Path(path).parent,
                              packages=BASELINE_PACKAGES)
    write_json(path, payload | {"provenance": block | {"stamped": True}})
    return f"{path}: stamped"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.stamp_results",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path)
    parser.add_argument("--command", help="the command that made the files (required unless --paths-only)")
    parser.add_argument("--force", action="store_true", help="replace an existing provenance block")
    parser.add_argument("--from-record", action="store_true",
                        help="build the block from the file's own machine/command/date records (backfilled)")
    parser.add_argument("--paths-only", action="store_true",
                        help="only make absolute paths relative (and the JSON strict); no block")
    args = parser.parse_args(argv)
    for path in args.files:
        try:
            print(stamp(path, command=args.command, force=args.force, paths_only=args.paths_only,
                        from_record=args.from_record))
        except ValueError as error:
            parser.error(str(error))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
