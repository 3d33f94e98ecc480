"""`python -m experiments.parts`: the paper grid trained in parts, one session at a time.

On a 2-core CPU the 5-seed Fetch grid takes about 14 h in one program, more than a session,
and a run directory lives only as long as its machine. One part (one seed of two methods)
trains to the full length in about 1:45-2:30 h. A run's keys depend only on its seed, so the
parts are the very runs the one program would train, and `sacla-jax merge` joins them.

  python -m experiments.parts status --env fetch_reach   # every part: archived, training, new
  python -m experiments.parts next --env fetch_reach     # the command the next part needs
  python -m experiments.parts next --env fetch_reach --start  # run it detached (setsid, nice)
  python -m experiments.parts next --env fetch_reach --start --chain  # and every part after it
  python -m experiments.parts stop --env fetch_reach     # SIGINT: the trainer checkpoints and exits
  python -m experiments.parts archive runs/parts/fetch_reach/a0
  python -m experiments.parts merge --env fetch_reach runs/fetch_reach-parts
  python -m experiments.parts report --env fetch_reach   # once all are archived: merge, plot, report
  python -m experiments.parts report --env fetch_reach --so-far   # the same for the seeds done so far

A part trains into runs/parts/ENV/NAME (NAME = method-group letter + seed: a0 is the first
two methods with seed 0). Once trained and evaluated, `archive` checks its config against
the grid's and copies its small files into experiments/results/parts/ENV/NAME, which git
keeps: roa_points.npz without its per-point state arrays, which no figure reads and which
are three quarters of it. `merge` joins the archived parts of the seeds every method group
has finished into one run directory, for `sacla-jax plot` and `experiments.paper
--report-only`; `report` does all three once every part is archived, and the chain runs it
as its last step. `report --so-far` does them for the seeds done so far, into files of their
own (ENV_parts_Nseeds.md), which the full grid's report never replaces.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from string import ascii_lowercase

from experiments.paper import grid_config

HERE = Path(__file__).parent
ARCHIVE = HERE / "results" / "parts"
RUNS = HERE.parent / "runs" / "parts"  # the repository's, from whichever folder it is called
COPIED = ("config.json", "runs.json", "metrics.jsonl", "summary.json")  # and roa.json, rewritten
# 16-d states per point and run: diagnostics (evaluate keeps them), not read by any figure
STATE_ARRAYS = ("true_next", "true_start", "wm_mean", "wm_std")
METHODS_PER_PART = 2
POLL_S = 30.0  # how often a chain looks whether a part another process runs has ended


@dataclasses.dataclass(frozen=True)
class Part:
    name: str
    seed: int
    config: object  # sacla_jax.config.Config: the grid's, with this part's methods and seed

    @property
    def methods(self) -> tuple[str, ...]:
        return self.config.methods


def plan(grid) -> list[Part]:
    """The parts of the grid `grid` (a Config), seed by seed: a0, b0, a1, b1, ... for its
    methods in groups of two."""
    groups = [grid.methods[i:i + METHODS_PER_PART] for i in range(0, len(grid.methods), METHODS_PER_PART)]
    return [Part(f"{letter}{seed}", seed, dataclasses.replace(grid, methods=group, seeds=1, seed_offset=seed))
            for seed in range(grid.seed_offset, grid.seed_offset + grid.seeds)
            for letter, group in zip(ascii_lowercase, groups, strict=False)]


def paper_parts(env: str, steps: int | None = None) -> list[Part]:
    """The parts of the paper grid of experiments/configs/ENV.json."""
    return plan(grid_config(env, steps))


def check_part(run: Path, part: Part) -> None:
    """ConfigError naming the field when `run` was not trained with `part`'s config: merge
    would refuse it only sessions later, once every part is done."""
    from sacla_jax.checkpoint import read_json
    from sacla_jax.config import Config, ConfigError

    theirs = Config.from_dict(read_json(run / "config.json", ConfigError, "RUN: ")).to_dict()
    for name, want in part.config.to_dict().items():
        if theirs.get(name) != want:
            raise ConfigError(f"{name}: {run / 'config.json'} has {theirs.get(name)!r}, part {part.name} of "
                              f"the {part.config.env} grid needs {want!r}; train it with `parts next`")


def find_part(run: Path, parts: list[Part]) -> Part:
    """The part `run` holds, known by its methods and seed."""
    from sacla_jax.checkpoint import read_json
    from sacla_jax.config import ConfigError

    raw = read_json(run / "config.json", ConfigError, "RUN: ")
    for part in parts:
        if tuple(raw.get("methods", ())) == part.methods and raw.get("seed_offset") == part.seed \
                and raw.get("seeds") == 1:
            return part
    raise ConfigError(f"RUN: {run} (methods {raw.get('methods')}, seeds {raw.get('seeds')} from "
                      f"{raw.get('seed_offset')}) is none of the parts: {', '.join(p.name for p in parts)}")


def state(part: Part, runs: Path = RUNS, archive: Path = ARCHIVE) -> tuple[str, str]:
    """(state, detail): archived, archive (evaluated), evaluate (trained), running (a live
    process holds its train or evaluate lock), training (resumable) or new."""
    from sacla_jax.checkpoint import latest_step, points_mismatch, read_json
    from sacla_jax.config import ConfigError
    from sacla_jax.run_lock import describe_holder, holder

    env = part.config.env
    if (archive / env / part.name / "roa.json").is_file():
        return "archived", str(archive / env / part.name)
    run = runs / env / part.name
    busy = [found for role in ("train", "evaluate") if (found := holder(run, role)) is not None]
    if busy:  # before config.json: a new trainer compiles before writing it
        if (run / "config.json").is_file():
            check_part(run, part)
        trainer = holder(run, "train")  # no pace while evaluated: its checkpoints' times say nothing
        return "running", (f"{run}: {', '.join(map(describe_holder, busy))} "
                           f"(checkpoint {latest_step(run / 'checkpoints') or 0:,}"
                           f"{pace(run, part, started_at(trainer)) if trainer else ''})")
    if not (run / "config.json").is_file():
        return "new", str(run)
    check_part(run, part)
    if (run / "summary.json").is_file():
        roa = read_json(run / "roa.json", ConfigError, "RUN: ") if (run / "roa.json").is_file() else {}
        # an evaluation stopped between its two files is evaluated again, not archived
        evaluated = roa.get("step") == part.config.total_steps and points_mismatch(run, roa) is None
        return ("archive" if evaluated else "evaluate"), str(run)
    step = latest_step(run / "checkpoints") or 0
    return "training", f"{run} (checkpoint {step:,} of {part.config.total_steps:,})"


def pace(run: Path, part: Part, since: float = 0.0) -> str:
    """', 45 steps/s, about 1:33 h left' from when the last two checkpoints written at or
    after `since` (the trainer's start: a stop and resume between two checkpoints would
    count the time between processes) were written; '' while fewer exist."""
    written = sorted((int(p.name), p.stat().st_mtime) for p in (run / "checkpoints").glob("*")
                     if p.name.isdigit() and p.stat().st_mtime >= since)
    if len(written) < 2 or written[-1][1] <= written[-2][1]:
        return ""
    (s0, t0), (s1, t1) = written[-2:]
    rate = (s1 - s0) / (t1 - t0)
    return f", {rate:.0f} steps/s, about {_clock(max(part.config.total_steps - s1, 0) / rate)} left"


def _clock(seconds: float) -> str:
    """'1:33 h', to the nearest minute."""
    minutes = round(seconds / 60)
    return f"{minutes // 60}:{minutes % 60:02d} h"


def started_at(lock: dict) -> float:
    """A lock's start time in seconds since the epoch (it is written to the second, so one
    second earlier); 0 when it has none or an unreadable one, which counts every checkpoint."""
    import calendar

    from sacla_jax.run_lock import STARTED_FORMAT

    try:
        return calendar.timegm(time.strptime(lock["started"], STARTED_FORMAT)) - 1.0
    except (KeyError, TypeError, ValueError):
        return 0.0


def command(part: Part, what: str, runs: Path = RUNS, archive: Path = ARCHIVE) -> list[str]:
    """The command that takes `part` on from state `what`. A new part gets the flags of its
    methods and seed, and --set for every field where the grid differs from the env preset."""
    from sacla_jax.config import preset

    run = str(runs / part.config.env / part.name)
    exe = [sys.executable, "-m", "sacla_jax"]
    if what == "new":
        cfg = part.config
        flags = {"methods": cfg.methods, "seeds": 1, "seed_offset": cfg.seed_offset, "total_steps": cfg.total_steps}
        base, want = preset(cfg.env, **flags).to_dict(), cfg.to_dict()
        sets = [f"{k}={json.dumps(v)}" for k, v in want.items() if v != base[k]]
        return exe + ["train", "--env", cfg.env, "--methods", ",".join(cfg.methods), "--seeds", "1",
                      "--seed-offset", str(cfg.seed_offset), "--steps", str(cfg.total_steps), "--out", run,
                      *[arg for item in sets for arg in ("--set", item)], "--no-progress"]
    if what == "training":
        return exe + ["train", "--resume", run, "--no-progress"]
    if what == "evaluate":
        return exe + ["evaluate", run]
    if what == "archive":
        return [sys.executable, "-m", "experiments.parts", "archive", run, "--env", part.config.env,
                "--archive", str(archive)]
    raise ValueError(f"{part.name} is {what}: nothing to run")


def archive_part(run: Path, parts: list[Part], archive: Path = ARCHIVE) -> Path:
    """Copy the finished, evaluated `run`'s small files into the archive; return where."""
    from sacla_jax.config import ConfigError
    from sacla_jax.run_lock import hold

    run = Path(run)
    with hold(run, ConfigError, role="evaluate", what="archive"):  # no evaluation replaces the files meanwhile
        return _archive_locked(run, parts, archive)


