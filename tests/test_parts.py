"""experiments.parts: a grid trained part by part, archived, and merged into the one program's files.

Fake run directories in the real layout (tests.test_merge.fake_run): no training, no compile."""

import json
import os
import shlex
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import parts as P
from sacla_jax.config import ConfigError, preset
from tests.test_merge import METHODS, SMALL, _rng, assert_same_dirs, fake_run, read_npz

GRID = preset("pendulum", methods=METHODS, seeds=2, **SMALL)
STATES = ("true_next", "wm_mean", "true_start_goalbox")  # what archive leaves out


def add_arrays(path, states=True):
    """Per-run arrays evaluate writes beside the fake's: lie_wm_mean (kept by archive, and
    named like the dropped wm_mean) and, with `states`, 16-d-like state arrays (dropped)."""
    runs = json.loads((path / "runs.json").read_text())
    arrays = read_npz(path / "roa_points.npz")
    n = len(arrays["points"])
    per_run = [_rng(r["method"], r["seed"], "extra") for r in runs]
    arrays["lie_wm_mean"] = np.stack([g.normal(size=n) for g in per_run]).astype(np.float32)
    if states:
        for name in STATES:
            arrays[name] = np.stack([g.normal(size=(n, 4)) for g in per_run]).astype(np.float32)
    np.savez_compressed(path / "roa_points.npz", **arrays)
    return path


def part_run(root, part, **overrides):
    """A trained and evaluated fake of `part` where `parts next` would train it."""
    return add_arrays(fake_run(root / "pendulum" / part.name, part.methods, seeds=1, seed_offset=part.seed,
                               **overrides))


def test_plan_holds_every_run_of_the_paper_grid_once():
    from experiments.paper import grid_config

    for env in ("pendulum", "fetch_reach"):
        grid = grid_config(env, None)
        plan = P.paper_parts(env)
        assert [p.name for p in plan] == [f"{g}{s}" for s in range(5) for g in "ab"]
        held = [(r["method"], r["seed"]) for p in plan for r in p.config.runs()]
        assert sorted(held) == sorted((r["method"], r["seed"]) for r in grid.runs())  # each once
        for part in plan:
            mine, theirs = part.config.to_dict(), grid.to_dict()
            assert {k for k in mine if mine[k] != theirs[k]} <= {"methods", "seeds", "seed_offset"}
            assert part.config.seeds == 1 and len(part.methods) == 2


def test_the_train_command_makes_the_parts_config(monkeypatch, tmp_path):
    # independent of parts.py: the CLI's own parsing turns the command into a Config
    import sacla_jax.run
    from sacla_jax.cli import main

    got = []
    monkeypatch.setattr(sacla_jax.run, "train", lambda config, out, **kw: got.append((config, out)))
    for part in P.plan(GRID)[:3] + P.paper_parts("fetch_reach")[:1]:
        argv = P.command(part, "new", tmp_path)
        assert argv[1:3] == ["-m", "sacla_jax"]
        assert main(argv[3:]) == 0
        config, out = got.pop()
        assert config == part.config and str(out) == str(tmp_path / part.config.env / part.name)
    assert "--set" in P.command(P.plan(GRID)[0], "new", tmp_path)  # SMALL differs from the preset


def test_parts_archived_and_merged_equal_the_one_program_directory(tmp_path, capsys):
    runs, archive = tmp_path / "runs", tmp_path / "archive"
    original = add_arrays(fake_run(tmp_path / "grid", METHODS, seeds=2), states=False)
    plan = P.plan(GRID)
    for part in reversed(plan):  # any order
        dest = P.archive_part(part_run(runs, part), plan, archive)
        assert dest == archive / "pendulum" / part.name
        assert P.state(part, runs, archive)[0] == "archived"
        kept = read_npz(dest / "roa_points.npz")
        assert not set(STATES) & set(kept) and "lie_wm_mean" in kept
    assert P.complete_seeds(plan, archive) == plan
    # `parts merge` joins the paper grid's parts: these are of a shortened one, and it says so
    assert P.main(["merge", str(tmp_path / "merged"), "--env", "pendulum", "--archive", str(archive)]) == 2
    assert "total_steps: " in capsys.readouterr().err and not (tmp_path / "merged").exists()
    from sacla_jax.merge import merge_dirs

    merge_dirs(tmp_path / "merged", [archive / "pendulum" / p.name for p in plan])
    assert_same_dirs(tmp_path / "merged", original)  # the state arrays aside, which no figure reads


