"""Give results files their provenance block, or only make their paths relative.

For a results file written by code that does not record its provenance
itself, stamped right after the run, on the machine and checkout that made
it::

    python -m benchmarks.stamp_results results/reproduce/results.json \
        --command "duhsls reproduce --out results/reproduce"

adds `provenance` (`duhsls_jax.provenance`: this checkout's commit and
state, the versions, this machine, the date, the command given) with
`"stamped": true`, which says the block was taken after the run, not by it
(its load average and date are the stamping's). A file that already has a
block is left alone unless `--force`. `--paths-only` stamps nothing: it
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


def stamp(path: Path, *, command: str | None, force: bool = False, paths_only: bool = False) -> str:
    """Stamp (or, `paths_only`, only clean) one results file; returns what was done, in words."""
    payload = json.loads(Path(path).read_text())
    if paths_only:
        write_json(path, payload)
        return f"{path}: paths made relative"
    if "provenance" in payload and not force:
        return f"{path}: has a provenance block already (--force replaces it)"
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
    parser.add_argument("--paths-only", action="store_true",
                        help="only make absolute paths relative (and the JSON strict); no block")
    args = parser.parse_args(argv)
    for path in args.files:
        try:
            print(stamp(path, command=args.command, force=args.force, paths_only=args.paths_only))
        except ValueError as error:
            parser.error(str(error))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