def _archive_locked(run: Path, parts: list[Part], archive: Path) -> Path:
    import io

    import numpy as np

    from sacla_jax.checkpoint import file_sha256, points_mismatch, read_json, write_json_atomic, write_npz_atomic
    from sacla_jax.config import ConfigError

    part = find_part(run, parts)
    check_part(run, part)
    for name in COPIED + ("roa.json", "roa_points.npz"):
        if not (run / name).is_file():
            raise ConfigError(f"RUN: {run} has no {name}: archive a part once it is trained and evaluated")
    roa = read_json(run / "roa.json", ConfigError, "RUN: ")
    points = (run / "roa_points.npz").read_bytes()  # read once: what is checked is what is kept
    if why := points_mismatch(run, roa, points):
        raise ConfigError(f"RUN: {why}")
    if roa.get("step") != part.config.total_steps:
        raise ConfigError(f"roa.json: {run} was evaluated at step {roa.get('step')}, not at the end "
                          f"({part.config.total_steps}); run `sacla-jax evaluate {run}`")
    _check_like_archived(run, roa, part, archive)
    dest = archive / part.config.env / part.name
    if (dest / "roa.json").is_file():
        raise ConfigError(f"RUN: part {part.name} is archived already, in {dest}; remove that folder to replace it")
    dest.mkdir(parents=True, exist_ok=True)
    with np.load(io.BytesIO(points)) as data:
        slim = {k: data[k] for k in data.files
                if not any(k == s or k.startswith(s + "_") for s in STATE_ARRAYS)}
    write_npz_atomic(dest / "roa_points.npz", slim)
    for name in COPIED:
        (dest / name).write_bytes((run / name).read_bytes())
    # roa.json last, naming the slim npz: its presence marks the part archived
    write_json_atomic(dest / "roa.json", {**roa, "points_sha256": file_sha256(dest / "roa_points.npz")})
    return dest