def test_state_follows_a_part_from_new_to_archived(tmp_path, lock_holder):
    from sacla_jax.run_lock import hold, lock_path

    runs, archive = tmp_path / "runs", tmp_path / "archive"
    part = P.plan(GRID)[1]
    assert P.state(part, runs, archive)[0] == "new"
    with hold(runs / "pendulum" / part.name, RuntimeError):  # a trainer that is still compiling
        assert P.state(part, runs, archive)[0] == "running"
    run = part_run(runs, part)
    (run / "summary.json").rename(tmp_path / "summary.json")
    assert P.state(part, runs, archive)[0] == "training"
    assert P.command(part, "training", runs)[3:] == ["train", "--resume", str(run), "--no-progress"]
    trainer = lock_holder(run)
    what, detail = P.state(part, runs, archive)
    assert what == "running" and f"process {trainer.pid} (train, since " in detail
    trainer.kill()
    trainer.wait()
    # its lock file stays, naming it; and a reused pid (this process's) in a lock nobody holds
    assert json.loads(lock_path(run).read_text())["pid"] == trainer.pid
    assert P.state(part, runs, archive)[0] == "training"
    lock_path(run).write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname()}))
    assert P.state(part, runs, archive)[0] == "training"
    (tmp_path / "summary.json").rename(run / "summary.json")
    assert P.state(part, runs, archive)[0] == "archive"  # evaluated at its last step
    evaluation = lock_holder(run, "evaluate")  # an evaluation (or archive) in progress
    what, detail = P.state(part, runs, archive)
    assert what == "running" and f"process {evaluation.pid} (evaluate, since " in detail
    evaluation.kill()
    evaluation.wait()
    roa = json.loads((run / "roa.json").read_text())
    (run / "roa.json").write_text(json.dumps({**roa, "points_sha256": "0" * 64}))
    assert P.state(part, runs, archive)[0] == "evaluate"  # stopped between its npz and roa.json
    (run / "roa.json").write_text(json.dumps({**roa, "step": 200}))
    assert P.state(part, runs, archive)[0] == "evaluate"


def test_archive_refuses_what_merge_would_refuse_later(tmp_path):
    runs, archive = tmp_path / "runs", tmp_path / "archive"
    plan = P.plan(GRID)
    a0, b0, a1 = plan[:3]
    odd = part_run(tmp_path / "odd", a0, nlf_lr=1e-2)
    with pytest.raises(ConfigError, match=r"nlf_lr: .*odd.* has 0\.01, part a0 .* needs 0\.0003"):
        P.archive_part(odd, plan, archive)
    with pytest.raises(ConfigError, match="is none of the parts"):
        P.archive_part(fake_run(tmp_path / "two", ("sac", "sacla:0.5"), seeds=2, **SMALL), plan, archive)
    unevaluated = fake_run(tmp_path / "raw" / "pendulum" / "a0", a0.methods, seeds=1, evaluated=False)
    with pytest.raises(ConfigError, match="has no roa.json"):
        P.archive_part(unevaluated, plan, archive)
    early = part_run(tmp_path / "early", a0)
    roa = json.loads((early / "roa.json").read_text())
    (early / "roa.json").write_text(json.dumps({**roa, "step": 200}))
    with pytest.raises(ConfigError, match="evaluated at step 200, not at the end"):
        P.archive_part(early, plan, archive)
    assert not archive.exists()  # nothing written by a refusal
    P.archive_part(part_run(runs, a0), plan, archive)
    with pytest.raises(ConfigError, match="archived already"):
        P.archive_part(runs / "pendulum" / "a0", plan, archive)
    other = part_run(runs, b0)
    roa = json.loads((other / "roa.json").read_text())
    (other / "roa.json").write_text(json.dumps({**roa, "num_samples": 8}))
    with pytest.raises(ConfigError, match="roa.json num_samples: .* has 8, the archived .*a0 4"):
        P.archive_part(other, plan, archive)
    assert not (archive / "pendulum" / "b0").exists()
    # a seed with a group missing ends what merge may join (seeds must be contiguous)
    P.archive_part(part_run(runs, a1), plan, archive)
    assert P.complete_seeds(plan, archive) == []
    shutil.rmtree(other)
    P.archive_part(part_run(runs, b0), plan, archive)
    assert P.complete_seeds(plan, archive) == [a0, b0]


