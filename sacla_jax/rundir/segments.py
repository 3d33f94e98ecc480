"""segments.jsonl: one line per training process of a run directory (the first, and each
--resume), with its step range, wall time and step rate after the first chunk.

metrics.jsonl stays free of clock times, so that a resumed or recompiled run writes it
byte for byte as an uninterrupted one; the timing lives here instead. A run trained over
several sessions then reports its whole training time (summary.json's wall_s is the sum),
and a run stopped at a time limit still says how fast it went.

A process that is killed (SIGKILL, a machine or session that ends) cannot write its line.
So at every checkpoint it rewrites segment.open.json with its record up to that
checkpoint, and removes it once its line is in segments.jsonl. The next --resume finds a
left-over open record and appends it, marked "abandoned": its time up to the checkpoint
it resumes from, which is what made that checkpoint. The steps it trained past that
checkpoint were lost (and are trained again); their time is not on record."""

import json
import time
import uuid
from pathlib import Path

from sacla_jax.rundir.files import write_text_atomic

FILE = "segments.jsonl"
OPEN = "segment.open.json"  # the record of the process that trains now, as of its last checkpoint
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


class SegmentClock:
    """The segment of the training process that makes it: on record in segment.open.json
    after every checkpoint, closed into segments.jsonl at the process's end."""

    def __init__(self, run_dir: Path, from_step: int, num_runs: int, devices):
        self.run_dir, self.from_step, self.num_runs, self.devices = Path(run_dir), from_step, num_runs, devices
        self.started = time.perf_counter()
        self.process = uuid.uuid4().hex  # tells this record from the others in segments.jsonl

    def record(self, to_step: int, steady, finished: bool) -> dict:
        wall = time.perf_counter() - self.started
        segment = segment_record(self.from_step, to_step, wall, steady, self.num_runs, finished, self.devices)
        return {**segment, "process": self.process}

    def checkpointed(self, to_step: int, steady) -> None:
        """After the checkpoint at `to_step`: the record should the process be killed from here on."""
        write_text_atomic(self.run_dir / OPEN, json.dumps(self.record(to_step, steady, False), sort_keys=True) + "\n")

    def close(self, to_step: int, steady, finished: bool) -> tuple[dict, list[dict]]:
        """The final line into segments.jsonl, then the open record gone; (it, every line)."""
        segment = self.record(to_step, steady, finished)
        segments = append_segment(self.run_dir, segment)
        (self.run_dir / OPEN).unlink(missing_ok=True)
        return segment, segments


def recover_abandoned(run_dir: Path) -> dict | None:
    """Append the open record a killed process left behind (marked abandoned) and remove
    it; return that record, or None when there is none. A record whose process got as far
    as its line in segments.jsonl (killed between the two writes) is not counted twice."""
    path = Path(run_dir) / OPEN
    if not path.is_file():
        return None
    try:
        segment = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SegmentsError(f"{path}: not JSON ({err.msg}); delete it (it only records the time "
                            "of a training process that did not end)") from None
    missing = [f for f in FIELDS if not isinstance(segment, dict) or f not in segment]
    if missing:
        raise SegmentsError(f"{path}: lacks {', '.join(missing)}; delete it (it only records the time "
                            "of a training process that did not end)")
    segment = {**segment, "abandoned": True}
    process = segment.get("process")
    if process is None or not any(s.get("process") == process for s in read_segments(run_dir)):
        append_segment(run_dir, segment)
    path.unlink()
    return segment


def untimed(segments: list[dict]) -> list[tuple[int, int]]:
    """The step ranges, up to the last segment's end, that no segment covers: steps a process
    trained and checkpointed without leaving a record (one killed before segment.open.json
    existed, or a deleted line). The summed wall time then leaves their time out."""
    gaps, covered = [], 0
    for segment in sorted(segments, key=lambda s: s["from_step"]):
        if segment["from_step"] > covered:
            gaps.append((covered, int(segment["from_step"])))
        covered = max(covered, int(segment["to_step"]))
    return gaps


def untimed_text(gaps: list[tuple[int, int]]) -> str:
    """E.g. 'steps 0-80,000 have no timing record'."""
    return "steps " + ", ".join(f"{a:,}-{b:,}" for a, b in gaps) + " have no timing record"


def describe(segments: list[dict]) -> str:
    """E.g. '12.5 min in 2 training processes (resumed from checkpoints; the last at 4,205
    run-steps/s after compile)', or '3.5 min (155 run-steps/s after compile)' for one; a
    killed process's segment (abandoned) is named as such, and steps no segment covers too."""
    minutes = f"{sum(s['wall_s'] for s in segments) / 60:.1f} min"
    rate = segments[-1].get("run_steps_per_s_after_first_chunk")
    notes = []
    if len(segments) > 1:
        minutes += f" in {len(segments)} training processes"
        notes.append("resumed from checkpoints")
        if killed := sum(bool(s.get("abandoned")) for s in segments):
            notes.append(f"{killed} killed, counted to {'its' if killed == 1 else 'their'} last checkpoint")
    if rate:
        notes.append(("the last at " if len(segments) > 1 else "") + f"{rate:,.0f} run-steps/s after compile")
    if gaps := untimed(segments):
        notes.append(f"{untimed_text(gaps)}, so this leaves their time out")
    return minutes + (f" ({'; '.join(notes)})" if notes else "")
