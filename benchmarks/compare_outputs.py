"""Compare two output folders of the same command by content: JSON, Markdown and CSV, timings left out.

For a refactoring that must not change results: run the same `duhsls`
command from two checkouts (a git worktree of the older commit, say) into
two folders, then

    python -m benchmarks.compare_outputs OLD_FOLDER NEW_FOLDER

lists every difference: a JSON value (keys named by their path), a missing
key or file, a Markdown or CSV line. Left out: what measures the run rather
than its results, i.e. `provenance`, `timing_s` and keys ending in `_s`
(seconds) other than the sampling time `Ts_s`, and Markdown lines that hold
only such timings (the report's timing list). Exit status 0 when the
folders agree, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

_SKIPPED_KEYS = {"provenance", "timing_s"}
_KEPT_SECONDS = {"Ts_s", "ts_s"}
_TIMING_LINE = re.compile(r"^- [a-z_]+: [0-9.]+$")  # report.md's timing list


def _skipped(key: str) -> bool:
    return key in _SKIPPED_KEYS or (key.endswith("_s") and key not in _KEPT_SECONDS)


def json_differences(old, new, path: str = "") -> list[str]:
    """Every place where two JSON values differ, as 'path: old vs new' (timing keys left out)."""
    if isinstance(old, dict) and isinstance(new, dict):
        found = []
        for key in sorted(set(old) | set(new)):
            if _skipped(key):
                continue
            if key not in old or key not in new:
                found.append(f"{path}/{key}: only in the {'new' if key in new else 'old'} folder")
            else:
                found += json_differences(old[key], new[key], f"{path}/{key}")
        return found
    if isinstance(old, list) and isinstance(new, list):
        found = [f"{path}: {len(old)} items vs {len(new)}"] if len(old) != len(new) else []
        pairs = enumerate(zip(old, new))
        return found + [d for i, (a, b) in pairs for d in json_differences(a, b, f"{path}[{i}]")]
    return [] if old == new else [f"{path}: {old!r} vs {new!r}"]


def text_differences(old: str, new: str) -> list[str]:
    """Line-by-line differences of two texts, timing lines left out."""
    keep = [[line for line in text.splitlines() if not _TIMING_LINE.match(line)] for text in (old, new)]
    found = [f"line {i + 1}: {a!r} vs {b!r}" for i, (a, b) in enumerate(zip(*keep)) if a != b]
    if len(keep[0]) != len(keep[1]):
        found.append(f"{len(keep[0])} lines vs {len(keep[1])}")
    return found


def compare(old: Path, new: Path) -> dict[str, list[str]]:
    """{file (relative): its differences} for every JSON, Markdown and CSV file of either folder."""
    names = {p.relative_to(root) for root in (old, new) for pattern in ("*.json", "*.md", "*.csv")
             for p in root.rglob(pattern)}
    report = {}
    for name in sorted(names):
        a, b = old / name, new / name
        if not (a.exists() and b.exists()):
            report[str(name)] = [f"only in the {'new' if b.exists() else 'old'} folder"]
        elif name.suffix == ".json":
            report[str(name)] = json_differences(json.loads(a.read_text()), json.loads(b.read_text()))
        else:
            report[str(name)] = text_differences(a.read_text(), b.read_text())
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.compare_outputs",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    args = parser.parse_args(argv)
    report = compare(args.old, args.new)
    for name, found in report.items():
        print(f"{name}: {'same content' if not found else f'{len(found)} differences'}")
        for line in found[:20]:
            print(f"    {line}")
    return 0 if not any(report.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
