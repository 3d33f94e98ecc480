"""The vmapped trainer: batching does not change a run, resume is exact, export round-trips."""

import json
import re
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sacla_jax.core.config import preset
from sacla_jax.core.trainer import make_train, run_keys
from sacla_jax.rundir.checkpoint import latest_step
from sacla_jax.rundir.segments import describe, read_segments
from sacla_jax.train import train
from tests.conftest import TINY

quiet = dict(progress=False, log=lambda *a: None)


def test_vmapped_run_equals_run_alone(tiny_run):
    # tiny_run trained sac x 2 seeds and sacla:0.5 x 2 seeds in one program (compiled code
    # reused here); train sacla:0.5 seed 1 alone and compare its final parameters.
    from sacla_jax.rundir.export import load_run_state

    _, _, together, _ = load_run_state(tiny_run)
    alone = preset("pendulum", methods=("sacla:0.5",), seeds=1, seed_offset=1, **TINY)
    trainer = make_train(alone)
    state = trainer.init(run_keys(alone))
    for _ in range(2):
        state, _ = trainer.run_chunk(state, 150)
    pick = lambda tree, i: jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[i], tree))
    together_params = together.runs.learner.params
    for a, b in zip(pick(together_params, 3), pick(state.runs.learner.params, 0), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
    # and the methods differ (w_r alone would do that; test_update_reference checks the
    # shaped reward's terms)
    sac_seed1, sacla_seed1 = pick(together_params.actor, 1)[0], pick(together_params.actor, 3)[0]
    assert not np.allclose(sac_seed1, sacla_seed1)


def test_run_directory_contents(tiny_run):
    rows = [json.loads(line) for line in (tiny_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [150] * 4 + [300] * 4
    assert [r["method"] for r in rows[:4]] == ["sac", "sac", "sacla:0.5", "sacla:0.5"]
    assert [r["seed"] for r in rows[:4]] == [0, 1, 0, 1]
    keys = ("episode_return", "critic_loss", "actor_loss", "nlf_loss", "wm_loss", "alpha", "mean_v",
            "neg_lie_share", "beta", "run")
    for key in keys:
        assert all(np.isfinite(r[key]) for r in rows), key
    assert (tiny_run / "summary.json").is_file() and (tiny_run / "config.json").is_file()
    assert sorted(p.name for p in (tiny_run / "checkpoints").iterdir() if p.name.isdigit()) == ["150", "300"]
    # the timing lives in segments.jsonl, not in metrics.jsonl (which must stay byte-reproducible)
    assert not any("wall" in key or "time" in key for key in rows[0])
    (segment,) = read_segments(tiny_run)
    assert (segment["from_step"], segment["to_step"], segment["runs"], segment["finished"]) == (0, 300, 4, True)
    assert segment["platform"] == jax.devices()[0].platform and segment["devices"] >= 1
    # two chunks of 150: the rate is the second's, compile excluded, and it is per run x 4 runs
    assert segment["steps_per_s_after_first_chunk"] > 0
    assert segment["run_steps_per_s_after_first_chunk"] == pytest.approx(4 * segment["steps_per_s_after_first_chunk"])
    assert segment["wall_s"] > 150 / segment["steps_per_s_after_first_chunk"]  # the first chunk took time too
    summary = json.loads((tiny_run / "summary.json").read_text())
    assert summary["wall_s"] == segment["wall_s"] and summary["segments"] == [segment]
    assert not (tiny_run / "segment.open.json").exists()  # the process closed its record


def test_first_learning_chunk_averages_only_the_steps_that_learned(tiny_run):
    from sacla_jax.core.trainer import summarize_chunk
    from sacla_jax.core.update import METRIC_NAMES

    # 10 steps x 2 runs; steps 0-3 logged zeros before learning, later steps 1 + run index
    stacked = {name: np.concatenate([np.zeros((4, 2)), np.ones((6, 2)) + [0, 1]]) for name in METRIC_NAMES}
    stacked.update(episode_return=np.zeros((10, 2)), episode_length=np.zeros((10, 2)))
    stacked["episode_done"] = np.zeros((10, 2), bool)
    rows = summarize_chunk(stacked, 4, 2)
    assert [rows[r]["critic_loss"] for r in (0, 1)] == [1.0, 2.0]
    assert summarize_chunk(stacked, -50, 2)[0]["alpha"] == pytest.approx(0.6)  # all 10 learned
    assert np.isnan(summarize_chunk(stacked, 10, 2)[0]["alpha"])  # none learned
    # in the tiny run, steps 99-149 of the first chunk learned: after 51 small steps from
    # init_alpha = 1, alpha is still near 1 (diluted by the 99 zeros it would read 0.34)
    first = [json.loads(line) for line in (tiny_run / "metrics.jsonl").read_text().splitlines()][:4]
    for row in first:
        assert 0.95 < row["alpha"] <= 1.0


def test_resume_after_interruption_is_exact(tiny_run, tmp_path):
    # An interruption after the step-150 checkpoint: the later checkpoint and summary
    # never got written, and metrics.jsonl has rows past the checkpoint to discard.
    copy = tmp_path / "copy"
    shutil.copytree(tiny_run, copy)
    shutil.rmtree(copy / "checkpoints" / "300")
    (copy / "summary.json").unlink()
    train(None, copy, resume=True, **quiet)
    assert (copy / "metrics.jsonl").read_text() == (tiny_run / "metrics.jsonl").read_text()
    # both training processes are on record, and the summary's wall time is their sum
    first, second = read_segments(copy)
    assert first == read_segments(tiny_run)[0]
    assert (second["from_step"], second["to_step"], second["finished"]) == (150, 300, True)
    # the rate counts from the end of the first call of the scan (its compilation behind it):
    # one log interval of 150 steps is 75 calls, so the segment has a rate
    assert second["steps_per_s_after_first_chunk"] > 0
    summary = json.loads((copy / "summary.json").read_text())
    assert summary["wall_s"] == pytest.approx(first["wall_s"] + second["wall_s"])
    assert summary["segments"] == [first, second]


def test_steps_without_a_record_are_named_when_training_ends(tiny_run, tmp_path):
    # part a1's case: the process that trained 0-150 left no line (killed before
    # segment.open.json existed); the resumed one's last line says what its time leaves out
    copy = tmp_path / "copy"
    shutil.copytree(tiny_run, copy)
    for name in ("summary.json", "segments.jsonl"):
        (copy / name).unlink()
    shutil.rmtree(copy / "checkpoints" / "300")
    logged = []
    train(None, copy, resume=True, progress=False, log=logged.append)
    done = [line for line in logged if line.startswith("done: ")]
    assert len(done) == 1 and "steps 0-150 have no timing record, so this leaves their time out" in done[0]


def test_a_killed_processs_time_is_kept_up_to_its_last_checkpoint(tiny_run, tmp_path, monkeypatch):
    # A process killed after its step-150 checkpoint (here: the save at 300 fails, which no
    # finally-block can record either) never writes its line: its open record, rewritten
    # once each checkpoint is written, is appended as abandoned by the next --resume, and
    # then removed.
    from sacla_jax.rundir.checkpoint import Checkpointer
    from sacla_jax.rundir.segments import OPEN

    copy = tmp_path / "copy"
    shutil.copytree(tiny_run, copy)
    for name in ("checkpoints", "summary.json", "segments.jsonl"):
        shutil.rmtree(copy / name) if name == "checkpoints" else (copy / name).unlink()
    real_save = Checkpointer.save

    def save_then_die(self, step, *args, **kwargs):
        if step == 300:
            raise OSError("killed")
        return real_save(self, step, *args, **kwargs)

    monkeypatch.setattr(Checkpointer, "save", save_then_die)
    with pytest.raises(OSError, match="killed"):
        train(None, copy, resume=True, **quiet)
    assert not (copy / "segments.jsonl").exists()
    left = json.loads((copy / OPEN).read_text())
    assert (left["from_step"], left["to_step"], left["finished"]) == (0, 150, False) and left["wall_s"] > 0
    monkeypatch.setattr(Checkpointer, "save", real_save)
    logged = []
    train(None, copy, resume=True, progress=False, log=logged.append)
    assert any("ended without closing its record" in line and "checkpoint, 150" in line for line in logged)
    abandoned, resumed = read_segments(copy)
    assert abandoned == {**left, "abandoned": True}
    assert (resumed["from_step"], resumed["to_step"], resumed["finished"]) == (150, 300, True)
    assert "abandoned" not in resumed and resumed["process"] != left["process"]
    assert not (copy / OPEN).exists()
    summary = json.loads((copy / "summary.json").read_text())
    assert summary["wall_s"] == pytest.approx(abandoned["wall_s"] + resumed["wall_s"])
    assert "in 2 training processes (resumed from checkpoints; 1 killed, counted to its last checkpoint" \
        in describe(summary["segments"])
    assert (copy / "metrics.jsonl").read_text() == (tiny_run / "metrics.jsonl").read_text()


def test_steps_without_a_timing_record_are_named():
    # a process killed before segment.open.json existed (part a1's first, 0 to 80,000) left
    # no line: its summed wall time is then a lower bound, and describe says so
    from sacla_jax.rundir.segments import untimed

    seg = lambda a, b, **kw: {"from_step": a, "to_step": b, "wall_s": 60.0, "finished": b == 300, **kw}
    whole = [seg(0, 100), seg(100, 200, abandoned=True), seg(150, 300)]  # resumed from an earlier checkpoint
    assert untimed(whole) == [] and "timing record" not in describe(whole)
    assert untimed([seg(100, 300)]) == [(0, 100)]
    assert untimed([seg(200, 300), seg(0, 50)]) == [(50, 200)]  # in step order, not file order
    assert untimed([seg(0, 50), seg(100, 200), seg(250, 300)]) == [(50, 100), (200, 250)]
    text = describe([seg(80_000, 320_000, run_steps_per_s_after_first_chunk=83.4)])
    assert text == "1.0 min (83 run-steps/s after compile; steps 0-80,000 have no timing record, " \
                   "so this leaves their time out)"
    assert describe([seg(0, 50), seg(100, 300)]).endswith(
        "(resumed from checkpoints; steps 50-100 have no timing record, so this leaves their time out)")


def test_an_open_record_already_closed_is_not_counted_twice(tmp_path):
    # killed between its line in segments.jsonl and removing segment.open.json
    from sacla_jax.rundir.segments import OPEN, SegmentsError, append_segment, recover_abandoned

    line = {"from_step": 0, "to_step": 150, "wall_s": 9.0, "finished": False, "process": "p1"}
    append_segment(tmp_path, line)
    (tmp_path / OPEN).write_text(json.dumps(line))
    assert recover_abandoned(tmp_path) == {**line, "abandoned": True}
    assert read_segments(tmp_path) == [line] and not (tmp_path / OPEN).exists()
    assert recover_abandoned(tmp_path) is None
    (tmp_path / OPEN).write_text('{"from_step": 0')
    with pytest.raises(SegmentsError, match=f"{OPEN}: not JSON .*delete it"):
        recover_abandoned(tmp_path)


@pytest.mark.parametrize("garbage", ["not json\n", '{"from_step": 0}\n'], ids=["not-json", "missing-fields"])
def test_corrupt_segments_file_stops_resume_before_training(tiny_run, tmp_path, garbage):
    from sacla_jax.rundir.layout import RunDirError

    copy = tmp_path / "copy"
    shutil.copytree(tiny_run, copy)
    shutil.rmtree(copy / "checkpoints" / "300")
    (copy / "summary.json").unlink()
    (copy / "segments.jsonl").write_text(garbage)
    metrics = (copy / "metrics.jsonl").read_text()
    with pytest.raises(RunDirError, match=r"segments\.jsonl: line 1 (is not JSON|lacks to_step, wall_s, finished)"):
        train(None, copy, resume=True, **quiet)
    assert (copy / "metrics.jsonl").read_text() == metrics  # nothing trained, nothing truncated
    assert latest_step(copy / "checkpoints") == 150


def test_resume_before_the_first_checkpoint_starts_over(tiny_run, tmp_path):
    # Stopped (SIGKILL, say) after writing metrics rows but before any checkpoint: --resume
    # trains from step 0 and must not keep that attempt's rows beside the new ones.
    copy = tmp_path / "copy"
    shutil.copytree(tiny_run, copy)
    shutil.rmtree(copy / "checkpoints")
    (copy / "summary.json").unlink()
    logged = []
    train(None, copy, resume=True, progress=False, log=logged.append)
    assert any("no checkpoint yet" in line for line in logged)
    assert (copy / "metrics.jsonl").read_text() == (tiny_run / "metrics.jsonl").read_text()


def test_finished_run_is_not_overwritten(tiny_run):
    from sacla_jax.rundir.layout import RunDirError

    config = preset("pendulum", **TINY)
    with pytest.raises(RunDirError, match="finished run.*--overwrite"):
        train(config, tiny_run, **quiet)
    with pytest.raises(RunDirError, match="already finished"):
        train(None, tiny_run, resume=True, **quiet)


def test_an_existing_run_needs_resume_or_overwrite_and_other_folders_are_never_replaced(tiny_run, tmp_path):
    from sacla_jax.rundir.layout import RunDirError, create_run_dir, prepare_run_dir

    config = preset("pendulum", **TINY)
    unfinished = tmp_path / "unfinished"
    shutil.copytree(tiny_run, unfinished)
    (unfinished / "summary.json").unlink()
    with pytest.raises(RunDirError, match="holds an existing run; use --resume"):
        prepare_run_dir(unfinished, config, resume=False, overwrite=False)
    assert prepare_run_dir(unfinished, config, resume=False, overwrite=True) == config
    assert (unfinished / "metrics.jsonl").is_file()  # checking changes nothing
    create_run_dir(unfinished, config)
    assert sorted(p.name for p in unfinished.iterdir()) == ["config.json", "runs.json"]  # replaced
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "data.csv").write_text("1,2,3")
    for overwrite in (False, True):
        with pytest.raises(RunDirError, match="not empty and holds no run"):
            prepare_run_dir(precious, config, resume=False, overwrite=overwrite)
    assert (precious / "data.csv").read_text() == "1,2,3"
    with pytest.raises(RunDirError, match="not empty and holds no run"):
        create_run_dir(precious, config)
    assert (precious / "data.csv").read_text() == "1,2,3"


def test_overwrite_keeps_the_old_run_when_the_new_one_is_refused(tiny_run, tmp_path):
    # the replacement cannot start (its buffers would need ~TBs): the finished run must survive
    from sacla_jax.core.config import ConfigError

    finished = tmp_path / "finished"
    shutil.copytree(tiny_run, finished)
    before = sorted(p.name for p in finished.iterdir())
    huge = preset("pendulum", **{**TINY, "buffer_size": 10**11, "total_steps": 10**11})
    with pytest.raises(ConfigError, match="memory: "):
        train(huge, finished, overwrite=True, **quiet)
    assert sorted(p.name for p in finished.iterdir()) == before
    assert (finished / "metrics.jsonl").read_text() == (tiny_run / "metrics.jsonl").read_text()


def test_resume_refuses_a_finished_run_without_checkpoints(tiny_run, tmp_path):
    # as brought back from a GPU machine (export/ only), or with its checkpoints pruned:
    # resuming must not retrain it from step 0 over its metrics
    from sacla_jax.rundir.layout import RunDirError

    finished = tmp_path / "finished"
    shutil.copytree(tiny_run, finished, ignore=shutil.ignore_patterns("checkpoints"))
    with pytest.raises(RunDirError, match="already finished \\(300 steps\\)"):
        train(None, finished, resume=True, **quiet)
    assert (finished / "metrics.jsonl").read_text() == (tiny_run / "metrics.jsonl").read_text()
    (finished / "summary.json").write_text('{"steps": 3')  # cut short: named, not a traceback
    with pytest.raises(RunDirError, match="summary.json: unreadable"):
        train(None, finished, resume=True, **quiet)


def test_resume_drops_a_metrics_row_cut_short_and_names_a_corrupt_one(tiny_run, tmp_path):
    from sacla_jax.rundir.layout import RunDirError, truncate_metrics

    path = tmp_path / "metrics.jsonl"
    whole = (tiny_run / "metrics.jsonl").read_text()
    path.write_text(whole + '{"step": 450, "run": 0, "critic_lo')  # killed inside a write
    notes = []
    truncate_metrics(path, 300, notes.append)
    assert path.read_text() == whole and len(notes) == 1 and "cut short" in notes[0]
    lines = whole.splitlines()
    path.write_text("\n".join(lines[:2] + ["garbage"] + lines[2:]) + "\n")
    with pytest.raises(RunDirError, match="metrics.jsonl: line 3 is not a metrics row"):
        truncate_metrics(path, 300, notes.append)


def test_export_and_load_round_trip(tiny_run, tmp_path):
    import sacla_jax
    from sacla_jax.core.networks import deterministic_action
    from sacla_jax.rundir.export import export_run, load_run_state

    out = export_run(tiny_run, tmp_path / "export")
    model = sacla_jax.load(out, run=3)
    assert model.run == {"run": 3, "method": "sacla:0.5", "beta": 0.5, "seed": 1}
    obs = jnp.array([[0.0, 0.1, 0.0, -0.2], [0.0, -0.05, 0.3, 0.1]])
    config, trainer, state, step = load_run_state(tiny_run)
    assert step == 300
    actor = jax.tree_util.tree_map(lambda x: x[3], state.runs.learner.params.actor)
    expected = deterministic_action(trainer.nets.actor.apply(actor, obs))
    np.testing.assert_allclose(model.policy(obs), expected, atol=1e-6)
    # V and the WM are run 3's own (run 2 is the other sacla:0.5 seed: its nets differ)
    params = state.runs.learner.params
    nets = trainer.nets
    g = trainer.env.equilibrium(obs)
    action = jnp.array([[0.5], [-0.3]])
    wm_mean, wm_std = model.wm(obs, action)
    for r, close in ((3, True), (2, False)):
        run = jax.tree_util.tree_map(lambda x, r=r: x[r], params)
        v = nets.nlf.apply(run.nlf, obs, g)
        mean, log_std = nets.wm.apply(run.wm, obs, action)
        for got, want in ((model.V(obs), v), (wm_mean, mean), (wm_std, jnp.exp(log_std))):
            assert np.allclose(got, want, rtol=1e-5, atol=1e-7) == close
    with pytest.raises(FileExistsError):
        export_run(tiny_run, out)
    with pytest.raises(ValueError, match="run: 9 out of range"):
        sacla_jax.load(out, run=9)


def test_mismatched_checkpoint_names_the_entry(tiny_run, tmp_path):
    from sacla_jax.rundir.checkpoint import CheckpointError, restore_state

    config = preset("pendulum", methods=("sac", "sacla:0.5"), seeds=2, **{**TINY, "critic_hidden": (32,)})
    trainer = make_train(config)
    like = jax.eval_shape(lambda: trainer.init(run_keys(config)))
    with pytest.raises(CheckpointError, match=r"critic.*shape \(4, 2, 16\).*expected \(4, 2, 32\)"):
        restore_state(tiny_run / "checkpoints", like)


def test_nan_in_one_run_is_flagged_and_the_others_go_on():
    from sacla_jax.core.config import run_hyperparams
    from sacla_jax.core.trainer import HEALTH_QUANTITIES

    config = preset("pendulum", methods=("sac", "sacla:0.5"), seeds=2, **TINY)
    trainer = make_train(config)
    hp = run_hyperparams(config)
    hp = hp._replace(critic_lr=hp.critic_lr.at[2].set(1e38))  # run 2 diverges
    state = trainer.init(run_keys(config), hp)
    state, _ = trainer.run_chunk(state, 150)
    at_150 = jax.device_get(state.runs.learner.params)
    assert bool(jax.device_get(state.runs.health.failed[2]))  # diverged on its first gradient steps
    state, _ = trainer.run_chunk(state, 150)
    health = jax.device_get(state.runs.health)
    assert list(health.failed) == [False, False, True, False]
    assert config.learning_starts <= health.step[2] <= 150
    assert HEALTH_QUANTITIES[health.quantity[2]] in ("critic_loss", "actor_loss", "shaped_reward")
    params = jax.device_get(state.runs.learner.params)
    # The failed run is frozen at its last finite values: no update after it failed.
    for frozen, before in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(at_150), strict=True):
        assert np.all(np.isfinite(frozen[2])) and np.array_equal(frozen[2], before[2])
    # The others train exactly as they do beside a healthy run 2 (same program and keys).
    healthy, _ = trainer.run_chunk(trainer.init(run_keys(config), run_hyperparams(config)), 300)
    healthy = jax.device_get(healthy.runs.learner.params)
    for ours, reference in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(healthy), strict=True):
        np.testing.assert_allclose(ours[[0, 1, 3]], reference[[0, 1, 3]], rtol=1e-6, atol=1e-7)


