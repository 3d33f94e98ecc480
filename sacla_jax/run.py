"""Training driver: run directory, chunked scan, metrics.jsonl, checkpoints, resume.

Run directory layout:
  config.json      the validated Config
  runs.json        one row per run: index, method, beta, seed
  metrics.jsonl    one row per run per log interval
  checkpoints/     orbax checkpoints of the full TrainState (params, optimisers, buffer,
                   env states, keys, step)
  summary.json     written last: the run is finished and is never overwritten silently
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np

from sacla_jax.checkpoint import latest_step, restore_state, save_state, write_json_atomic
from sacla_jax.config import Config, ConfigError
from sacla_jax.trainer import make_train, run_keys, summarize_chunk


class RunDirError(RuntimeError):
    """The run directory cannot be used as asked (exists, finished, or not a run)."""


def prepare_run_dir(out: Path, config: Config | None, resume: bool, overwrite: bool) -> Config:
    """Create or reopen `out`; return the config to train with."""
    out = Path(out)
    config_path = out / "config.json"
    if resume:
        if not config_path.is_file():
            raise RunDirError(f"--resume {out}: no config.json there, so it is not a run directory")
        saved = Config.from_dict(json.loads(config_path.read_text()))
        if (out / "summary.json").is_file() and latest_step(out / "checkpoints") == saved.total_steps:
            raise RunDirError(f"--resume {out}: the run already finished ({saved.total_steps} steps)")
        return saved
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            state = "finished" if (out / "summary.json").is_file() else "existing"
            raise RunDirError(
                f"{out} holds an {state} run; use --resume {out} to continue it, "
                "--overwrite to replace it, or another --out"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(config_path, config.to_dict())
    write_json_atomic(out / "runs.json", config.runs())
    return config


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop rows written after the checkpoint we resume from, so the file stays exact."""
    if not path.is_file():
        return
    kept = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
    path.write_text("".join(line + "\n" for line in kept))


class Progress:
    """One status line: steps/s, ETA, mean episode return and losses."""

    def __init__(self, total: int, start: int, enabled: bool = True):
        self.total, self.start, self.t0, self.enabled = total, start, time.perf_counter(), enabled

    def update(self, step: int, rows: list[dict], num_runs: int) -> None:
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.t0
        rate = (step - self.start) / max(elapsed, 1e-9)
        eta = (self.total - step) / max(rate, 1e-9)
        frac = step / self.total
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        mean = lambda k: np.nanmean([r[k] for r in rows])
        line = (
            f"\r[{bar}] {step}/{self.total} {rate * num_runs:,.0f} run-steps/s "
            f"ETA {_hms(eta)} | return {mean('episode_return'):.1f} "
            f"critic {mean('critic_loss'):.3g} actor {mean('actor_loss'):.3g} "
            f"nlf {mean('nlf_loss'):.3g} wm {mean('wm_loss'):.3g} LV<0 {mean('neg_lie_share'):.2f}"
        )
        print(line, end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled:
            print(file=sys.stderr)


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    seconds = int(seconds)
    return f"{seconds // 3600:d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def _make_eval(config: Config, trainer):
    """(state, step) -> per-run dicts of ROA % on the default grid, or None if disabled."""
    if not config.eval_estimators:
        return None
    from sacla_jax.roa import make_training_eval

    fn = make_training_eval(config, trainer.env.unwrapped, trainer.nets, config.eval_estimators)

    def evaluate(state, step: int) -> list[dict]:
        key = jax.random.fold_in(jax.random.PRNGKey(config.seed_offset), step)
        host = jax.device_get(fn(state.runs.learner.params, key))
        return [{k: float(v[r]) for k, v in host.items()} for r in range(config.num_runs)]

    return evaluate


def train(
    config: Config | None,
    out: Path,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    log=print,
) -> dict:
    """Train every run of `config` into `out`; returns the summary."""
    if config is None and not resume:
        raise ConfigError("config: give a configuration, or resume an existing run")
    out = Path(out)
    config = prepare_run_dir(out, config, resume, overwrite)
    write_json_atomic(out / "config.json", config.to_dict())
    jax.config.update("jax_default_matmul_precision", config.matmul_precision)

    trainer = make_train(config)
    state = trainer.init(run_keys(config))
    step = 0
    if resume and latest_step(out / "checkpoints") is not None:
        state, step = restore_state(out / "checkpoints", state)
        _truncate_metrics(out / "metrics.jsonl", step)
        log(f"resumed {out} at step {step}")
    runs = config.runs()
    log(
        f"training {len(runs)} run(s) on {config.env} for {config.total_steps} steps "
        f"({', '.join(config.methods)} x {config.seeds} seed(s)) on {jax.devices()[0].platform}; "
        "compiling the training step first (tens of seconds on a CPU)..."
    )
    evaluate = _make_eval(config, trainer)
    bar = Progress(config.total_steps, step, progress)
    t_start = time.perf_counter()
    compile_s, rows = None, []
    metrics_file = (out / "metrics.jsonl").open("a")
    try:
        while step < config.total_steps:
            n = min(config.log_every, config.total_steps - step)
            t0 = time.perf_counter()
            state, metrics = trainer.run_chunk(state, n)
            rows = summarize_chunk(metrics, step + n >= config.learning_starts, len(runs))
            if compile_s is None:
                compile_s = time.perf_counter() - t0
            step += n
            if evaluate is not None and (step % config.eval_every < n or step == config.total_steps):
                for row, roa in zip(rows, evaluate(state, step), strict=True):
                    row.update(roa)
            for info, row in zip(runs, rows, strict=True):
                metrics_file.write(json.dumps({"step": step, **info, **row}) + "\n")
            metrics_file.flush()
            bar.update(step, rows, len(runs))
            if step % config.checkpoint_every < n or step == config.total_steps:
                save_state(out / "checkpoints", step, state)
    finally:
        metrics_file.close()
        bar.close()
    wall = time.perf_counter() - t_start
    summary = {
        "steps": step,
        "runs": len(runs),
        "wall_s": wall,
        "first_chunk_s": compile_s,
        "final": [{**info, **row} for info, row in zip(runs, rows, strict=True)],
    }
    write_json_atomic(out / "summary.json", summary)
    log(f"done: {step} steps x {len(runs)} run(s) in {_hms(wall)}; run directory {out}")
    return summary
