"""segments.jsonl: one line per training process of a run directory (the first, and each
--resume), with its step range, wall time and step rate after the first chunk.

metrics.jsonl stays free of clock times, so that a resumed or recompiled run writes it
byte for byte as an uninterrupted one; the timing lives here instead. A run trained over
several sessions then reports its whole training time (summary.json's wall_s is the sum),
and a run stopped at a time limit still says how fast it went."""

import json
import time
from pathlib import Path

from sacla_jax.checkpoint import write_text_atomic

FILE = "segments.jsonl"
FIELDS = ("from_step", "to_step", "wall_s", "finished")


class SegmentsError(RuntimeError):
    """segments.jsonl is unreadable; the message names the file and the line."""


def read_segments(run_dir: Path) -> list[dict]:
    """The segments recorded so far ([] when there is no file yet)."""
    path = Path(run_dir) / FILE
    if not path.is_file():
        return []
    segments = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            segment = json.loads(line)
        except json.JSONDecodeError as err:
            raise SegmentsError(f"{path}: line {number} is not JSON ({err.msg}); fix or delete the line") from None
        missing = [f for f in FIELDS if not isinstance(segment, dict) or f not in segment]
        if missing:
            raise SegmentsError(f"{path}: line {number} lacks {', '.join(missing)}; fix or delete the line")
        segments.append(segment)
    return segments


def segment_record(from_step: int, to_step: int, wall_s: float, steady: tuple[int, float] | None,
                   num_runs: int, finished: bool, devices) -> dict:
    """One segment. `steady` is (steps, seconds) after the first chunk, which holds the
    training step's compilation (later in-training evaluations stay in it); None when the
    process ran a single chunk."""
    rate = steady[0] / steady[1] if steady and steady[1] > 0 else None
    return {
        "from_step": int(from_step),
        "to_step": int(to_step),
        "wall_s": float(wall_s),
        "steps_per_s_after_first_chunk": rate,
        "run_steps_per_s_after_first_chunk": rate * num_runs if rate is not None else None,
        "runs": int(num_runs),
        "finished": bool(finished),
        "platform": devices[0].platform,
        "device_kind": devices[0].device_kind,
        "devices": len(devices),
        "ended": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def append_segment(run_dir: Path, segment: dict) -> list[dict]:
    """Add one segment (the file is rewritten through a rename, never half written)."""
    segments = [*read_segments(run_dir), segment]
    write_text_atomic(Path(run_dir) / FILE, "".join(json.dumps(s, sort_keys=True) + "\n" for s in segments))
    return segments


def describe(segments: list[dict]) -> str:
    """E.g. '12.5 min in 2 training processes (resumed from checkpoints; the last at 4,205
    run-steps/s after compile)', or '3.5 min (155 run-steps/s after compile)' for one."""
    minutes = f"{sum(s['wall_s'] for s in segments) / 60:.1f} min"
    rate = segments[-1].get("run_steps_per_s_after_first_chunk")
    rate_text = f"{rate:,.0f} run-steps/s after compile" if rate else ""
    if len(segments) == 1:
        return minutes + (f" ({rate_text})" if rate_text else "")
    resumed = f"{minutes} in {len(segments)} training processes (resumed from checkpoints"
    return resumed + (f"; the last at {rate_text})" if rate_text else ")")
