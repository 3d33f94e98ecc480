"""A run directory's small files: atomic writes, readers that name a corrupt file, and the
digest that roa.json keeps of its roa_points.npz.

Every write goes through a temporary file of the writing process and a rename, synced
first, so a kill or a power loss leaves the old file or the new one, never half of one.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np


class RunFileError(RuntimeError):
    """A run directory's file is missing, cut short or not what it should be."""


def write_text_atomic(path: Path, text: str) -> None:
    """Write text through a temporary file and a rename: never a half-written file. The
    file is synced before the rename, so a power loss leaves the old file or the new one."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # the process's own: writers never share one
    with tmp.open("w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)


def read_json(path: Path, error: type[Exception] = RunFileError, prefix: str = ""):
    """A run directory's JSON file, or `error` naming it (missing, cut short, not JSON).
    `prefix` names the argument the file came from, e.g. "RUN: "."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise error(f"{prefix}{path}: unreadable ({err})") from None


def read_metrics(path: Path, error: type[Exception] = RunFileError, prefix: str = "") -> list[dict]:
    """The rows of a metrics.jsonl ([] where there is none), or `error` naming the line
    that is not JSON (a row cut short by a kill: `train --resume` drops it)."""
    path = Path(path)
    if not path.is_file():
        return []
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{prefix}{path}: unreadable ({err})") from None
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            raise error(f"{prefix}{path}: line {number} is not a metrics row (cut short? resume the "
                        "run to repair it, or evaluate it again)") from None
    return rows


def write_json_atomic(path: Path, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (roa.json names its roa_points.npz by it)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def points_mismatch(run_dir: Path, roa: dict, points: bytes | None = None, again: str | None = None) -> str | None:
    """Why roa.json and roa_points.npz of `run_dir` are not one evaluation's, or None.
    `points`: the npz's bytes, when the caller has read them (and keeps what was checked);
    `again`: the command that writes the pair anew (default `sacla-jax evaluate RUN_DIR`).

    evaluate writes the npz, then roa.json naming the npz by its digest: a process killed
    between the two renames leaves a new npz beside an old roa.json, and this says so.
    roa.json files written before the digest existed are taken as they are."""
    want = roa.get("points_sha256")
    npz = Path(run_dir) / "roa_points.npz"
    if points is None and npz.is_file():
        points = npz.read_bytes()
    if want is None or points is None or hashlib.sha256(points).hexdigest() == want:
        return None
    return (f"{npz} is not the one {Path(run_dir) / 'roa.json'} was written with (an evaluation "
            f"stopped between the two files?); run `{again or f'sacla-jax evaluate {run_dir}'}` again")


def write_npz_atomic(path: Path, arrays: dict) -> None:
    """np.savez_compressed through a temporary file and a rename."""
    path = Path(path)
    # the process's own temporary file; savez appends .npz to a name without it
    tmp = path.with_name(f"{path.name.removesuffix('.npz')}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    with tmp.open("rb") as fh:
        os.fsync(fh.fileno())
    tmp.replace(path)
