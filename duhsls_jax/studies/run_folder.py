"""A study's resumable run folder: the settings hash, the claim, the lock, result files that carry the hash.

A study (the Monte Carlo sweep, the tuning) writes its results into one
folder and resumes from what it finds there. Every result file carries the
hash of the settings that made it, so a file of another run is never mixed
in; a folder that holds another run's files is refused unless the caller
overwrites it; one process at a time writes into a folder (`RunFolder.lock`).
A new study uses it as

    folder = RunFolder(out, settings_hash(settings), settings, "study")
    with folder.lock():
        folder.claim(("result.json", "parts/part_*.npz"), overwrite)
        part = folder.read_npz(out / "parts/part_0000.npz", names)  # None: compute it
        folder.save_npz(out / "parts/part_0000.npz", **arrays)  # with the settings hash

Internal: the studies' own modules use it; nothing here is exported.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import socket
import sys
import time
import zipfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from .files import load_json, save_npz, strict_json

LOCK_NAME = ".lock"
_UNREADABLE = (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile)


def settings_hash(settings: dict) -> str:
    """16 hex characters of the sha256 of `settings` and the package version, as sorted-key JSON."""
    from .. import __version__

    text = json.dumps(settings | {"version": __version__}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@contextlib.contextmanager
def lock(folder) -> Iterator[None]:
    """Hold `folder`/.lock exclusively (`fcntl.flock`) for the block, with this process named in it.

    The OS releases the lock when its holder ends, however it ends (a
    SIGKILL included), so a lock file left behind never blocks.

    Raises:
        ValueError: another process holds the lock (the message names it).
    """
    path = Path(folder) / LOCK_NAME
    descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"{folder} is in use by another run ({_holder(path)}): wait for it to end, or "
                             "choose another --out") from None
        os.ftruncate(descriptor, 0)
        os.write(descriptor, json.dumps({
            "pid": os.getpid(), "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S %z"), "command": " ".join(sys.argv)}).encode())
        yield
    finally:
        os.close(descriptor)  # releases the lock


def _holder(path: Path) -> str:
    """The lock holder as its lock file names it: "pid P on HOST since TIME: COMMAND"."""
    try:
        held = json.loads(path.read_text())
        return f"pid {held['pid']} on {held['host']} since {held['started']}: {held['command']}"
    except (OSError, ValueError, KeyError, TypeError):  # written as we read it
        return "its holder has not yet written its name"


def _held_hash(path: Path, what: str) -> tuple[str | None, dict]:
    """(settings hash, settings or {}) of a result file; (None, {}) for an npz that cannot be read.

    JSON files carry the hash at the top level or in their `settings`; npz
    files as `settings_hash`, their settings (if any) as a JSON string
    `settings`. A corrupt JSON file raises ValueError naming it.
    """
    if path.suffix == ".json":
        data = load_json(path, f"the {what} file", "delete it, or rerun with --overwrite")
        settings = data.get("settings", {})
        return data.get("settings_hash", settings.get("settings_hash")), settings
    try:
        with np.load(path) as data:
            settings = json.loads(str(data["settings"])) if "settings" in data.files else {}
            return str(data["settings_hash"]), settings
    except _UNREADABLE:
        return None, {}


@dataclasses.dataclass(frozen=True)
class RunFolder:
    """The folder of one run: its path, the run's settings hash and settings, and the study's name.

    Attributes:
        path: the folder.
        digest: `settings_hash` of the run.
        settings: the run's settings, compared key by key with another run's
            to say what differs.
        what: the study in messages ("sweep", "tuning").
    """

    path: Path
    digest: str
    settings: dict
    what: str

    def lock(self):
        """`lock` on this folder."""
        return lock(self.path)

    def claim(self, patterns: Iterable[str], overwrite: bool = False) -> None:
        """Refuse the folder if it holds files of another run, unless `overwrite`.

        Args:
            patterns: the result files, relative glob patterns, in the order
                their settings are consulted for the message.
            overwrite: let the run replace the other run's files as it
                reaches them (never mixed in: every file carries its hash).

        Raises:
            ValueError: a file with another settings hash; the message names
                the settings that differ ("differing: a, b"), or the files.
        """
        if overwrite:
            return
        others, theirs = [], {}
        for pattern in patterns:
            for path in sorted(self.path.glob(pattern)):
                digest, settings = _held_hash(path, self.what)
                if digest is not None and digest != self.digest:
                    others.append(str(path.relative_to(self.path)))
                    theirs = theirs or settings
        if not others:
            return
        ours = strict_json(self.settings)
        changed = sorted(k for k in ours if k in theirs and theirs[k] != ours[k])
        others = sorted(others)
        named = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        detail = f"differing: {', '.join(changed)}" if changed else f"files of another {self.what}: {named}"
        raise ValueError(f"{self.path} holds a {self.what} with other settings ({detail}); choose another "
                         "--out, or pass --overwrite to replace it")

    def read_npz(self, path, names, recompute_corrupt: bool = False) -> dict | None:
        """The arrays `names` of an npz file of this run; None if it is missing or another run's.

        Raises:
            ValueError: the file cannot be read (truncated, damaged after it
                was written whole), naming it, unless `recompute_corrupt`: then
                None, and the run computes it again like a missing one.
        """
        path = Path(path)
        if not path.exists():
            return None
        try:
            with np.load(path) as data:
                if str(data["settings_hash"]) != self.digest or not set(names) <= set(data.files):
                    return None
                return {name: data[name] for name in names}
        except _UNREADABLE as error:
            if recompute_corrupt:
                return None
            raise ValueError(f"the {self.what} file {path} is corrupt ({type(error).__name__}: {error}): "
                             "rerun with --recompute-corrupt to compute it again") from None

    def save_npz(self, path, **arrays) -> None:
        """`files.save_npz` with this run's `settings_hash`."""
        save_npz(path, settings_hash=self.digest, **arrays)