def _check_like_archived(run: Path, roa: dict, part: Part, archive: Path) -> None:
    """The evaluation settings of `run` are those of the parts archived before it, which
    merge needs: an odd one is refused now rather than at the merge, sessions later."""
    from sacla_jax.checkpoint import read_json
    from sacla_jax.config import ConfigError
    from sacla_jax.merge import ROA_OWN

    # one archived part is enough: each was checked against the ones before it
    other = next(iter(sorted((archive / part.config.env).glob("*/roa.json"))), None)
    if other is None:
        return
    theirs = read_json(other, ConfigError, "archive: ")
    for name in sorted((set(roa) | set(theirs)) - set(ROA_OWN)):
        if roa.get(name) != theirs.get(name):
            raise ConfigError(f"roa.json {name}: {run} has {roa.get(name)!r}, the archived {other.parent} "
                              f"{theirs.get(name)!r}; evaluate every part with the same settings")


def failed_runs(run: Path) -> list[dict]:
    """summary.json's failed runs (a non-finite quantity in training) of `run`."""
    from sacla_jax.checkpoint import read_json
    from sacla_jax.config import ConfigError

    return read_json(Path(run) / "summary.json", ConfigError, "RUN: ").get("failed_runs") or []


def complete_seeds(parts: list[Part], archive: Path = ARCHIVE) -> list[Part]:
    """The archived parts of the leading seeds whose every method group is archived."""
    done = []
    for seed in dict.fromkeys(p.seed for p in parts):
        group = [p for p in parts if p.seed == seed]
        if not all((archive / p.config.env / p.name / "roa.json").is_file() for p in group):
            break  # merge needs one contiguous range of seeds
        done += group
    return done