def test_cli_next_names_the_part_and_its_command(tmp_path, capsys):
    runs, archive = tmp_path / "runs", tmp_path / "archive"
    args = ["--env", "fetch_reach", "--runs", str(runs), "--archive", str(archive)]
    assert P.main(["next", *args]) == 0
    out = capsys.readouterr().out
    assert "part a0 (sac, sacla:0.5, seed 0) is new" in out
    assert f"--seed-offset 0 --steps 320000 --out {runs}/fetch_reach/a0" in out
    assert P.main(["status", *args]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 12 and lines[-2].startswith("0 of 10 parts archived")
    assert lines[-1].startswith("no chain runs: `make part ENV=fetch_reach`")
    assert P.main(["archive", str(tmp_path / "nothing"), *args]) == 2
    assert "config.json" in capsys.readouterr().err


def test_cli_stop_interrupts_the_trainer_that_holds_a_parts_lock(tmp_path, capsys, lock_holder):
    from sacla_jax.run_lock import lock_path

    runs = tmp_path / "runs"
    args = ["--env", "fetch_reach", "--runs", str(runs), "--archive", str(tmp_path / "archive")]
    assert P.main(["stop", *args]) == 0 and "no part is being trained" in capsys.readouterr().out
    (runs / "fetch_reach").mkdir(parents=True)
    # a lock file that nobody holds names a live process (pids are reused): not signalled
    lock_path(runs / "fetch_reach" / "a1").write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname()}))
    evaluation = lock_holder(runs / "fetch_reach" / "a0", "evaluate")  # no trainer: left alone
    trainer = lock_holder(runs / "fetch_reach" / "b0")
    assert P.main(["stop", *args]) == 0
    out = capsys.readouterr().out
    assert f"part b0: sent SIGINT to process {trainer.pid}" in out and out.count("sent SIGINT") == 1
    assert trainer.wait(timeout=10) == -2  # SIGINT, which the trainer turns into checkpoint-and-exit
    assert evaluation.poll() is None




def test_next_chains_evaluate_and_archive_with_the_grids_folders(tmp_path, capsys, lock_holder):
    import argparse

    runs, archive = tmp_path / "runs", tmp_path / "my archive"
    plan = P.plan(GRID)
    args = argparse.Namespace(env="pendulum", runs=runs, archive=archive, start=False, chain=False)
    run = part_run(runs, plan[0])
    (run / "roa.json").unlink()
    P._next(args, plan)
    out = capsys.readouterr().out
    assert "part a0 (sac, sacla:0.5, seed 0) is evaluate" in out
    # the archive step names this grid's env and archive, not the defaults
    bash, flag, chain = shlex.split(out.splitlines()[-1])
    assert (bash, flag) == ("bash", "-c")
    then = shlex.split(chain)
    then = then[then.index("&&") + 1:]
    assert then[1:] == ["-m", "experiments.parts", "archive", str(run), "--env", "pendulum", "--archive", str(archive)]
    evaluation = lock_holder(run, "evaluate")  # the chain is running: nothing is started twice
    P._next(args, plan)
    out = capsys.readouterr().out
    assert f"is running: {run}: process {evaluation.pid} (evaluate" in out and "bash" not in out


