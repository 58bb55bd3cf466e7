"""The provenance block every results file holds: commit, versions, machine, load, date and command.

Internal: the study writers, the CLI and the benchmarks share it; it is not
part of the package's front door. A run takes its state twice::

    started = provenance.start()          # git state, load average, clock, date
    ...                                   # the work
    block = provenance.finish(started, output_dir=out, packages=("diffilqrax",))
    write_json(out / "results.json", results | {"provenance": block})

`start` touches no JAX backend (a caller may still set `jax_num_cpu_devices`
after it); `finish` asks JAX for its devices. The block is strict JSON
(finite numbers, strings, lists, dicts, None) and holds no absolute path:
paths are written relative to the output folder, else to the repository
root, else as their last component.
"""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
import time
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple

SCHEMA = 1
# Always recorded (None when not installed); callers add their baselines' names.
PACKAGES = ("jax", "jaxlib", "numpy", "optax", "matplotlib", "duhsls_jax")
_MAX_CHANGED = 20


class Started(NamedTuple):
    """What `start` records, for `finish`."""

    date_utc: str                          # ISO 8601, seconds
    clock: float                           # time.perf_counter(), s
    load_average: list[float] | None       # 1, 5 and 15 min
    git: dict[str, Any]                    # commit, dirty, changed


def start(*, git: dict[str, Any] | None = None) -> Started:
    """Record the start of a run: the date, the load average and the checkout's state.

    Args:
        git: the git state of an earlier `start` to reuse, for a run whose
            earlier parts have already written files into the checkout (each
            section of a benchmark suite): the tree's state is the one its
            code ran from, not the one its own outputs make.
    """
    return Started(_now(), time.perf_counter(), _load_average(), git if git is not None else git_state())


def finish(started: Started, *, command: str | None = None, output_dir: str | os.PathLike | None = None,
           packages: tuple[str, ...] = ()) -> dict[str, Any]:
    """The provenance block of a run that began with `started`.

    Args:
        started: what `start` returned.
        command: the command that made the results; by default this process's
            own (`command_line`), absolute paths in it made relative.
        output_dir: the folder the results go to; paths are written relative
            to it first.
        packages: more distribution names whose versions to record
            (e.g. "diffilqrax", "casadi"); absent ones are recorded as None.

    Returns:
        A dict of strict JSON data: schema, command, date_utc, finished_utc,
        wall_s, git (commit, dirty, changed), versions, machine, jax,
        load_average (start, finish).
    """
    return {
        "schema": SCHEMA,
        "command": command if command is not None else command_line(output_dir=output_dir),
        "date_utc": started.date_utc,
        "finished_utc": _now(),
        "wall_s": round(time.perf_counter() - started.clock, 3),
        "git": started.git,
        "versions": versions(packages),
        "machine": machine(),
        "jax": _jax_state(),
        "load_average": {"start": started.load_average, "finish": _load_average()},
    }


def repo_root() -> Path | None:
    """The root of the git checkout the package is imported from, or None (an installed copy)."""
    package = Path(__file__).resolve().parent
    root = _git(package, "rev-parse", "--show-toplevel")
    if root is None:
        return None
    root_path = Path(root)
    # An installed copy inside some other checkout (a virtual environment in a repository) is not that
    # repository's code: the package's own __init__.py must be tracked there.
    init = (package / "__init__.py").relative_to(root_path) if package.is_relative_to(root_path) else None
    if init is None or not _git(root_path, "ls-files", "--", str(init)):
        return None
    return root_path


def git_state(root: str | os.PathLike | None = None) -> dict[str, Any]:
    """commit (`git rev-parse HEAD`), dirty (`git status --porcelain` not empty) and the first changed paths.

    Args:
        root: the checkout to describe; by default the one the package is
            imported from (`repo_root`). All None outside a checkout.
    """
    root = repo_root() if root is None else Path(root)
    if root is None:
        return {"commit": None, "dirty": None, "changed": None}
    commit = _git(root, "rev-parse", "HEAD")
    status = _git(root, "status", "--porcelain")
    if status is None:
        return {"commit": commit, "dirty": None, "changed": None}
    changed = [line[3:] for line in status.splitlines() if line.strip()]
    return {"commit": commit, "dirty": bool(changed), "changed": changed[:_MAX_CHANGED]}


