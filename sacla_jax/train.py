"""Training driver: a run directory (rundir/layout.py) trained in chunks of the compiled
scan, with metrics.jsonl, checkpoints, resume, in-training evaluation and a clean stop on
SIGINT / SIGTERM.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import queue
import signal
import threading
import time
from pathlib import Path

import jax
import numpy as np

from sacla_jax import settings
from sacla_jax.core.config import Config, ConfigError, run_hyperparams
from sacla_jax.core.trainer import HEALTH_QUANTITIES, make_train, run_keys, summarize_chunk
from sacla_jax.eval.roa import make_training_eval
from sacla_jax.progress import Progress, hms, method_table, print_table
from sacla_jax.rundir.checkpoint import Checkpointer, hyperparams_fill, latest_step, restore_state
from sacla_jax.rundir.files import write_json_atomic
from sacla_jax.rundir.layout import RunDirError, create_run_dir, prepare_run_dir, truncate_metrics
from sacla_jax.rundir.lock import hold
from sacla_jax.rundir.segments import (
    SegmentClock,
    SegmentsError,
    describe,
    read_segments,
    recover_abandoned,
    untimed,
)


def _mark_failures(rows: list[dict], state) -> None:
    """Flag runs whose losses or observations went non-finite (trainer.Health)."""
    health = jax.device_get(state.runs.health)
    for r, row in enumerate(rows):
        row["failed"] = bool(health.failed[r])
        if row["failed"]:
            row["failed_step"] = int(health.step[r])
            row["failed_quantity"] = HEALTH_QUANTITIES[int(health.quantity[r])]


@functools.lru_cache(maxsize=8)
def _make_eval(config: Config, trainer):
    """(state, step) -> per-run dicts of ROA % on the default grid, or None if disabled.
    Cached like the trainer, so the same config compiles its evaluation once."""
    if not config.eval_estimators:
        return None
    fn = make_training_eval(config, trainer.env.unwrapped, trainer.nets, config.eval_estimators)

    def evaluate(state, step: int) -> list[dict]:
        # not from seed_offset: each run's draws depend on its seed and the step only
        # (roa.run_eval_keys), so runs trained in separate programs evaluate as in one
        key = jax.random.fold_in(jax.random.PRNGKey(0), step)
        host = jax.device_get(fn(state.runs.learner.params, key))
        return [{k: float(v[r]) for k, v in host.items()} for r in range(config.num_runs)]

    return evaluate


class _StopFlag:
    """SIGINT or SIGTERM sets it; the loop finishes the chunk in flight, checkpoints and
    stops. SIGTERM is what `timeout`, `docker stop` and batch schedulers (SLURM before its
    kill) send, so a job that runs out of time keeps its last chunk."""

    def __init__(self):
        self.set = False
        self._previous = None

    def __enter__(self):
        def handler(signum, frame):
            if self.set:  # a second Ctrl-C: stop now
                raise KeyboardInterrupt
            self.set = True

        try:
            self._previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        except ValueError:  # not the main thread: no handler, signals behave as usual
            self._previous = None
        return self

    def __exit__(self, *exc):
        for sig, previous in (self._previous or {}).items():
            signal.signal(sig, previous)


class _TensorBoard:
    """Optional event files next to metrics.jsonl, one folder (tag set) per run."""

    def __init__(self, out: Path, runs: list[dict], enabled: bool):
        self.writers = []
        if not enabled:
            return
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            raise ConfigError("tensorboard: tensorboardX is not installed (pip install tensorboardX)") \
                from None
        for info in runs:
            name = f"run{info['run']:03d}_{info['method'].replace(':', '')}_seed{info['seed']}"
            self.writers.append(SummaryWriter(str(out / "tensorboard" / name)))

    def write(self, step: int, rows: list[dict]) -> None:
        for writer, row in zip(self.writers, rows, strict=False):
            for key, value in row.items():
                if isinstance(value, float) and math.isfinite(value):
                    writer.add_scalar(key, value, step)

    def close(self) -> None:
        for writer in self.writers:
            writer.close()


def _initial_state(config: Config, trainer, out: Path, resume: bool, log):
    """(state, step): a fresh state, or the latest checkpoint's when resuming."""
    state = trainer.init(run_keys(config))
    step = 0
    if resume and latest_step(out / "checkpoints") is not None:
        restored, step = restore_state(out / "checkpoints", state, num_runs=config.num_runs,
                                       fill=hyperparams_fill(run_hyperparams(config)))
        # Back onto the devices, laid out exactly like a fresh state (runs axis sharded).
        state = jax.device_put(restored, jax.tree_util.tree_map(lambda x: x.sharding, state))
        truncate_metrics(out / "metrics.jsonl", step, log)
        log(f"resumed {out} at step {step}")
    elif resume:
        # Stopped before its first checkpoint: start over, and drop the rows of that attempt
        # so metrics.jsonl does not hold two of each step.
        truncate_metrics(out / "metrics.jsonl", 0, log)
        log(f"{out} has no checkpoint yet: training it from step 0")
    return state, step