def test_archive_waits_for_an_evaluation_and_keeps_the_npz_it_checked(tmp_path, capsys, lock_holder):
    import argparse

    runs, archive = tmp_path / "runs", tmp_path / "archive"
    plan = P.plan(GRID)
    run = part_run(runs, plan[0])
    roa = json.loads((run / "roa.json").read_text())
    evaluation = lock_holder(run, "evaluate")
    with pytest.raises(ConfigError, match=f"in use by process {evaluation.pid} \\(evaluate"):
        P.archive_part(run, plan, archive)
    evaluation.kill()
    evaluation.wait()
    (run / "roa.json").write_text(json.dumps({**roa, "points_sha256": "0" * 64}))
    with pytest.raises(ConfigError, match="roa_points.npz is not the one .*roa.json was written with"):
        P.archive_part(run, plan, archive)
    assert not archive.exists()
    # a run that failed in training is archived as trained, with a warning that names it
    from sacla_jax.checkpoint import file_sha256

    (run / "roa.json").write_text(json.dumps({**roa, "points_sha256": file_sha256(run / "roa_points.npz")}))
    summary = json.loads((run / "summary.json").read_text())
    failed = {"run": 1, "method": "sacla:0.5", "seed": 0, "step": 123, "quantity": "critic_loss"}
    (run / "summary.json").write_text(json.dumps({**summary, "failed_runs": [failed]}))
    P._archive(argparse.Namespace(path=run, archive=archive), plan)
    captured = capsys.readouterr()
    assert "archived into" in captured.out and (archive / "pendulum" / "a0" / "roa.json").is_file()
    assert "run 1 (sacla:0.5, seed 0) failed in training: critic_loss became non-finite at step 123" in captured.err
    assert not list(tmp_path.glob("runs/pendulum/.*lock"))  # released


class FakeSteps:
    """Stands in for subprocess.run in `parts.chain`: each command's effect on the fake
    run directories (train: trained, not evaluated; evaluate: roa.json; archive: the real
    archive_part), a failure or an interruption where asked, and the commands seen."""

    def __init__(self, runs, archive, plan, fail=None, interrupt=None, signal_at=None):
        self.runs, self.archive, self.plan = runs, archive, plan
        self.fail, self.interrupt, self.signal_at = fail, interrupt, signal_at
        self.seen = []

    def __call__(self, argv, stdout, stderr, stdin):
        import signal

        tool, verb = argv[2], argv[3]
        if verb == "report":
            assert argv[4:] == ["--env", "pendulum", "--runs", str(self.runs), "--archive", str(self.archive)]
            self.seen.append(("all", "report"))
            return subprocess.CompletedProcess(argv, self.fail == ("all", "report"))
        if tool == "sacla_jax" and verb == "train":
            run = Path(argv[argv.index("--out") + 1] if "--out" in argv else argv[5])
        else:
            run = Path(argv[4])
        part = next(p for p in self.plan if p.name == run.name)
        step = "archive" if tool == "experiments.parts" else verb
        self.seen.append((part.name, step))
        stdout.write(f"{part.name} {step}\n".encode())
        if (part.name, step) == self.fail:
            return subprocess.CompletedProcess(argv, 3)
        if step == "train" and "--resume" in argv:
            (run / "summary.saved").rename(run / "summary.json")
        elif step == "train":
            part_run(self.runs, part)
            (run / "roa.json").rename(run / "roa.saved")
            if part.name == self.interrupt:  # SIGINT: checkpointed, not finished
                (run / "summary.json").rename(run / "summary.saved")
        elif step == "evaluate":
            (run / "roa.saved").rename(run / "roa.json")
        else:
            assert argv[5:] == ["--env", "pendulum", "--archive", str(self.archive)]
            P.archive_part(run, self.plan, self.archive)
        if (part.name, step) == self.signal_at:
            os.kill(os.getpid(), signal.SIGINT)  # as `parts stop` sends the chain
        return subprocess.CompletedProcess(argv, 0)


