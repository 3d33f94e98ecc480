"""The run directory: what a trainer may write into, and how.

  config.json      the validated Config
  runs.json        one row per run: index, method, beta, seed
  metrics.jsonl    one row per run per log interval
  checkpoints/     orbax checkpoints of the full training state
  segments.jsonl   one line per training process (segments.py)
  summary.json     written last: the run is finished and is never overwritten silently
  roa.json, roa_points.npz, figures/, export/   written by evaluate, plot and export
  merged_from.json only in a directory `sacla-jax merge` wrote: it has no checkpoints
Beside it, `.RUN.lock` names the one process training it (lock.py).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from sacla_jax.core.config import Config
from sacla_jax.rundir.files import read_json, write_json_atomic, write_text_atomic

MERGED_FROM = "merged_from.json"


def merged_note(run_dir: Path) -> str | None:
    """Why `run_dir` has no checkpoints when `sacla-jax merge` wrote it; None otherwise."""
    path = Path(run_dir) / MERGED_FROM
    if not path.is_file():
        return None
    inputs = [str(i["path"]) for i in json.loads(path.read_text()).get("inputs", [])]
    return (f"{run_dir} was joined by `sacla-jax merge` and holds no checkpoints; "
            f"evaluate, resume or export its parts instead: {', '.join(inputs)}")


class RunDirError(RuntimeError):
    """The run directory cannot be used as asked (exists, finished, or not a run)."""


def prepare_run_dir(out: Path, config: Config | None, resume: bool, overwrite: bool) -> Config:
    """Check that `out` can be trained into as asked; return the config to train with.
    Changes nothing: create_run_dir does, once the trainer is known to start."""
    out = Path(out)
    config_path = out / "config.json"
    if resume:
        if not config_path.is_file():
            raise RunDirError(f"--resume {out}: no config.json there, so it is not a run directory")
        if merged_note(out):  # no checkpoints: resuming would silently train from step 0
            raise RunDirError(f"--resume {out}: {merged_note(out)}")
        saved = Config.from_dict(read_json(config_path, RunDirError))
        if (out / "summary.json").is_file():  # finished, with its checkpoints or without them (export only)
            steps = read_json(out / "summary.json", RunDirError).get("steps", saved.total_steps)
            raise RunDirError(f"--resume {out}: the run already finished ({steps} steps)")
        return saved
    if out.exists() and any(out.iterdir()):
        if not config_path.is_file():  # --overwrite replaces run directories, nothing else
            raise RunDirError(f"{out} is not empty and holds no run (no config.json); choose another --out")
        if not overwrite:
            state = "finished" if (out / "summary.json").is_file() else "existing"
            raise RunDirError(
                f"{out} holds an {state} run; use --resume {out} to continue it, "
                "--overwrite to replace it, or another --out"
            )
    return config


def create_run_dir(out: Path, config: Config) -> None:
    """A new run directory (replacing the run prepare_run_dir allowed to be overwritten)."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not (out / "config.json").is_file():  # prepare_run_dir refused this; never delete it
            raise RunDirError(f"{out} is not empty and holds no run (no config.json); choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", config.to_dict())
    write_json_atomic(out / "runs.json", config.runs())


def truncate_metrics(path: Path, step: int, log=print) -> None:
    """Drop rows written after the checkpoint we resume from, so the file stays exact.

    A last line without its newline is a row cut short by a kill (or a full disk) while it
    was written: it is dropped, with a note. Any other line that is not a row is an error
    naming the file and line: the history is not ours to guess at."""
    if not path.is_file():
        return
    text = path.read_text()
    lines = text.split("\n")
    if lines[-1]:
        log(f"{path}: dropping its last line, cut short ({len(lines[-1])} characters without a newline)")
    kept = []
    for number, line in enumerate(lines[:-1], 1):
        if not line:
            continue
        try:
            row_step = json.loads(line)["step"]
        except (json.JSONDecodeError, KeyError, TypeError):
            raise RunDirError(f"{path}: line {number} is not a metrics row: {line[:80]!r}") from None
        if row_step <= step:
            kept.append(line)
    write_text_atomic(path, "".join(line + "\n" for line in kept))  # a kill here keeps the old file


TRAINING_FILES = ("config.json", "metrics.jsonl", "segments.jsonl", "summary.json")


def latest_run(root: Path, depth: int = 3) -> Path | None:
    """The run directory under `root` (up to `depth` folders down) whose training files were
    written last, or None: what `evaluate`, `plot` and `export` take when RUN is left out.
    Exports and `merge` outputs hold config.json too but were not trained there: skipped."""
    root = Path(root)
    best, best_time = None, -1.0
    configs = [p for d in range(1, depth + 1) for p in sorted(root.glob("/".join(["*"] * d) + "/config.json"))]
    for config in configs:
        run = config.parent
        if (run / "export.json").exists() or (run / MERGED_FROM).exists() or not (run / "runs.json").exists():
            continue
        written = max(p.stat().st_mtime for p in (run / name for name in TRAINING_FILES) if p.exists())
        if written > best_time:
            best, best_time = run, written
    return best
