"""Faults with real processes (slow: `make test-slow`): SIGKILL at a random moment leaves
the last checkpoint intact and --resume finishes with the same metrics as an uninterrupted
run; SIGINT and SIGTERM checkpoint and exit with status 130; sharding over 4 host devices (6 runs, padded
to 8) changes nothing; at full size, a run gets the same bits in one program or two merged, on 1, 2 or 4
devices."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ARGS = [
    "--env", "pendulum", "--methods", "sac,sacla:0.5", "--steps", "600", "--no-progress",
    "--set", "learning_starts=100", "--set", "batch_size=32", "--set", "actor_hidden=[16]",
    "--set", "critic_hidden=[16]", "--set", "nlf_hidden=[8]", "--set", "wm_hidden=[8]",
    "--set", "log_every=100", "--set", "checkpoint_every=100", "--set", "eval_estimators=[]",
]
REPO = Path(__file__).resolve().parents[1]


def _cli(out: Path, *extra: str, env=None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "sacla_jax", "train", *ARGS, "--out", str(out), *extra],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def _wait_for_checkpoint(out: Path, proc: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        ckpts = out / "checkpoints"
        if ckpts.is_dir() and any(p.name.isdigit() for p in ckpts.iterdir()):
            return
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.2)
    raise AssertionError("no checkpoint appeared")


@pytest.mark.slow
def test_sigkill_then_resume_matches_uninterrupted_run(tmp_path):
    # 2000 steps, killed within 1 s of the first checkpoint: with the compile cache warm,
    # 600 steps once finished inside the 3 s this test used to wait, and nothing was killed.
    steps = ("--steps", "2000")
    reference = _cli(tmp_path / "ref", *steps)
    assert reference.wait(timeout=600) == 0, reference.stdout.read()

    victim = _cli(tmp_path / "killed", *steps)
    _wait_for_checkpoint(tmp_path / "killed", victim)
    time.sleep(random.uniform(0.0, 1.0))
    victim.send_signal(signal.SIGKILL)
    victim.wait()

    from sacla_jax.rundir.checkpoint import latest_step

    step = latest_step(tmp_path / "killed" / "checkpoints")
    assert step is not None and step < 2000
    resumed = subprocess.run(
        [sys.executable, "-m", "sacla_jax", "train", "--resume", str(tmp_path / "killed"), "--no-progress"],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"resumed {tmp_path / 'killed'} at step" in resumed.stdout
    ref = (tmp_path / "ref" / "metrics.jsonl").read_text()
    assert (tmp_path / "killed" / "metrics.jsonl").read_text() == ref


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_stop_signal_saves_a_checkpoint_and_exits_cleanly(tmp_path, signum):
    # Checkpoints only at the last step (4000), so any checkpoint before it is the stop's.
    out = tmp_path / "run"
    proc = _cli(out, "--steps", "4000", "--set", "checkpoint_every=4000")
    deadline = time.time() + 300
    while not ((out / "metrics.jsonl").is_file() and (out / "metrics.jsonl").read_text()):
        assert proc.poll() is None, proc.stdout.read()
        assert time.time() < deadline, "no metrics row within 300 s"
        time.sleep(0.1)
    proc.send_signal(signum)
    output, _ = proc.communicate(timeout=300)
    assert proc.returncode == 130, output  # interrupted, with its checkpoint written
    assert "interrupted at step" in output and "--resume" in output
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    from sacla_jax.rundir.checkpoint import latest_step

    assert latest_step(out / "checkpoints") == rows[-1]["step"] < 4000
    assert not (out / "summary.json").exists()


SHARD_SCRIPT = """
import sys, numpy as np, jax
from sacla_jax.core.config import preset
from sacla_jax.core.trainer import make_train, run_keys
config = preset("pendulum", methods=("sac", "sacla:0.5", "polyc:0.5"), seeds=2, total_steps=400,
                learning_starts=100, batch_size=32, actor_hidden=(16,), critic_hidden=(16,),
                nlf_hidden=(8,), wm_hidden=(8,), eval_estimators=())