def _summary(runs: list, rows: list, step: int, segments: list, log) -> dict:
    """summary.json's content; logs each run whose training failed (a non-finite quantity)."""
    failed = [
        {"run": info["run"], "method": info["method"], "seed": info["seed"], "step": row["failed_step"],
         "quantity": row["failed_quantity"]}
        for info, row in zip(runs, rows, strict=False) if row.get("failed")
    ]
    for f in failed:
        log(f"run {f['run']} ({f['method']}, seed {f['seed']}) FAILED: {f['quantity']} became "
            f"non-finite at step {f['step']}; its updates stopped there")
    return {
        "failed_runs": failed,
        "steps": step,
        "runs": len(runs),
        # every training process of this run directory, resumes and redone work included
        "wall_s": float(sum(s["wall_s"] for s in segments)),
        "segments": segments,
        "final": [{**info, **row} for info, row in zip(runs, rows, strict=False)],
    }


@dataclasses.dataclass(frozen=True)
class TrainOptions:
    """How `train` runs, apart from what it trains (the Config)."""

    resume: bool = False
    overwrite: bool = False
    progress: bool = True  # the live line (terminal) or plain progress lines (log file)
    progress_interval: float = 2.0  # seconds between plain progress lines in a log file
    tensorboard: bool = False
    summary_table: bool = False  # the per-method table at the end, on stdout (the command line shows it)


def train(config: Config | None, out: Path, options: TrainOptions = TrainOptions(), log=print, **flags) -> dict:
    """Train every run of `config` into `out`; returns the summary (with "interrupted":
    True when a signal stopped it at a checkpoint). `flags` set TrainOptions fields by name."""
    options = dataclasses.replace(options, **flags) if flags else options
    if config is None and not options.resume:
        raise ConfigError("config: give a configuration, or resume an existing run")
    out = Path(out)
    with hold(out, RunDirError):  # before any check: a second trainer must not even truncate metrics
        return _train_locked(config, out, options, log)


def _recover(out: Path, log) -> None:
    """Before resuming: read the timing log now (a corrupt one must stop the run before, not
    after, training) and put a killed process's time on record."""
    try:
        read_segments(out)
        abandoned = recover_abandoned(out)  # a killed process's time, up to its last checkpoint
    except SegmentsError as err:
        raise RunDirError(str(err)) from None
    if abandoned:
        log(f"an earlier training process ended without closing its record (killed?): "
            f"{abandoned['wall_s'] / 60:.1f} min from step {abandoned['from_step']} to its last "
            f"checkpoint, {abandoned['to_step']}, are on record as abandoned")