def test_same_config_and_seed_give_identical_metrics(tiny_run, tmp_path):
    config = preset("pendulum", methods=("sac", "sacla:0.5"), seeds=2, **TINY)
    train(config, tmp_path / "again", **quiet)
    assert (tmp_path / "again" / "metrics.jsonl").read_text() == (tiny_run / "metrics.jsonl").read_text()


def test_runs_are_sharded_over_the_host_devices(tiny_run):
    config = preset("pendulum", methods=("sac", "sacla:0.5"), seeds=2, **TINY)
    trainer = make_train(config)
    assert trainer.mesh.devices.size == min(len(jax.devices()), 4)
    odd = make_train(preset("pendulum", methods=("sac", "sacla:0.5", "polyc:0.5"), seeds=1, **TINY))
    assert odd.num_padded % odd.mesh.devices.size == 0 and odd.num_padded >= 3


def test_tensorboard_event_files_per_run(tmp_path):
    config = preset("pendulum", methods=("sac", "sacla:0.5"), seeds=2, **TINY)
    train(config, tmp_path / "tb", tensorboard=True, **quiet)
    folders = sorted(p.name for p in (tmp_path / "tb" / "tensorboard").iterdir())
    assert folders == ["run000_sac_seed0", "run001_sac_seed1", "run002_sacla0.5_seed0", "run003_sacla0.5_seed1"]
    for folder in (tmp_path / "tb" / "tensorboard").iterdir():
        events = list(folder.glob("events.out.tfevents.*"))
        assert len(events) == 1 and events[0].stat().st_size > 200
        assert b"critic_loss" in events[0].read_bytes() and b"episode_return" in events[0].read_bytes()