trainer = make_train(config)
state, _ = trainer.run_chunk(trainer.init(run_keys(config)), 200)
leaves = jax.tree_util.tree_leaves(jax.device_get(state.runs.learner.params))
np.savez(sys.argv[1], devices=trainer.mesh.devices.size, padded=trainer.num_padded, *[x[:6] for x in leaves])
"""


@pytest.mark.slow
def test_sharded_over_4_devices_equals_one_device(tmp_path):
    results = {}
    for count in (1, 4):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={count}"}
        out = tmp_path / f"d{count}.npz"
        subprocess.run([sys.executable, "-c", SHARD_SCRIPT, str(out)], cwd=REPO, env=env, check=True, timeout=600)
        results[count] = np.load(out)
    # 6 runs over 4 devices: padded to 8, two per device (the padding never saved)
    assert int(results[1]["devices"]) == 1 and int(results[1]["padded"]) == 6
    assert int(results[4]["devices"]) == 4 and int(results[4]["padded"]) == 8
    for key in results[1].files:
        if key not in ("devices", "padded"):
            assert results[1][key].shape[0] == 6
            np.testing.assert_allclose(results[1][key], results[4][key], rtol=1e-5, atol=1e-5)


def _train_full_size(out: Path, methods: str, devices: int) -> dict:
    """Pendulum at the default (full-size) networks, 1500 steps, on `devices` host devices
    and 4 CPU threads whatever the device count (PJRT_NPROC; see the test below): its
    metrics.jsonl as {(step, run): row}."""
    env = {**os.environ, "PJRT_NPROC": "4", "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
    done = subprocess.run(
        [sys.executable, "-m", "sacla_jax", "train", "--env", "pendulum", "--methods", methods, "--seeds", "2",
         "--steps", "1500", "--set", "log_every=500", "--no-progress", "--out", str(out)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=1800,
    )
    assert done.returncode == 0 and f"on {devices} cpu device(s)" in done.stdout, done.stdout + done.stderr
    return _metrics_rows(out)


def _metrics_rows(out: Path) -> dict:
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return {(r["step"], r["run"]): r for r in rows}


def _assert_same_bits(got: dict, want: dict, what: str) -> None:
    assert got.keys() == want.keys(), what
    differ = []
    for key, row in want.items():
        for name, value in row.items():
            other = got[key][name]
            if other != value and not (value != value and other != other):  # NaN equals NaN here
                differ.append(f"{name} at (step, run) {key}: {other} vs {value}")
    assert not differ, f"{what}: {len(differ)} values differ, e.g. " + "; ".join(differ[:4])


@pytest.mark.slow
def test_full_size_runs_get_the_same_bits_in_any_layout(tmp_path):
    """What docs/reliability.md ("What a run depends on") claims on a CPU, at the default
    networks: 4 runs trained as one program on 1 device, on 4 devices, and as two programs
    (sac on 1 device, sacla:0.5 on 2) merged give the same metrics.jsonl, bit for bit (the
    CPU default runs_block 1). With --set runs_block=0 (one program over all runs) it fails
    at the first check: 143 of the 228 values differ, the losses from step 500 on, a run's
    episode return 85 against 11 at step 1500. The thread count is pinned because the
    threaded contraction of some dots depends on it (4 forced devices on a 2-core machine
    would otherwise bring 4 threads against 2)."""
    one = _train_full_size(tmp_path / "one", "sac,sacla:0.5", devices=1)
    _assert_same_bits(_train_full_size(tmp_path / "four", "sac,sacla:0.5", devices=4), one, "4 devices vs 1")
    _train_full_size(tmp_path / "sac", "sac", devices=1)
    _train_full_size(tmp_path / "sacla", "sacla:0.5", devices=2)
    merged = subprocess.run(
        [sys.executable, "-m", "sacla_jax", "merge", str(tmp_path / "merged"), str(tmp_path / "sac"),
         str(tmp_path / "sacla")], cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    assert merged.returncode == 0, merged.stdout + merged.stderr
    _assert_same_bits(_metrics_rows(tmp_path / "merged"), one, "two programs (1 and 2 devices) merged vs one")


@pytest.mark.slow
def test_checkpoint_from_two_devices_reloads_on_one(tmp_path):
    """Train 3 runs sharded over 2 host devices (padded to 4), stop it, then evaluate and
    resume in a process with 1 device, as a run trained on a GPU box is evaluated on a
    laptop. Failed before with orbax's 'Topology mismatch', and then with a runs-axis
    shape mismatch (4 stored, 3 expected); the resumed run must match one trained on 1."""
    methods = ("--methods", "sac,sacla:0.5,sacla:1")
    two = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    one = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    reference = _cli(tmp_path / "ref", *methods, env=one)
    assert reference.wait(timeout=600) == 0, reference.stdout.read()

    out = tmp_path / "run"
    proc = _cli(out, *methods, env=two)
    _wait_for_checkpoint(out, proc)
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=300)
    assert proc.returncode == 130 and "on 2 cpu device(s)" in output, output
    evaluate = subprocess.run(
        [sys.executable, "-m", "sacla_jax", "evaluate", str(out), "--points", "11", "--estimators", "wm_mean"],
        cwd=REPO, env=one, capture_output=True, text=True, timeout=600,
    )
    assert evaluate.returncode == 0, evaluate.stdout + evaluate.stderr
    roa = json.loads((out / "roa.json").read_text())
    assert set(roa["methods"]) == {"sac", "sacla:0.5", "sacla:1"} and len(roa["runs"]) == 3

    resumed = subprocess.run(
        [sys.executable, "-m", "sacla_jax", "train", "--resume", str(out), "--no-progress"],
        cwd=REPO, env=one, capture_output=True, text=True, timeout=600,
    )
    assert resumed.returncode == 0 and "on 1 cpu device(s)" in resumed.stdout, resumed.stdout + resumed.stderr
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    ref_rows = [json.loads(line) for line in (tmp_path / "ref" / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["run"]) for r in rows] == [(r["step"], r["run"]) for r in ref_rows]
    for got, want in zip(rows, ref_rows, strict=True):
        for key in ("critic_loss", "actor_loss", "nlf_loss", "wm_loss", "alpha", "episode_return"):
            np.testing.assert_allclose(got[key], want[key], rtol=1e-3, atol=1e-4, err_msg=f"{key} {got['step']}")