def chain_args(tmp_path):
    import argparse

    return argparse.Namespace(env="pendulum", runs=tmp_path / "runs", archive=tmp_path / "archive", start=False,
                              chain=False)


def test_the_chain_takes_every_part_from_new_to_archived_in_order(tmp_path, capsys):
    import signal

    args, plan = chain_args(tmp_path), P.plan(GRID)
    handler = signal.getsignal(signal.SIGINT)
    fake = FakeSteps(args.runs, args.archive, plan)
    assert P.chain(args, plan, run=fake) == 0
    assert fake.seen == [(p.name, s) for p in plan for s in ("train", "evaluate", "archive")] + [("all", "report")]
    assert P.complete_seeds(plan, args.archive) == plan
    assert "every part is archived; the report: " in capsys.readouterr().out
    assert (args.runs / "pendulum" / "b1.log").read_text() == "b1 train\nb1 evaluate\nb1 archive\n"
    assert signal.getsignal(signal.SIGINT) is handler  # restored
    assert not list(args.runs.glob(".*lock"))
    assert P.chain(args, plan, run=fake) == 0 and fake.seen[13:] == [("all", "report")]  # only the report left
    fake.fail = ("all", "report")
    assert P.chain(args, plan, run=fake) == 1 and "run `parts report` again" in capsys.readouterr().out


@pytest.mark.parametrize("case", ["fail", "interrupt", "signal"])
def test_the_chain_stops_after_a_failed_interrupted_or_signalled_step(tmp_path, capsys, case):
    args, plan = chain_args(tmp_path), P.plan(GRID)
    fake = FakeSteps(args.runs, args.archive, plan, fail=("b0", "evaluate") if case == "fail" else None,
                     interrupt="b0" if case == "interrupt" else None,
                     signal_at=("b0", "train") if case == "signal" else None)
    assert P.chain(args, plan, run=fake) == 1
    # the step in flight ends (a signalled chain finishes b0's training), then nothing more
    want = {"fail": [("b0", "train"), ("b0", "evaluate")], "interrupt": [("b0", "train")],
            "signal": [("b0", "train")]}[case]
    assert fake.seen == [("a0", "train"), ("a0", "evaluate"), ("a0", "archive"), *want]
    out = capsys.readouterr().out
    assert {"fail": "exit status 3", "interrupt": "training stopped before its end",
            "signal": "stopped by a signal"}[case] in out
    assert [p.name for p in plan if P.state(p, args.runs, args.archive)[0] == "archived"] == ["a0"]
    P._status(args, plan)  # a0 is archived, its seed's b0 is not
    assert "1 of 4 parts archived, 0 of them in full seeds; `merge` joins seeds none yet" in capsys.readouterr().out
    fake.fail = fake.interrupt = fake.signal_at = None
    assert P.chain(args, plan, run=fake) == 0  # a new chain goes on from there
    assert fake.seen[len(want) + 3][0] == "b0" and P.complete_seeds(plan, args.archive) == plan
    assert fake.seen[-1] == ("all", "report")


def test_one_chain_at_a_time_and_next_defers_to_it(tmp_path, capsys, lock_holder):
    args, plan = chain_args(tmp_path), P.plan(GRID)
    other = lock_holder(args.runs / "pendulum", "chain")
    with pytest.raises(ConfigError, match=f"in use by process {other.pid} \\(chain"):
        P.chain(args, plan, run=FakeSteps(args.runs, args.archive, plan))
    P._next(args, plan)
    assert f"a chain takes the parts on: process {other.pid} (chain" in capsys.readouterr().out
    P._status(args, plan)
    out = capsys.readouterr().out
    assert f"chain: process {other.pid} (chain" in out and "no chain runs" not in out
    P._stop(args, plan)
    assert f"the chain, process {other.pid}: sent SIGINT" in capsys.readouterr().out
    assert other.wait(timeout=10) == -2
    assert not (args.runs / "pendulum" / "a0").exists()  # nothing was started
    P._status(args, plan)  # the chain is gone, the parts are not done: say what takes them on
    assert "no chain runs: `make part ENV=pendulum`" in capsys.readouterr().out