def test_three_runs_on_two_devices_pad_to_four_and_report_three(tiny_run, tmp_path):
    # 3 runs over the 2 host devices of a 2-core machine are padded with a copy of run 2;
    # run 2 diverges (critic_lr 1e38), and its copy must not be reported anywhere.
    from sacla_jax.rundir.export import export_run, load_run_params, load_run_state, read_export

    if len(jax.devices()) < 2:
        pytest.skip("needs 2 host devices (sacla_jax exposes one per core)")
    config = preset("pendulum", methods=("sac",), seeds=1, sweep=(("critic_lr", (3e-4, 1e-3, 1e38)),), **TINY)
    trainer = make_train(config)
    assert (trainer.mesh.devices.size, trainer.num_padded) == (2, 4)
    out = tmp_path / "odd"
    logged = []
    summary = train(config, out, progress=False, log=logged.append)

    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["run"] for r in rows] == [0, 1, 2, 0, 1, 2]
    assert [r["failed"] for r in rows[3:]] == [False, False, True]
    failed = rows[-1]
    assert config.learning_starts <= failed["failed_step"] <= 150
    assert failed["failed_quantity"] in ("critic_loss", "actor_loss", "shaped_reward")
    assert [f["run"] for f in summary["failed_runs"]] == [2] and summary["runs"] == len(summary["final"]) == 3
    assert json.loads((out / "summary.json").read_text())["failed_runs"] == summary["failed_runs"]
    assert sum("FAILED" in line for line in logged) == 1 and "run 2 (sac critic_lr=1e+38" in "".join(logged)

    # the failed run's updates stopped: its parameters at 150 and 300 are the same, finite
    _, _, at_150, _ = load_run_state(out, 150)
    _, _, at_300, _ = load_run_state(out)
    for a, b in zip(*(jax.tree_util.tree_leaves(s.runs.learner.params) for s in (at_150, at_300)), strict=True):
        np.testing.assert_array_equal(a[2], b[2])
        assert np.all(np.isfinite(b[2]))
    # run 0 is tiny_run's run 0 (sac, seed 0, the default critic_lr): padding changed nothing
    _, _, tiny, _ = load_run_state(tiny_run)
    for a, b in zip(*(jax.tree_util.tree_leaves(s.runs.learner.params) for s in (at_300, tiny)), strict=True):
        np.testing.assert_allclose(a[0], b[0], atol=1e-5, rtol=1e-5)
    # the export and what evaluate reads (roa_points.npz's per-run rows) hold the 3 runs
    _, runs, tree, _ = read_export(export_run(out, tmp_path / "export"))
    assert len(runs) == 3 and {x.shape[0] for x in jax.tree_util.tree_leaves(tree)} == {3}
    _, _, params, _ = load_run_params(out)
    assert {x.shape[0] for x in jax.tree_util.tree_leaves(params)} == {3}