def time_left(parts: list[Part], states: list[str], runs: Path = RUNS, archive: Path = ARCHIVE) -> str:
    """'about 13:05 h of training left for 7 parts, at the 2:14 h (median) of the 3 archived
    parts with their whole time on record'; '' when no archived part has it, or none is left."""
    import statistics

    from sacla_jax.checkpoint import latest_step, read_json
    from sacla_jax.config import ConfigError
    from sacla_jax.segments import untimed

    hours = []
    for part, what in zip(parts, states, strict=True):
        if what == "archived":
            summary = read_json(archive / part.config.env / part.name / "summary.json", ConfigError, "archive: ")
            if summary.get("segments") and not untimed(summary["segments"]):
                hours.append(summary["wall_s"] / 3600)
    left = [(part, what) for part, what in zip(parts, states, strict=True) if what != "archived"]
    if not hours or not left:
        return ""
    per_part = statistics.median(hours)
    todo = 0.0  # parts of a part still to train; an evaluated one trains no more
    for part, what in left:
        if what in ("new", "training", "running"):
            done = latest_step(runs / part.config.env / part.name / "checkpoints") or 0
            todo += max(part.config.total_steps - done, 0) / part.config.total_steps
    return (f"about {_clock(todo * per_part * 3600)} of training left for {len(left)} part{'s' * (len(left) > 1)}, "
            f"at the {_clock(per_part * 3600)} (median) of the {len(hours)} archived part{'s' * (len(hours) > 1)} "
            "with their whole time on record")