def test_status_gives_a_running_parts_pace_from_its_checkpoints(tmp_path, lock_holder):
    from sacla_jax.run_lock import lock_path

    runs, archive = tmp_path / "runs", tmp_path / "archive"
    part = P.plan(GRID)[0]
    run = runs / "pendulum" / part.name
    trainer = lock_holder(run)
    assert P.state(part, runs, archive)[1].endswith("(checkpoint 0)")  # none yet: no pace
    assert part.config.total_steps == 300
    start = P.started_at(json.loads(lock_path(run).read_text()))
    assert abs(start - time.time()) < 60 and P.started_at({}) == 0.0
    for step, at in ((40, -3000.0), (50, -2000.0), (100, 1000.0)):  # two from an earlier process
        (run / "checkpoints" / str(step)).mkdir(parents=True)
        os.utime(run / "checkpoints" / str(step), (start + at, start + at))
    assert P.pace(run, part, start) == ""  # 50 -> 100 spans the two processes: no pace yet
    assert P.pace(run, part).startswith(", 0 steps/s")  # as it was before: the gap counted
    (run / "checkpoints" / "110").mkdir()
    os.utime(run / "checkpoints" / "110", (start + 1010.0, start + 1010.0))  # 10 steps in 10 s; 190 left
    (run / "checkpoints" / "120.orbax-checkpoint-tmp-7").mkdir()  # one being written: not counted
    assert P.pace(run, part, start) == ", 1 steps/s, about 0:03 h left"
    detail = P.state(part, runs, archive)[1]
    assert f"process {trainer.pid}" in detail and detail.endswith(", 1 steps/s, about 0:03 h left)")
    trainer.kill()
    trainer.wait()
    evaluation = lock_holder(run, "evaluate")  # its checkpoints' pace says nothing about an evaluation
    assert P.state(part, runs, archive)[1].endswith(f"process {evaluation.pid} (evaluate, since "
                                                    f"{json.loads(lock_path(run, 'evaluate').read_text())['started']}) "
                                                    "(checkpoint 110)")


def test_time_left_from_the_archived_parts_with_their_whole_time_on_record(tmp_path):
    runs, archive = tmp_path / "runs", tmp_path / "archive"
    plan = P.plan(GRID)  # a0, b0, a1, b1 of 300 steps

    def archived(part, hours, from_step=0):
        run = part_run(runs, part)
        summary = json.loads((run / "summary.json").read_text())
        segment = {"from_step": from_step, "to_step": 300, "wall_s": hours * 3600, "finished": True}
        (run / "summary.json").write_text(json.dumps({**summary, "wall_s": hours * 3600, "segments": [segment]}))
        P.archive_part(run, plan, archive)

    states = lambda: [P.state(part, runs, archive)[0] for part in plan]
    assert P.time_left(plan, states(), runs, archive) == ""  # nothing archived: no pace known
    archived(plan[0], 2.0)
    archived(plan[1], 3.0)
    archived(plan[2], 0.5, from_step=200)  # its first process left no record: not a part's time
    (runs / "pendulum" / "b1" / "checkpoints" / "100").mkdir(parents=True)  # a third of b1 trained
    assert states() == ["archived"] * 3 + ["new"]
    assert P.time_left(plan, states(), runs, archive) == (
        "about 1:40 h of training left for 1 part, at the 2:30 h (median) of the 2 archived parts "
        "with their whole time on record")
    assert P.time_left(plan, ["archived"] * 3 + ["evaluate"], runs, archive).startswith("about 0:00 h")
    shutil.rmtree(runs / "pendulum" / "b1")
    archived(plan[3], 2.0)
    assert states() == ["archived"] * 4 and P.time_left(plan, states(), runs, archive) == ""  # none left