def versions(packages: tuple[str, ...] = ()) -> dict[str, str | None]:
    """Python's version and each distribution's (`PACKAGES` and `packages`); None when not installed."""
    found: dict[str, str | None] = {"python": platform.python_version()}
    for name in (*PACKAGES, *packages):
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found


def machine() -> dict[str, Any]:
    """CPU model, logical and physical cores, cores this process may use, physical memory, OS."""
    cpu = _cpuinfo()
    try:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        memory = None
    return {
        "cpu_model": cpu["model"] or platform.processor() or None,
        "logical_cores": os.cpu_count(),
        "physical_cores": cpu["physical_cores"],
        "cores_available": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_bytes": memory,
        "os": f"{platform.system()} {platform.machine()}",
    }


def command_line(argv: list[str] | None = None, *, output_dir: str | os.PathLike | None = None) -> str:
    """This process's command as a shell-quoted string, absolute paths made relative.

    `python -m module ...` when run with -m, `python script.py ...` for a
    script, the console script's name (`duhsls ...`) otherwise.
    """
    own = argv is None
    argv = list(sys.argv if own else argv)
    if not argv:
        return ""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    first = argv[0]
    if own:
        if spec is not None and spec.name:
            head = ["python", "-m", spec.name.removesuffix(".__main__")]
        elif first == "-c":
            head = ["python", "-c", "..."]
        elif first.endswith(".py"):
            head = ["python", relative_path(first, output_dir)]
        else:
            head = [Path(first).name]
    else:
        head = [Path(first).name]
    return shlex.join(head + [_relative_argument(a, output_dir) for a in argv[1:]])


def relative_path(path: str | os.PathLike, output_dir: str | os.PathLike | None = None) -> str:
    """`path` relative to `output_dir` if inside it, else to the repository root, else its last component.

    A relative path is returned as it is (POSIX separators).
    """
    path = Path(path)
    if not path.is_absolute():
        return path.as_posix()
    resolved = path.resolve()
    bases = [Path(output_dir).resolve()] if output_dir is not None else []
    root = repo_root()
    if root is not None:
        bases.append(root)
    for base in bases:
        if resolved.is_relative_to(base):
            return resolved.relative_to(base).as_posix() or "."
    return path.name or "."


def relative_paths(value: Any, output_dir: str | os.PathLike | None = None) -> Any:
    """`value` (JSON data) with every string that is an absolute path made relative (`relative_path`)."""
    if isinstance(value, dict):
        return {k: relative_paths(v, output_dir) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [relative_paths(v, output_dir) for v in value]
    if isinstance(value, os.PathLike) or (isinstance(value, str) and value.startswith("/")):
        return relative_path(value, output_dir)
    return value


def _relative_argument(argument: str, output_dir) -> str:
    if argument.startswith("/"):
        return relative_path(argument, output_dir)
    option, sep, value = argument.partition("=")
    if sep and option.startswith("-") and value.startswith("/"):
        return f"{option}={relative_path(value, output_dir)}"
    return argument


def _jax_state() -> dict[str, Any]:
    """The JAX backend: platform, device kind and count, x64, XLA_FLAGS (None where JAX is absent)."""
    try:
        import jax
    except ImportError:
        return {"platform": None, "device_kind": None, "device_count": None, "x64": None,
                "xla_flags": os.environ.get("XLA_FLAGS", "")}
    devices = jax.devices()
    return {
        "platform": devices[0].platform,
        "device_kind": devices[0].device_kind,
        "device_count": len(devices),
        "x64": bool(jax.config.jax_enable_x64),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _cpuinfo() -> dict[str, Any]:
    model, cores = None, set()
    physical = core = None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key, value = key.strip(), value.strip()
                if key == "model name" and model is None:
                    model = value
                elif key == "physical id":
                    physical = value
                elif key == "core id":
                    core = value
                elif not key and physical is not None and core is not None:
                    cores.add((physical, core))
                    physical = core = None
        if physical is not None and core is not None:
            cores.add((physical, core))
    except OSError:
        pass
    return {"model": model, "physical_cores": len(cores) or None}


def _load_average() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (OSError, AttributeError):
        return None


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _git(where: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(where), *args], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    # Only the trailing newline: `status --porcelain` lines start with a significant space.
    return done.stdout.rstrip("\n") if done.returncode == 0 else None