def _start_detached(argv: list[str], log: Path) -> int:
    """Start `argv` in its own session at nice 19, output to `log`; return its pid."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("ab") as out, open(os.devnull, "rb") as devnull:
        proc = subprocess.Popen(["nice", "-n", "19", *argv], stdout=out, stderr=subprocess.STDOUT,
                                stdin=devnull, start_new_session=True)
    return proc.pid


def _status(args, parts: list[Part]) -> None:
    from sacla_jax.run_lock import describe_holder, holder

    found = holder(args.runs / args.env, "chain")
    if found is not None:
        print(f"chain: {describe_holder(found)} takes the parts on, log {args.runs / args.env / 'chain.log'}")
    states = []
    for part in parts:
        what, detail = state(part, args.runs, args.archive)
        states.append(what)
        print(f"{part.name:<4} {','.join(part.methods):<22} seed {part.seed}  {what:<9} {detail}")
    done = complete_seeds(parts, args.archive)
    archived = states.count("archived")
    print(f"{archived} of {len(parts)} parts archived, {len(done)} of them in full seeds; "
          f"`merge` joins seeds {sorted({p.seed for p in done}) or 'none yet'}")
    if left := time_left(parts, states, args.runs, args.archive):
        print(left)
    if found is None and any(what not in ("archived", "running") for what in states):
        # a chain ends with the session that started it, so the next one finds none
        print(f"no chain runs: `make part ENV={args.env}` (`next --start --chain`) takes the parts on "
              "from their last checkpoints")


def pending(args, parts: list[Part]) -> tuple[Part | None, str | None, str | None]:
    """The first part not archived yet, its state and detail; Nones once all are."""
    states = ((p, *state(p, args.runs, args.archive)) for p in parts)
    return next(((p, w, d) for p, w, d in states if w != "archived"), (None, None, None))


def steps(part: Part, what: str, args) -> list[list[str]]:
    """The commands that take `part` on from `what`: an evaluation is archived at once."""
    first = command(part, what, args.runs, args.archive)
    return [first, command(part, "archive", args.runs, args.archive)] if what == "evaluate" else [first]


def _next(args, parts: list[Part]) -> None:
    from sacla_jax.run_lock import describe_holder, holder

    if (chain := holder(args.runs / args.env, "chain")) is not None:
        print(f"a chain takes the parts on: {describe_holder(chain)}, log {args.runs / args.env / 'chain.log'}")
        return
    if args.chain:
        argv = [sys.executable, "-m", "experiments.parts", "chain", "--env", args.env, "--runs", str(args.runs),
                "--archive", str(args.archive)]
        print(shlex.join(argv))
        if args.start:
            log = args.runs / args.env / "chain.log"
            print(f"started as process {_start_detached(argv, log)}, output in {log} (each part's in NAME.log)")
        return
    part, what, detail = pending(args, parts)
    if part is None:
        print(f"every part is archived: python -m experiments.parts report --env {args.env}")
        return
    print(f"part {part.name} ({', '.join(part.methods)}, seed {part.seed}) is {what}: {detail}")
    if what == "running":
        return  # one part at a time: two would share the same cores
    argvs = steps(part, what, args)
    argv = argvs[0] if len(argvs) == 1 else ["bash", "-c", " && ".join(map(shlex.join, argvs))]
    print(shlex.join(argv))
    if args.start:
        log = args.runs / args.env / f"{part.name}.log"
        print(f"started as process {_start_detached(argv, log)}, output in {log}")


def chain(args, parts: list[Part], run=subprocess.run) -> int:
    """Take the parts on, step after step (train, evaluate, archive, the next part), until all
    are archived, and then the report; 0 then. A part that another process trains or
    evaluates is waited for. It stops (1) after a step that fails, a training that ends
    unfinished (`stop`, a crash), or a SIGINT/SIGTERM to this process, which lets the step
    in flight end first: the trainer gets its own SIGINT from `stop` and checkpoints.
    Every step's output goes to its part's NAME.log. `run` runs a step (tests pass a fake)."""
    import signal

    from sacla_jax.config import ConfigError
    from sacla_jax.run_lock import hold

    stopping = []
    before = {sig: signal.signal(sig, lambda *_: stopping.append(True)) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with hold(args.runs / args.env, ConfigError, role="chain"):
            return _chain_steps(args, parts, run, stopping)
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def _chain_steps(args, parts: list[Part], run, stopping: list) -> int:
    import time

    say = lambda text: print(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {text}", flush=True)
    while not stopping:
        part, what, detail = pending(args, parts)
        if part is None:
            argv = [sys.executable, "-m", "experiments.parts", "report", "--env", args.env, "--runs",
                    str(args.runs), "--archive", str(args.archive)]
            say(f"every part is archived; the report: {shlex.join(argv)}")
            with (args.runs / args.env / "report.log").open("ab") as out:
                code = run(argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL).returncode
            say("the report is written" if code == 0 else
                f"the report ended with exit status {code} (see report.log): run `parts report` again")
            return 0 if code == 0 else 1
        if what == "running":  # a process this chain did not start (an earlier chain's, say)
            say(f"part {part.name} is running in another process ({detail}): waiting for it to end")
            while not stopping and state(part, args.runs, args.archive)[0] == "running":
                time.sleep(POLL_S)
            continue
        for argv in steps(part, what, args):
            say(f"part {part.name} ({what}): {shlex.join(argv)}")
            log = args.runs / args.env / f"{part.name}.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            with log.open("ab") as out:
                code = run(argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL).returncode
            if code != 0:
                say(f"part {part.name}: the step ended with exit status {code} (see {log}): the chain stops")
                return 1
        if what in ("new", "training") and state(part, args.runs, args.archive)[0] == "training":
            say(f"part {part.name}: training stopped before its end (checkpointed): the chain stops")
            return 1
    say("stopped by a signal, after the step in flight: `next --start --chain` goes on")
    return 1


def _stop(args, parts: list[Part]) -> None:
    """SIGINT to the chain, which then starts no further step, and to every part's live
    trainer: it finishes its chunk, checkpoints and exits."""
    import signal

    from sacla_jax.run_lock import holder

    stopped = 0
    if (found := holder(args.runs / args.env, "chain")) and found.get("pid"):
        try:  # first: it lets the trainer's step end, then starts nothing more
            os.kill(found["pid"], signal.SIGINT)
            print(f"the chain, process {found['pid']}: sent SIGINT; it starts no further step")
        except ProcessLookupError:
            pass
    for part in parts:
        # the pid of a process that holds the lock now: never a stale file's recycled pid
        if not (pid := (holder(args.runs / args.env / part.name) or {}).get("pid")):
            continue
        try:
            os.kill(pid, signal.SIGINT)
        except ProcessLookupError:
            continue  # it ended between the two calls
        stopped += 1
        print(f"part {part.name}: sent SIGINT to process {pid}; it checkpoints and exits "
              f"(about one log interval), `next --start` resumes it")
    if not stopped:
        print("no part is being trained")


def _archive(args, parts: list[Part]) -> None:
    print(f"archived into {archive_part(args.path, parts, args.archive)}")
    for run in failed_runs(args.path):  # a result, kept as trained: the report lists it too
        print(f"warning: run {run['run']} ({run['method']}, seed {run['seed']}) failed in training: "
              f"{run['quantity']} became non-finite at step {run['step']}, its updates stopped there; "
              "it stays in the grid as trained", file=sys.stderr)


def report_paths(args, seeds: int | None = None) -> tuple[Path, Path]:
    """(merged run directory, report): runs/ENV-parts and experiments/results/ENV_parts.md
    unless given (`path`, `--results`); with `seeds` (an interim report of the first seeds),
    runs/ENV-parts-Nseeds and ENV_parts_Nseeds.md, which the full grid's never replace."""
    tag = "" if seeds is None else f"{seeds}seeds"
    out = args.path or args.runs.parent / (f"{args.env}-parts-{tag}" if tag else f"{args.env}-parts")
    return out, args.results or HERE / "results" / (f"{args.env}_parts_{tag}.md" if tag else f"{args.env}_parts.md")