def test_report_merges_plots_and_writes_the_grids_report_once_every_part_is_archived(tmp_path, capsys):
    import argparse

    runs, archive = tmp_path / "runs", tmp_path / "archive"
    plan = P.plan(GRID)
    args = argparse.Namespace(env="pendulum", runs=runs, archive=archive, path=None, results=None, overwrite=False,
                              so_far=False)

    def trained(part):  # where it trained, as summary.json's segments say
        run = part_run(runs, part)
        summary = json.loads((run / "summary.json").read_text())
        segment = {"platform": "cpu", "devices": 2, "device_kind": "cpu", "wall_s": 60.0, "from_step": 0,
                   "to_step": summary["steps"], "finished": True}
        (run / "summary.json").write_text(json.dumps({**summary, "segments": [segment]}))
        return run

    args.so_far = True
    with pytest.raises(ConfigError, match="report --so-far: no seed has all its parts archived"):
        P._report(args, plan)
    for part in plan[:3]:
        P.archive_part(trained(part), plan, archive)
    args.so_far = False
    with pytest.raises(ConfigError, match="report: 2 of 4 parts are archived in full seeds.*--so-far"):
        P._report(args, plan)
    # An interim report of seed 0, the one seed with both its parts archived, beside the
    # full grid's (which it never replaces).
    assert P.report_paths(args, 1) == (tmp_path / "pendulum-parts-1seeds",
                                       P.HERE / "results" / "pendulum_parts_1seeds.md")
    args.so_far, args.results = True, tmp_path / "interim.md"
    P._report(args, plan)
    interim = args.results.read_text()
    assert "(4 methods x 1 seeds)" in interim and "parts report --env pendulum --so-far`" in interim
    assert "; 2 parts of 2 runs" in interim and (tmp_path / "pendulum-parts-1seeds" / "roa.json").is_file()
    assert "- INTERIM: seed 0 of the grid's seeds 0-1; the parts of the others" in interim
    args.so_far, args.path = False, None
    P.archive_part(trained(plan[3]), plan, archive)
    out, results = tmp_path / "pendulum-parts", tmp_path / "r.md"
    assert P.report_paths(args)[0] == out
    args.results = results
    P._report(args, plan)
    text = results.read_text()
    assert "(4 methods x 2 seeds)" in text and "in 4 programs (split by method and by seed; " in text
    assert "- hardware: cpu (2 cpu devices), matmul precision highest; 4 parts of 2 runs" in text
    assert "(per part: sacla-jax train --env pendulum --methods M1,M2 --seeds 1 --seed-offset SEED" in text
    assert "INTERIM" not in text
    assert (tmp_path / "r_figures").is_dir() and any((tmp_path / "r_figures").iterdir())
    args.path = None
    (out / "stale").write_text("left by an earlier merge")
    P._report(args, plan)  # again: its own earlier merge is replaced, nothing else is
    assert not (out / "stale").exists() and (out / "merged_from.json").is_file()
    assert results.read_text() == text  # the same parts give the same report
    (out / "merged_from.json").unlink()
    args.path = None
    with pytest.raises(ConfigError, match="not an earlier merge's"):
        P._report(args, plan)


def test_the_chain_waits_for_a_part_another_process_runs(tmp_path, capsys, lock_holder, monkeypatch):
    import threading

    args, plan = chain_args(tmp_path), P.plan(GRID)
    run = part_run(args.runs, plan[0])
    (run / "roa.json").rename(run / "roa.saved")  # trained, and being evaluated by another process
    other = lock_holder(run, "evaluate")
    monkeypatch.setattr(P, "POLL_S", 0.05)
    threading.Timer(0.5, other.kill).start()
    fake = FakeSteps(args.runs, args.archive, plan)
    assert P.chain(args, plan, run=fake) == 0
    assert fake.seen[:2] == [("a0", "evaluate"), ("a0", "archive")]  # once it had ended
    assert f"part a0 is running in another process ({run}: process {other.pid} (evaluate" in capsys.readouterr().out