def test_a_half_written_checkpoint_is_passed_over_on_resume(tiny_run, tmp_path):
    # Killed while writing checkpoint 300: orbax's temporary folder is all there is of it.
    copy = tmp_path / "copy"
    shutil.copytree(tiny_run, copy)
    shutil.rmtree(copy / "checkpoints" / "300")
    (copy / "summary.json").unlink()
    partial = copy / "checkpoints" / "300.orbax-checkpoint-tmp-1765000000"
    (partial / "default").mkdir(parents=True)
    (partial / "default" / "_METADATA").write_text('{"tree_metadata": {".runs.buf')  # cut short
    assert latest_step(copy / "checkpoints") == 150
    train(None, copy, resume=True, **quiet)
    assert latest_step(copy / "checkpoints") == 300
    assert (copy / "metrics.jsonl").read_text() == (tiny_run / "metrics.jsonl").read_text()


def test_atomic_writes_keep_the_old_file_when_the_rename_fails(tmp_path, monkeypatch):
    from pathlib import Path

    from sacla_jax.rundir.files import write_json_atomic, write_npz_atomic
    from sacla_jax.rundir.layout import truncate_metrics

    metrics = tmp_path / "metrics.jsonl"
    rows = "".join(json.dumps({"step": s, "run": 0}) + "\n" for s in (150, 300))
    metrics.write_text(rows)
    write_json_atomic(tmp_path / "summary.json", {"steps": 150})
    write_npz_atomic(tmp_path / "roa_points.npz", {"v": np.ones(3)})

    def fail(self, target):
        raise OSError("disk full (simulated)")

    with monkeypatch.context() as patch:
        patch.setattr(Path, "replace", fail)
        for write in (lambda: truncate_metrics(metrics, 150),
                      lambda: write_json_atomic(tmp_path / "summary.json", {"steps": 300}),
                      lambda: write_npz_atomic(tmp_path / "roa_points.npz", {"v": np.zeros(3)})):
            with pytest.raises(OSError, match="simulated"):
                write()
    assert metrics.read_text() == rows
    assert json.loads((tmp_path / "summary.json").read_text()) == {"steps": 150}
    np.testing.assert_array_equal(np.load(tmp_path / "roa_points.npz")["v"], np.ones(3))
    truncate_metrics(metrics, 150)
    assert [json.loads(line)["step"] for line in metrics.read_text().splitlines()] == [150]


