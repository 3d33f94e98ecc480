"""Bad input fails early with a message naming the field, value or file; nothing is lost."""

import json
from pathlib import Path

import pytest

from sacla_jax.cli import main
from sacla_jax.core.config import Config, ConfigError, parse_method, preset

BAD_CLI = [
    (["train", "--env", "cartpole"], "env: unknown environment 'cartpole'"),
    (["train", "--methods", "sacla:1.5"], "beta must lie in \\[0, 1\\]"),
    (["train", "--methods", "sacla:abc"], "beta 'abc' is not a number"),
    (["train", "--methods", "ppo"], "unknown method 'ppo'"),
    (["train", "--methods", "sac:0.5"], "sac takes no beta"),
    (["train", "--methods", ","], "methods: give at least one method"),
    (["train", "--seeds", "0"], "seeds: must be >= 1, got 0"),
    (["train", "--steps", "50"], "total_steps: 50 must exceed learning_starts"),
    (["train", "--steps", "0"], "total_steps: must be >= 1"),
    (["train", "--set", "batch_size=512", "--steps", "300"], "batch_size: 512 exceeds the buffer capacity 300"),
    (["train", "--set", "gamma=1.5"], "gamma: must lie in \\[0.0, 1.0\\), got 1.5"),
    (["train", "--set", "tau=0"], "tau: must lie in \\(0.0, 1.0\\]"),
    (["train", "--set", "actor_lr=-1"], "actor_lr: must be a positive finite number"),
    (["train", "--set", "nlf_lr=nan"], "nlf_lr: must be a number"),
    (["train", "--set", "nlf_form=cubic"], "nlf_form: 'cubic'; allowed: abs, quadratic"),
    (["train", "--set", "lie_estimator=median"], "lie_estimator: 'median'"),
    (["train", "--set", "lie_samples=0"], "lie_samples: must be >= 1"),
    (["train", "--set", "critic_hidden=[256, -1]"], "critic_hidden: need a non-empty tuple of positive ints"),
    (["train", "--set", "batch_size=12.5"], "batch_size: must be an integer, got 12.5"),
    (["train", "--set", "learning_rate=1"], "learning_rate: unknown config field"),
    (["train", "--set", "eval_estimators=[\"oracle\"]"], "eval_estimators"),
    (["train", "--set", "matmul_precision=float64"], "matmul_precision: 'float64'"),
    (["train", "--set", "sac_dtype=float16"], "sac_dtype: 'float16'; allowed: float32, bfloat16"),
    (["train", "--set", "log_std_min=3"], "log_std_min: 3 must be below log_std_max"),
    (["train", "--set", "wm_min_log_std=1"], "wm_min_log_std: 1 must be below wm_max_log_std 0.5"),
    (["train", "--set", "wm_max_log_std=nan"], "wm_max_log_std: must be a finite number, got nan"),
    (["train", "--set", "log_std_min=-inf"], "log_std_min: must be a finite number"),
    (["train", "--set", "nlf_eps=0"], "nlf_eps: must be a positive finite number, got 0"),
    (["train", "--set", "init_alpha=inf"], "init_alpha: must be a positive finite number, got inf"),
    (["train", "--seed-offset", "-1"], "seed_offset: must be >= 0, got -1"),
    (["train", "--set", "seed_offset=2"], "seed_offset: set it with --seed-offset, not --set"),
    (["train", "--set", "seeds=5"], "seeds: set it with --seeds, not --set"),
    (["train", "--set", "total_steps=5000"], "total_steps: set it with --steps, not --set"),
    (["train", "--set", "max_devices=-1"], "max_devices: must be >= 0, got -1"),
    (["train", "--set", "buffer_size=0"], "buffer_size: must be >= 1, got 0"),
    (["train", "--sweep", "nlf_lr=1e-3,3e-4,1e-3"], "sweep: nlf_lr lists 0.001 more than once"),
    (["train", "--resume", "/nonexistent/run"], "no config.json there"),
    # --resume continues the run's own config.json: any other training flag would be ignored
    (["train", "--resume", "runs/x", "--steps", "400000"], "--steps: cannot be given with --resume"),
    (["train", "--resume", "runs/x", "--out", "runs/y"], "--out: cannot be given with --resume"),
    (["train", "--resume", "runs/x", "--set", "nlf_lr=1e-3"], "--set: cannot be given with --resume"),
    (["train", "--resume", "runs/x", "--seeds", "5"], "--seeds: cannot be given with --resume"),
    (["train", "--resume", "runs/x", "--overwrite"], "--overwrite: cannot be given with --resume"),
    (["export", "/nonexistent/run"], "no config.json"),
    (["merge", "out", "/nonexistent/a", "/nonexistent/b"], "RUN: /nonexistent/a does not exist"),
    (["merge", "out", "/nonexistent/a"], "at least two run directories"),
    (["train", "--config", "/nonexistent/grid.json"], "--config: cannot read /nonexistent/grid.json"),
    (["train", "--progress-interval", "0"], "--progress-interval: must be a positive number"),
    (["train", "--resume", "runs/x", "--config", "a.json"], "--config: cannot be given with --resume"),
    (["config", "--env", "cartpole"], "--env: unknown environment 'cartpole'"),
    (["evaluate"], "RUN: none given and no run directory under runs/"),
    (["plot"], "RUN: none given and no run directory under runs/"),
]