def _train_locked(config, out: Path, options: TrainOptions, log) -> dict:
    config = prepare_run_dir(out, config, options.resume, options.overwrite)
    if options.resume:
        _recover(out, log)
    settings.enable_compile_cache()
    jax.config.update("jax_default_matmul_precision", config.matmul_precision)

    trainer = make_train(config)
    log(check_memory(config, trainer))  # refuses before anything is written or replaced
    if not options.resume:
        create_run_dir(out, config)
    state, step = _initial_state(config, trainer, out, options.resume, log)
    runs = config.runs()
    log(f"training {len(runs)} run(s) on {config.env} for {config.total_steps} steps "
        f"({', '.join(config.methods)} x {config.seeds} seed(s)) on {trainer.mesh.devices.size} "
        f"{jax.devices()[0].platform} device(s)"
        + (f", XLA options {dict(trainer.compiler_options)}" if trainer.compiler_options else "")
        + "; the training step compiles first"
        + (" (tens of seconds on a CPU)" if jax.devices()[0].platform == "cpu" else ""))
    clock = SegmentClock(out, step, len(runs), trainer.mesh.devices.flatten())
    with _StopFlag() as stop:
        step, rows, steady = _Loop(config, trainer, out, runs, options, stop, clock.checkpointed).run(state, step)
    segment, segments = clock.close(step, steady, step >= config.total_steps)
    summary = _summary(runs, rows, step, segments, log)
    if step < config.total_steps:
        log(f"interrupted at step {step} ({_segment_line(segment)}): checkpoint saved; "
            f"continue with --resume {out}")
        return {**summary, "interrupted": True}
    write_json_atomic(out / "summary.json", summary)
    if options.summary_table:
        print_table(method_table(rows, runs, summary["wall_s"], segment["run_steps_per_s_after_first_chunk"]))
    log(f"done: {step} steps x {len(runs)} run(s) in {hms(segment['wall_s'])} ({_segment_line(segment)}"
        + (f"; {describe(segments)} in all" if len(segments) > 1 or untimed(segments) else "")
        + f"); run directory {out}")
    return summary


def _segment_line(segment: dict) -> str:
    rate = segment["run_steps_per_s_after_first_chunk"]
    done = segment["to_step"] - segment["from_step"]
    return f"{done} steps in {hms(segment['wall_s'])}" + (f", {rate:,.0f} run-steps/s after compile" if rate else "")


def sub_chunk_steps(log_every: int) -> int:
    """Steps per call of the compiled scan: the largest divisor of log_every up to a
    hundredth of it (at least 2 where log_every allows), so that progress can be shown
    within a log interval, from every finished call, without a host callback in the scan."""
    cap = max(2, log_every // 100)
    return max(d for d in range(1, min(cap, log_every) + 1) if log_every % d == 0)


class _Loop:
    """The chunked training loop of one process: log intervals of sub-chunks, the rows of
    metrics.jsonl, evaluations, checkpoints, the progress display and a stop signal."""

    def __init__(self, config: Config, trainer, out: Path, runs: list, options: TrainOptions, stop, checkpointed):
        self.config, self.trainer, self.out, self.runs, self.stop = config, trainer, out, runs, stop
        self.checkpointed = checkpointed  # (step, steady so far) once a checkpoint's files are complete
        self.options = options
        self.evaluate = _make_eval(config, trainer)
        self.sub = sub_chunk_steps(config.log_every)
        self.first = None  # (step, time) when the first call had finished: compilation behind it

    def run(self, state, step: int):
        """Until done or stopped; returns (step, last rows, steady), steady = (steps, seconds)
        after the first call of the scan, whose time holds the compilation."""
        config = self.config
        bar = Progress(config.total_steps, step, len(self.runs), self.options.progress,
                       interval=self.options.progress_interval)
        board = _TensorBoard(self.out, self.runs, self.options.tensorboard)
        rows = []
        metrics_file = (self.out / "metrics.jsonl").open("a")
        try:
            with Checkpointer(self.out / "checkpoints", config.num_runs) as ckpt:
                while step < config.total_steps:
                    n = min(config.log_every, config.total_steps - step)
                    state, rows = self._interval(state, step, n, bar)
                    step += n
                    _mark_failures(rows, state)
                    if self.evaluate is not None and (step % config.eval_every < n or step == config.total_steps):
                        bar.set_phase("evaluating")
                        for row, roa in zip(rows, self.evaluate(state, step), strict=True):
                            row.update(roa)
                        bar.set_phase("training")
                    # the interval's rows in one write: a kill leaves at most one row cut short
                    metrics_file.write("".join(json.dumps({"step": step, **info, **row}) + "\n"
                                               for info, row in zip(self.runs, rows, strict=True)))
                    metrics_file.flush()
                    board.write(step, rows)
                    bar.set_return(float(np.nanmean([row["episode_return"] for row in rows])))
                    if step % config.checkpoint_every < n or step == config.total_steps or self.stop.set:
                        steady = self._steady(step)
                        ckpt.save(step, state, on_written=lambda s=step, t=steady: self.checkpointed(s, t))
                    if self.stop.set:
                        break
        finally:
            metrics_file.close()
            board.close()
            bar.close()
        return step, rows, self._steady(step)

    def _interval(self, state, step: int, n: int, bar):
        """One log interval of n steps as calls of `self.sub` steps (the last may be shorter),
        queued as fast as JAX takes them; the progress display follows each call as it ends."""
        metrics, done = [], step
        with _Watcher(bar, self._first_done) as watcher:
            while done < step + n:
                k = min(self.sub, step + n - done)
                state, m = self.trainer.run_chunk(state, k)
                done += k
                metrics.append(m)
                watcher.follow(m, done)
            joined = jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *metrics)
        # chunk step i learns when step + i + 1 >= learning_starts (trainer.make_run_step)
        return state, summarize_chunk(joined, self.config.learning_starts - 1 - step, len(self.runs))

    def _first_done(self, step: int) -> None:
        if self.first is None:
            self.first = (step, time.perf_counter())

    def _steady(self, step: int):
        if self.first is None or step <= self.first[0]:
            return None
        return step - self.first[0], time.perf_counter() - self.first[1]