def test_the_buffer_stores_truncation_as_not_terminated(pendulum):
    # Episodes cut at 3 steps (a time limit, the pole still up): the trainer must store
    # the env's `terminated` (0, so the critic bootstraps), not `done` (1).
    from brax.envs.base import Wrapper

    class TruncateAt3(Wrapper):
        def step(self, state, action):
            state = self.env.step(state, action)
            truncated = (state.info["steps"] >= 3).astype(jnp.float32)
            return state.replace(done=jnp.maximum(state.done, truncated),
                                 info={**state.info, "truncated": truncated})

    config = preset("pendulum", methods=("sac",), seeds=1, eval_estimators=(), **TINY)
    trainer = make_train(config, env=TruncateAt3(pendulum))
    state, metrics = trainer.run_chunk(trainer.init(run_keys(config)), 30)
    done = np.asarray(metrics["episode_done"][:, 0]) > 0
    stored = jax.device_get(state.runs.buffer.data)
    # (random actions may tip the pole past 0.2 rad within 3 steps: a real termination)
    fell = np.abs(stored.next_obs[0, :30, 1]) > pendulum.theta_limit
    np.testing.assert_array_equal(stored.terminated[0, :30], fell.astype(np.float32))
    assert (done & ~fell).sum() >= 3  # truncations, stored as not terminated


