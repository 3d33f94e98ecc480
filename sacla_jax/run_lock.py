"""One training process per run directory: a lock file beside it names the process.

Two `sacla-jax train` processes on one run directory (a `--resume` started twice, by hand or
by a script that outlives a session) would interleave metrics rows, checkpoints and
segments. The lock lives beside the directory (`.RUN.lock`), not in it, so it also guards a
directory that `--overwrite` deletes and one that does not exist yet. A lock whose process
is gone (killed, or the machine restarted) is stale and is taken over.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from pathlib import Path


def lock_path(run_dir: Path) -> Path:
    run_dir = Path(run_dir).resolve()  # one lock however the directory is named (symlinks, ..)
    return run_dir.parent / f".{run_dir.name}.lock"


def _holder(path: Path) -> dict | None:
    """The lock's content, or None when it is missing or unreadable."""
    try:
        holder = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return holder if isinstance(holder, dict) and isinstance(holder.get("pid"), int) else None


def _alive(holder: dict) -> bool:
    if holder.get("host") != socket.gethostname():
        return True  # another machine's process: nothing here can tell, so it is not taken over
    try:
        os.kill(holder["pid"], 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, another user's
    return True


def holder(run_dir: Path) -> int | None:
    """The pid of the live process that holds the lock of `run_dir`, or None."""
    found = _holder(lock_path(run_dir))
    return found["pid"] if found is not None and _alive(found) else None


def _refusal(run_dir: Path, path: Path, current: dict) -> str:
    pid, host = current["pid"], current.get("host")
    here = host == socket.gethostname()
    stop = f"`kill -INT {pid}` checkpoints and stops it" if here else f"it runs on {host}"
    return (f"{run_dir} is being trained by process {pid} on {host} since {current.get('started')}; "
            f"wait for it to end ({stop}). If that process is gone, delete {path}")


@contextlib.contextmanager
def hold(run_dir: Path, error: type[Exception]):
    """Hold the lock of `run_dir` for the `with` block; raise `error` if a live process holds it."""
    path = lock_path(run_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    me = {"pid": os.getpid(), "host": socket.gethostname(),
          "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    # Written whole to a file of our own, then hard-linked into place: link() fails when the
    # lock exists, so no process ever reads a lock that is still empty.
    mine = path.with_name(f"{path.name}.{me['pid']}.tmp")
    try:
        mine.write_text(json.dumps(me))
    except OSError as err:
        raise error(f"{path}: cannot write the run directory's lock beside it ({err})") from None
    try:
        for _ in range(3):
            try:
                os.link(mine, path)
                break
            except FileExistsError:
                current = _holder(path)
                if current is not None and _alive(current):
                    raise error(_refusal(Path(run_dir), path, current)) from None
                path.unlink(missing_ok=True)  # stale: its process is gone, or the file is unreadable
            except OSError as err:  # a file system without hard links, say
                raise error(f"{path}: cannot take the run directory's lock ({err})") from None
        else:
            raise error(f"{path}: could not take the lock of {run_dir} (another process keeps taking it)")
    finally:
        mine.unlink(missing_ok=True)
    try:
        yield path
    finally:
        if _holder(path) == me:  # never remove a lock some other process took over
            path.unlink(missing_ok=True)