class _Watcher:
    """Reports each queued call of the scan to the progress display as it finishes: a thread
    waits on the calls' outputs in order (no host callback inside the compiled step)."""

    def __init__(self, bar, first_done, poll_s: float = 0.05):
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, args=(bar, first_done, poll_s), daemon=True)

    def follow(self, metrics, end_step: int) -> None:
        self._queue.put((jax.tree_util.tree_leaves(metrics)[0], end_step))

    def _watch(self, bar, first_done, poll_s):
        while (item := self._queue.get()) is not None:
            leaf, end = item
            while not leaf.is_ready():
                if self._stop.wait(poll_s):
                    return
            first_done(end)
            bar.done(end)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        if exc[0] is not None:
            self._stop.set()
        self._queue.put(None)
        self._thread.join()


def planned_memory_bytes(config: Config, trainer) -> int:
    """Bytes of the training state (buffers dominate), from its shapes."""
    shapes = jax.eval_shape(trainer.init, run_keys(config))
    return int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(shapes)))


def available_memory_bytes() -> int | None:
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        limit = stats.get("bytes_limit")
        return None if limit is None else int(limit) * len(jax.devices())
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(config: Config, trainer) -> str:
    """The planned state size; refuse (ConfigError) a run that will not fit."""
    need = planned_memory_bytes(config, trainer)
    have = available_memory_bytes()
    # The chunk holds input and output states while it runs (donation frees one after),
    # and a checkpoint takes a host copy while its files are written.
    if have is not None and 3 * need > have:
        per_run = need / trainer.num_padded
        fits = max(0, int(have / 3 / per_run))
        raise ConfigError(
            f"memory: {trainer.num_padded} run(s) need about {3 * need / 2**30:.1f} GiB (state "
            f"{need / 2**30:.1f} GiB, buffer capacity {config.buffer_capacity} per run) but "
            f"{have / 2**30:.1f} GiB is available; lower buffer_size (--set buffer_size=N), or "
            f"train at most {fits} run(s) per program"
        )
    return f"planned training state: {need / 2**20:,.0f} MiB for {trainer.num_padded} run(s)"