def hardware_line(parts: list[Part], archive: Path) -> str:
    """Where the archived parts trained (their summaries' segments) and how, for the report."""
    from sacla_jax.checkpoint import read_json
    from sacla_jax.config import ConfigError

    seen = {}
    for part in parts:
        summary = read_json(archive / part.config.env / part.name / "summary.json", ConfigError, "archive: ")
        for seg in summary.get("segments", []):
            seen.setdefault(f"{seg.get('platform')} ({seg.get('devices')} {seg.get('device_kind')} devices)", None)
    where = ", ".join(seen) or "unknown (no segments in the summaries)"
    return (f"{where}, matmul precision {parts[0].config.matmul_precision}; {len(parts)} parts of "
            f"{METHODS_PER_PART} runs, trained one after another with `python -m experiments.parts`")


def _report(args, parts: list[Part]) -> None:
    """Every part archived (or, with --so-far, those of the seeds complete so far): merge
    them, plot the merged grid and write its paper report."""
    from experiments.paper import write_report
    from sacla_jax.cli import main as cli
    from sacla_jax.config import ConfigError

    done = complete_seeds(parts, args.archive)
    if len(done) < len(parts) and not args.so_far:
        raise ConfigError(f"report: {len(done)} of {len(parts)} parts are archived in full seeds; the report "
                          "needs every one (see `parts status`), or --so-far for an interim report of those")
    if not done:
        raise ConfigError("report --so-far: no seed has all its parts archived yet (see `parts status`)")
    seeds = len({p.seed for p in done}) if len(done) < len(parts) else None
    out, results = report_paths(args, seeds)
    args.path, args.overwrite = out, True  # an earlier merge is replaced; merge refuses anything else there
    _merge(args, parts)
    if cli(["plot", str(out)]) != 0:
        raise ConfigError(f"report: `sacla-jax plot {out}` failed")
    # (no backticks inside: the report quotes the whole line as code)
    train = (f"python -m experiments.parts next --start --chain --env {args.env} (per part: sacla-jax train "
             f"--env {args.env} --methods M1,M2 --seeds 1 --seed-offset SEED --steps "
             f"{parts[0].config.total_steps}; sacla-jax evaluate; parts archive; then parts report)")
    command = f"python -m experiments.parts report --env {args.env}" + (" --so-far" if seeds else "")
    all_seeds = sorted({p.seed for p in parts})
    scope = None if seeds is None else (
        f"INTERIM: {_span(sorted({p.seed for p in done}))} of the grid's {_span(all_seeds)}; the parts of the "
        f"others are not all archived yet; the full grid's report, {args.env}_parts.md, supersedes this one")
    write_report(args.env, out, results, command, hardware_line(done, args.archive), train, scope)
    print(f"wrote {results} (figures beside it) from {out}")