def test_a_non_finite_observation_flags_the_run_at_its_step(pendulum):
    # The env itself goes wrong (an observation of NaN at the third step of an episode),
    # before any gradient step: the run is flagged with the quantity "observation".
    from brax.envs.base import Wrapper

    from sacla_jax.core.trainer import HEALTH_QUANTITIES

    class NaNAtStep3(Wrapper):
        def step(self, state, action):
            state = self.env.step(state, action)
            return state.replace(obs=jnp.where(state.info["steps"] == 3, jnp.nan, state.obs))

    config = preset("pendulum", methods=("sac",), seeds=1, eval_estimators=(), **TINY)
    trainer = make_train(config, env=NaNAtStep3(pendulum))
    state, _ = trainer.run_chunk(trainer.init(run_keys(config)), 10)
    health = jax.device_get(state.runs.health)
    assert bool(health.failed[0]) and int(health.step[0]) == 3
    assert HEALTH_QUANTITIES[int(health.quantity[0])] == "observation"


def test_a_run_directory_takes_one_trainer_at_a_time(tiny_run, tmp_path, lock_holder):
    # A second `train --resume` while a live process holds the lock must change nothing. A
    # lock file nobody holds is stale whatever it says: left by a process that was killed
    # (SIGKILL, a restarted machine), cut short, or naming a live pid (pids are reused).
    import os
    import signal
    import socket

    from sacla_jax.rundir.layout import RunDirError
    from sacla_jax.rundir.lock import lock_path

    copy = tmp_path / "copy"
    shutil.copytree(tiny_run, copy)
    shutil.rmtree(copy / "checkpoints" / "300")
    (copy / "summary.json").unlink()
    lock = lock_path(copy)
    assert lock == tmp_path.resolve() / ".copy.lock"
    other = lock_holder(copy)
    before = {p.name: p.read_bytes() for p in copy.iterdir() if p.is_file()}
    with pytest.raises(RunDirError, match=rf"in use by process {other.pid} \(train, since .*kill -INT {other.pid}"):
        train(None, copy, resume=True, **quiet)
    assert {p.name: p.read_bytes() for p in copy.iterdir() if p.is_file()} == before
    assert latest_step(copy / "checkpoints") == 150 and lock.is_file()  # not ours to remove
    other.send_signal(signal.SIGKILL)  # no clean-up: its lock file stays, naming it
    other.wait()
    assert json.loads(lock.read_text())["pid"] == other.pid
    train(None, copy, resume=True, **quiet)  # its lock is stale
    assert (copy / "metrics.jsonl").read_text() == (tiny_run / "metrics.jsonl").read_text()
    assert not lock.exists()  # released at the end
    for stale in ('{"pid": ', json.dumps({"pid": os.getpid(), "host": socket.gethostname()})):
        lock.write_text(stale)  # cut short while written; a live (reused) pid that holds nothing
        (copy / "summary.json").unlink()
        shutil.rmtree(copy / "checkpoints" / "300")
        train(None, copy, resume=True, **quiet)
        assert not lock.exists() and os.path.isfile(copy / "summary.json")


