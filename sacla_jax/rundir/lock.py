"""One process at a time per run directory and role: a lock file beside it names the process.

Two `sacla-jax train` processes on one run directory (a `--resume` started twice, by hand or
by a script that outlives a session) would interleave metrics rows, checkpoints and
segments: training holds `.RUN.lock`. Two evaluations would write roa.json and
roa_points.npz over each other, and an archive copying them could take one of each:
`evaluate` and the parts archive hold `.RUN.evaluate.lock`. The roles do not exclude each
other, so a checkpoint can be evaluated while training goes on. The locks live beside the
directory, not in it, so they also guard a directory that `--overwrite` deletes and one
that does not exist yet.

The lock is the kernel's (flock) on that file, so it goes with its process however that
ends: a lock file that nobody holds is stale whatever it says, and no pid is ever tested
for being alive (pids wrap and are reused; a thread's id passes `kill -0` too). The file's
content (pid, host, start, what) only names the holder in messages.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from pathlib import Path

STARTED_FORMAT = "%Y-%m-%dT%H:%M:%SZ"  # the lock content's "started", UTC (parts status reads it back)
TRIES = 20  # LOCK_NB attempts, 25 ms apart: a `holder()` probe holds the lock for microseconds
PAUSE_S = 0.025


ROLES = {"train": ".lock", "evaluate": ".evaluate.lock", "chain": ".chain.lock"}  # chain: experiments.parts


def lock_path(run_dir: Path, role: str = "train") -> Path:
    run_dir = Path(run_dir).resolve()  # one lock however the directory is named (symlinks, ..)
    return run_dir.parent / f".{run_dir.name}{ROLES[role]}"


def _content(path: Path) -> dict:
    """What the lock file says about its holder; {} when it is missing, empty or unreadable."""
    try:
        found = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return found if isinstance(found, dict) and isinstance(found.get("pid"), int) else {}


def _held_by_other(path: Path) -> bool:
    """Whether some process holds the lock of `path` now (a shared probe, released at once)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing releases the probe's own lock
    return False


def holder(run_dir: Path, role: str = "train") -> dict | None:
    """The lock file's content ({"pid", "host", "started", "what"}) while a process holds the
    `role` lock of `run_dir`, else None. The pid is missing for the microseconds between
    taking the lock and writing the file."""
    path = lock_path(run_dir, role)
    if not _held_by_other(path):
        return None
    for _ in range(TRIES):  # the holder writes its content just after taking the lock
        if found := _content(path):
            return found
        time.sleep(PAUSE_S)
    return {}


def describe_holder(found: dict) -> str:
    """'process 123 (train, since 2026-12-18T10:41:00Z)' for messages."""
    if not found:
        return "a process (which has not written its pid yet)"
    return f"process {found['pid']} ({found.get('what', 'train')}, since {found.get('started')})"


def _refusal(run_dir: Path, path: Path, found: dict) -> str:
    stop = f"; `kill -INT {found['pid']}` checkpoints and stops it" if found.get("what") == "train" else ""
    return f"{run_dir} is in use by {describe_holder(found)}: wait for it to end{stop} (its lock: {path})"


def _take(path: Path) -> int | None:
    """An fd holding the exclusive lock on `path`, or None when another process holds it."""
    for _ in range(TRIES):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            time.sleep(PAUSE_S)  # perhaps only a holder() probe: ask again before refusing
            continue
        # The file we locked may have been unlinked by its last holder after we opened it;
        # a lock on that orphan guards nothing, so try again on the one at `path`.
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)
    return None


@contextlib.contextmanager
def hold(run_dir: Path, error: type[Exception], role: str = "train", what: str | None = None):
    """Hold the `role` lock of `run_dir` for the `with` block; raise `error` if another process
    holds it. `what` (default: the role) names this process's job in others' messages."""
    path = lock_path(run_dir, role)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = _take(path)
    except OSError as err:
        raise error(f"{path}: cannot take the run directory's lock ({err})") from None
    if fd is None:
        raise error(_refusal(Path(run_dir), path, holder(run_dir, role) or {}))
    try:
        me = {"pid": os.getpid(), "host": socket.gethostname(), "what": what or role,
              "started": time.strftime(STARTED_FORMAT, time.gmtime())}
        os.ftruncate(fd, 0)  # a stale holder's content goes
        os.pwrite(fd, json.dumps(me).encode(), 0)
        yield path
    finally:
        path.unlink(missing_ok=True)  # while still held: a later process makes a new file
        os.close(fd)