def _span(seeds: list[int]) -> str:
    """'seed 0', 'seeds 0-2' (the seeds are one contiguous range: complete_seeds)."""
    return f"seeds {seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else f"seed {seeds[0]}"


def _merge(args, parts: list[Part]) -> None:
    from sacla_jax.config import ConfigError
    from sacla_jax.merge import describe, merge_dirs

    done = complete_seeds(parts, args.archive)
    if not done:
        raise ConfigError("merge: no seed has all its parts archived yet (see `parts status`)")
    inputs = [args.archive / args.env / p.name for p in done]
    for part, path in zip(done, inputs, strict=True):
        check_part(path, part)  # archived under this grid's names, but maybe of another grid
    print(describe(merge_dirs(args.path, inputs, overwrite=args.overwrite)))


def main(argv=None) -> int:
    from sacla_jax.config import ConfigError

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("status", "next", "stop", "archive", "merge", "chain", "report"))
    parser.add_argument("path", nargs="?", type=Path, help="archive: the part's run directory; merge: OUT; "
                        "report: the merged directory (default runs/ENV-parts)")
    parser.add_argument("--results", type=Path, default=None,
                        help="report: the report (default experiments/results/ENV_parts.md)")
    parser.add_argument("--env", default="fetch_reach", choices=("pendulum", "fetch_reach"))
    parser.add_argument("--start", action="store_true", help="next: run the command detached, log beside the run")
    parser.add_argument("--chain", action="store_true", help="next: the chain of every step of every part "
                        "left, one after another (the `chain` command), instead of one step")
    parser.add_argument("--overwrite", action="store_true", help="merge: replace OUT")
    parser.add_argument("--so-far", action="store_true", help="report: an interim report of the seeds "
                        "whose parts are all archived (default ENV_parts_Nseeds.md)")
    parser.add_argument("--runs", type=Path, default=RUNS, help=f"where parts train (default {RUNS})")
    parser.add_argument("--archive", type=Path, default=ARCHIVE, help="where finished parts are kept "
                        "(default experiments/results/parts)")
    args = parser.parse_args(argv)
    if args.what in ("archive", "merge") and args.path is None:
        parser.error("archive needs the part's run directory" if args.what == "archive" else "merge needs OUT")
    parts = paper_parts(args.env)
    try:
        if args.what == "chain":
            return chain(args, parts)
        {"status": _status, "next": _next, "stop": _stop, "archive": _archive, "merge": _merge,
         "report": _report}[args.what](args, parts)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