@pytest.mark.parametrize("left", [None, "stale"])
def test_the_run_lock_admits_one_of_many_processes_at_once(tmp_path, left):
    # Six processes ask for one run directory's lock at the same moment and hold it for a
    # second: exactly one may get it, and it is gone once that one is done. Also when they
    # find a stale lock file, which each could otherwise take over from the others.
    import subprocess
    import sys
    import time

    from sacla_jax.rundir.lock import lock_path

    script = (
        "import sys, time\n"
        "from sacla_jax.rundir.lock import hold\n"
        "time.sleep(max(0.0, float(sys.argv[2]) - time.time()))\n"
        "try:\n"
        "    with hold(sys.argv[1], RuntimeError):\n"
        "        print('got', flush=True); time.sleep(1.5)\n"
        "except RuntimeError as err:\n"
        "    print('refused', err)\n"
    )
    if left:
        lock_path(tmp_path / "run").write_text(json.dumps({"pid": 2**22 + 1, "host": "here"}))
    start = str(time.time() + 2.0)  # all of them past their imports by then
    procs = [subprocess.Popen([sys.executable, "-c", script, str(tmp_path / "run"), start], stdout=subprocess.PIPE,
                              text=True) for _ in range(6)]
    outs = [p.communicate(timeout=60)[0] for p in procs]
    assert sorted(o.split()[0] for o in outs) == ["got"] + ["refused"] * 5, outs
    assert all("in use by process" in o for o in outs if o.startswith("refused"))
    assert not lock_path(tmp_path / "run").exists() and list(tmp_path.iterdir()) == []