@pytest.mark.parametrize("argv, message", BAD_CLI, ids=[" ".join(a) for a, _ in BAD_CLI])
def test_bad_cli_input_names_the_field(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written anywhere
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"sacla-jax {argv[0]}: error: ")
    import re

    assert re.search(message, err), err
    assert not any(tmp_path.iterdir()), "a failed start must leave nothing behind"


def test_config_from_dict_rejects_unknown_and_bad_fields():
    with pytest.raises(ConfigError, match="buffer_sise: unknown config field"):
        Config.from_dict({"buffer_sise": 10})
    with pytest.raises(ConfigError, match="tau"):
        Config.from_dict({**Config().to_dict(), "tau": 2.0})
    assert Config.from_dict(json.loads(preset("fetch_reach").to_json())) == preset("fetch_reach")


def test_method_weights():
    assert parse_method("sac").weights == (1.0, 0.0, 0.0)
    assert parse_method("sacla").weights == (0.5, 0.5, 0.0)
    assert parse_method("SACLA:1").weights == (0.0, 1.0, 0.0)
    assert parse_method("polyc:0.25").weights == (0.75, 0.0, 0.25)


def test_corrupt_checkpoint_gives_a_clear_error(tmp_path):
    from sacla_jax.rundir.checkpoint import CheckpointError, restore_state, save_state

    state = {"a": __import__("jax").numpy.ones(3)}
    save_state(tmp_path / "ck", 5, state)
    for f in (tmp_path / "ck" / "5").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match=str(tmp_path / "ck")):
        restore_state(tmp_path / "ck", state)
    with pytest.raises(CheckpointError, match="no checkpoint folder"):
        restore_state(tmp_path / "missing", state)


def test_help_shows_examples(capsys):
    for argv in (["--help"], ["train", "--help"], ["export", "--help"], ["evaluate", "--help"], ["plot", "--help"],
                 ["merge", "--help"]):
        with pytest.raises(SystemExit):
            main(argv)
        assert "examples:" in capsys.readouterr().out