def test_the_command_line_exits_0_when_done_and_130_when_interrupted(tmp_path):
    """A finished run: status 0, the method table and the next commands; SIGINT during a
    longer one: status 130 with its checkpoint at the last row. In a log file the progress is
    plain lines (no carriage return) that move within a log interval."""
    import signal
    import subprocess
    import sys
    import time

    repo = Path(__file__).resolve().parents[1]
    args = ["--env", "pendulum", "--set", "learning_starts=100", "--set", "batch_size=32",
            "--set", "actor_hidden=[16]", "--set", "critic_hidden=[16]", "--set", "nlf_hidden=[8]",
            "--set", "wm_hidden=[8]", "--set", "log_every=1000", "--set", "eval_estimators=[]",
            "--set", "buffer_size=300", "--progress-interval", "0.001"]

    def cli(out, steps):
        return subprocess.Popen([sys.executable, "-m", "sacla_jax", "train", *args, "--steps", str(steps),
                                 "--out", str(out)], cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)

    done = cli(tmp_path / "done", 2000)
    out, err = done.communicate(timeout=600)
    assert done.returncode == 0, out + err
    assert "sacla:0.5" in out and "return" in out and f"next: sacla-jax evaluate {tmp_path / 'done'}" in out
    assert "\r" not in err
    steps = {int(m) for m in re.findall(r"\[training\] step (\d+)/2000", err)}
    assert len({s for s in steps if 0 < s < 1000}) >= 3, err  # within the first log interval, not at its end

    run = tmp_path / "stopped"
    proc = cli(run, 100_000)
    deadline = time.time() + 300
    while not ((run / "metrics.jsonl").is_file() and (run / "metrics.jsonl").read_text()):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, out + err
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["step"]
    assert latest_step(run / "checkpoints") == last < 100_000 and not (run / "summary.json").exists()


def _train_cert(methods):
    config = preset("pendulum", methods=methods, seeds=1, **{**TINY, "total_steps": 300}, cert_domain_batch=16,
                    cert_cex_batch=8)
    trainer = make_train(config)
    state = trainer.init(run_keys(config))
    start = np.asarray(state.runs.learner.cex)[: config.num_runs]
    state, metrics = trainer.run_chunk(state, 300)
    return config, start, state, metrics


def _check_cert_runs(pendulum, config, start, state, metrics):
    r = config.num_runs
    assert start.shape == (r, 8, 4)
    cex = np.asarray(state.runs.learner.cex)[:r]
    lo, hi = pendulum.certificate_domain()
    assert np.all(cex >= lo - 1e-6) and np.all(cex <= hi + 1e-6)
    assert not np.allclose(cex[-1], start[-1])  # moved (and partly redrawn) by the cert run
    # the share of domain samples where V falls by less than kappa V: logged for every run of
    # a cert program (a SAC run's V is measured too, though it does not learn from it)
    violation = np.asarray(metrics["cert_violation"])[-50:, :r]
    assert np.all((violation >= 0) & (violation <= 1)) and violation[:, 1:].max() > 0
    assert not np.any(np.asarray(state.runs.health.failed)[:r])
    for name in ("nlf_loss", "critic_loss"):
        assert np.all(np.isfinite(np.asarray(metrics[name])[:, :r])), name


def test_cert_methods_train_beside_the_papers_in_one_program(pendulum):
    """A cert run trains in the same vmapped program as SAC: finite, its counterexamples move
    and stay in the env's certificate domain, the violation share is logged."""
    _check_cert_runs(pendulum, *_train_cert(("sac", "cert:0.5")))


@pytest.mark.slow
def test_cert_with_the_true_step_lie_derivative_trains(pendulum):
    # the env's step inside the NLF update and the counterexamples' ascent: a long compile
    _check_cert_runs(pendulum, *_train_cert(("cert:0.5", "cert:0.5:no-cex+true-lie")))