def test_padded_runs_reload_on_another_mesh(tmp_path):
    """5 runs padded to 6 for 2 devices are stored as 5 and reload padded to 8 (4 devices)
    or unpadded (1 device); a pre-fix checkpoint stored with its padding reads back too."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sacla_jax.core.sharding import pad_runs
    from sacla_jax.core.trainer import TrainState
    from sacla_jax.rundir.checkpoint import CheckpointError, restore_state, save_state

    real = {"w": jnp.arange(5 * 3, dtype=jnp.float32).reshape(5, 3), "k": jnp.arange(5)}
    trained_on_2 = TrainState(pad_runs(real, 6), jnp.asarray(7))
    save_state(tmp_path / "new", 1, trained_on_2, num_runs=5)
    save_state(tmp_path / "old", 1, trained_on_2)  # as written before padding was stripped
    for folder in ("new", "old"):
        for padded in (5, 8):
            like = TrainState(pad_runs(jax.tree_util.tree_map(jnp.zeros_like, real), padded), jnp.asarray(0))
            state, _ = restore_state(tmp_path / folder, like, num_runs=5)
            want = pad_runs(real, padded)
            assert state.runs["w"].shape == (padded, 3)
            np.testing.assert_array_equal(state.runs["w"], want["w"])
            np.testing.assert_array_equal(state.runs["k"], want["k"])
            assert int(state.step) == 7
    # stored without padding: exactly 5 runs on disk; without num_runs the count must match
    restore_state(tmp_path / "new", TrainState(real, jnp.asarray(0)))
    with pytest.raises(CheckpointError, match="shape"):
        restore_state(tmp_path / "old", TrainState(real, jnp.asarray(0)))


CORRUPT_FILES = [
    # (command, file that is corrupt, what the error must say); each fails before any compile
    ("export", "config.json", "config.json: unreadable"),
    ("evaluate", "config.json", "config.json: unreadable"),
    ("plot", "roa.json", "RUN: .*roa.json: unreadable"),
    ("plot", "metrics.jsonl", "RUN: .*metrics.jsonl: line 2 is not a metrics row"),
]


@pytest.mark.parametrize("command, name, message", CORRUPT_FILES, ids=[f"{c}-{n}" for c, n, _ in CORRUPT_FILES])
def test_corrupt_run_file_is_named(command, name, message, capsys, tmp_path):
    import re

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(Config().to_json())
    (run / "runs.json").write_text("[]")
    (run / "metrics.jsonl").write_text('{"step": 1000}\n')
    corrupt = {"metrics.jsonl": '{"step": 1000}\n{"step": 20', "roa.json": '{"methods": {'}
    (run / name).write_text(corrupt.get(name, '{"env": "pendulum", '))  # cut short mid-write
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert main([command, str(run)]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before, "nothing may change"


def test_evaluate_refuses_a_run_directory_another_evaluation_holds(tmp_path, capsys, lock_holder):
    # two evaluations would write roa.json and roa_points.npz over each other; a trainer
    # on the directory does not stop one (a checkpoint can be evaluated while training goes on)
    from tests.rundir.test_merge import fake_run

    run = fake_run(tmp_path / "run", evaluated=False)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    other = lock_holder(run, "evaluate")
    assert main(["evaluate", str(run)]) == 2
    assert f"run is in use by process {other.pid} (evaluate, since " in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    other.kill()
    other.wait()
    lock_holder(run)  # a trainer: evaluate goes on to load the run (this fake has no checkpoint)
    assert main(["evaluate", str(run)]) == 2
    err = capsys.readouterr().err
    assert "in use" not in err and "checkpoint" in err


# --------------------------------------------------------------------------------------
# Configuration a user can discover and load; exit statuses


def test_a_config_file_sets_fields_and_the_flags_beside_it_win(tmp_path):
    from sacla_jax.cli.parsers import build_parser
    from sacla_jax.cli.train_cmd import config_from_args

    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps({"about": "a note", "env": "fetch_reach", "methods": ["sac", "polyc:0.5"],
                                "seeds": 3, "total_steps": 5000, "nlf_lr": 1e-4}))
    parse = build_parser("test").parse_args
    config = config_from_args(parse(["train", "--config", str(grid)]))
    assert (config.env, config.methods, config.seeds, config.total_steps, config.nlf_lr) == (
        "fetch_reach", ("sac", "polyc:0.5"), 3, 5000, 1e-4)
    assert config.eval_estimators == preset("fetch_reach").eval_estimators  # the env's preset below the file
    config = config_from_args(parse(["train", "--config", str(grid), "--seeds", "2", "--set", "nlf_lr=3e-3"]))
    assert (config.seeds, config.nlf_lr, config.methods) == (2, 3e-3, ("sac", "polyc:0.5"))
    toml = tmp_path / "grid.toml"
    toml.write_text('env = "pendulum"\nmethods = ["sacla:1"]\nactor_hidden = [32, 32]\n')
    config = config_from_args(parse(["train", "--config", str(toml)]))
    assert (config.env, config.methods, config.actor_hidden) == ("pendulum", ("sacla:1",), (32, 32))
    bad = tmp_path / "bad.json"
    bad.write_text('{"seeds": 2,}')
    with pytest.raises(ConfigError, match="bad.json is not valid JSON"):
        config_from_args(parse(["train", "--config", str(bad)]))
    bad.write_text('{"sedes": 2}')
    with pytest.raises(ConfigError, match="sedes: unknown config field"):
        config_from_args(parse(["train", "--config", str(bad)]))


def test_the_papers_grid_configs_load():
    from sacla_jax.cli.parsers import build_parser
    from sacla_jax.cli.train_cmd import config_from_args

    root = Path(__file__).resolve().parents[1] / "experiments" / "configs"
    for path in sorted(root.glob("*.json")):
        config = config_from_args(build_parser("test").parse_args(["train", "--config", str(path)]))
        assert config.num_runs >= 4, path


def test_every_config_field_is_listed_with_type_value_and_meaning(capsys):
    import dataclasses

    assert main(["config", "--env", "fetch_reach"]) == 0
    out = capsys.readouterr().out.splitlines()
    listed = {line.split()[0]: line for line in out[1:]}
    assert set(listed) == {f.name for f in dataclasses.fields(Config)}
    assert all(len(line.split()) >= 4 for line in listed.values()), "a field without type, value or meaning"
    assert "320000" in listed["total_steps"] and '["wm_sample", "wm_mean"]' in listed["eval_estimators"]
    assert main(["config", "--json"]) == 0
    assert Config.from_dict(json.loads(capsys.readouterr().out)) == Config()


def test_train_help_lists_every_field(capsys):
    import dataclasses

    with pytest.raises(SystemExit) as exit_:
        main(["train", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    missing = [f.name for f in dataclasses.fields(Config) if f"\n  {f.name} " not in out]
    assert not missing, missing


def test_version(capsys):
    import sacla_jax

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.strip() == f"sacla-jax {sacla_jax.__version__}"


def test_an_unexpected_error_is_one_line_and_exit_1_with_the_traceback_under_debug(capsys, monkeypatch):
    import sacla_jax.cli as cli

    def broken(args):
        raise RuntimeError("the disk caught fire")

    monkeypatch.setattr(cli, "_commands", lambda: {"config": broken})
    assert main(["config"]) == 1
    err = capsys.readouterr().err
    assert err == "sacla-jax config: failed: RuntimeError: the disk caught fire (--debug for the traceback)\n"
    assert main(["config", "--debug"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and err.endswith("RuntimeError: the disk caught fire\n")
    monkeypatch.setenv("SACLA_JAX_DEBUG", "1")
    assert main(["config"]) == 1
    assert "Traceback" in capsys.readouterr().err


def test_latest_run_is_the_one_whose_training_files_were_written_last(tmp_path):
    import os
    import time

    from sacla_jax.rundir.layout import latest_run

    assert latest_run(tmp_path) is None
    for i, name in enumerate(["a", "deep/b", "c"]):
        run = tmp_path / name
        run.mkdir(parents=True)
        for f in ("config.json", "runs.json"):
            (run / f).write_text("{}")
        os.utime(run / "config.json", (time.time() - 100 + i, time.time() - 100 + i))
    assert latest_run(tmp_path) == tmp_path / "c"
    (tmp_path / "deep/b/metrics.jsonl").write_text("")  # a resumed run writes its metrics: now the latest
    assert latest_run(tmp_path) == tmp_path / "deep/b"
    export = tmp_path / "deep/b/export"  # an export and a merge hold config.json but trained nothing
    export.mkdir()
    for f in ("config.json", "runs.json", "export.json"):
        (export / f).write_text("{}")
    merged = tmp_path / "m"
    merged.mkdir()
    for f in ("config.json", "runs.json", "merged_from.json"):
        (merged / f).write_text("{}")
    assert latest_run(tmp_path) == tmp_path / "deep/b"
