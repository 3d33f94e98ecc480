"""The persistent XLA compilation cache: where it lives, and (slow, real processes) that a
second identical run hits it and gives the same metrics byte for byte."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CACHE_VARS = ("JAX_COMPILATION_CACHE_DIR", "JAX_ENABLE_COMPILATION_CACHE", "XDG_CACHE_HOME")


def _in_a_process(code: str, env: dict) -> subprocess.CompletedProcess:
    """Run `code` in a fresh Python (jax's config is per process), with `env` only for the
    cache variables."""
    base = {k: v for k, v in os.environ.items() if k not in CACHE_VARS}
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, env={**base, **env}, capture_output=True,
                          text=True, timeout=120)


SHOW = "import jax, sacla_jax.settings as s; print(s.enable_compile_cache(), jax.config.jax_compilation_cache_dir)"


def test_cache_folder_default_the_users_own_and_off(tmp_path):
    proc = _in_a_process(SHOW, {"XDG_CACHE_HOME": str(tmp_path)})
    ours = tmp_path / "sacla_jax" / "xla"
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(ours), str(ours)] and ours.is_dir()
    theirs = tmp_path / "mine"
    proc = _in_a_process(SHOW, {"XDG_CACHE_HOME": str(tmp_path), "JAX_COMPILATION_CACHE_DIR": str(theirs)})
    assert proc.stdout.split() == [str(theirs), str(theirs)], proc.stderr  # the user's folder is kept
    for off in ("false", "0", "off"):
        proc = _in_a_process(SHOW, {"XDG_CACHE_HOME": str(tmp_path), "JAX_ENABLE_COMPILATION_CACHE": off})
        assert proc.stdout.split()[0] == "None", proc.stderr


def test_unusable_cache_folder_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    proc = _in_a_process(SHOW, {"JAX_COMPILATION_CACHE_DIR": str(blocker / "xla")})
    assert proc.returncode != 0 and "JAX_COMPILATION_CACHE_DIR: cannot create the compile-cache folder" in proc.stderr


def _base_env():
    return {k: v for k, v in os.environ.items() if k not in CACHE_VARS}


ARGS = [
    "--env", "pendulum", "--methods", "sacla:0.5", "--steps", "300", "--no-progress",
    "--set", "learning_starts=100", "--set", "batch_size=32", "--set", "actor_hidden=[16]",
    "--set", "critic_hidden=[16]", "--set", "nlf_hidden=[8]", "--set", "wm_hidden=[8]",
    "--set", "log_every=100", "--set", "checkpoint_every=300", "--set", "eval_estimators=[]",
]


@pytest.mark.slow
def test_second_run_hits_the_cache_and_matches(tmp_path):
    cache = tmp_path / "cache"
    env = {**_base_env(), "JAX_COMPILATION_CACHE_DIR": str(cache)}

    # jax logs each persistent-cache hit and miss at debug level for this module
    env["JAX_DEBUG_LOG_MODULES"] = "jax._src.compiler"

    def train(name):
        cmd = [sys.executable, "-m", "sacla_jax", "train", *ARGS, "--out", str(tmp_path / name)]
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        return sorted(p.name for p in cache.iterdir()), proc.stderr

    cold, cold_log = train("cold")
    assert cold, "the first run wrote nothing to the cache"
    assert "CACHE MISS for 'jit_run_chunk'" in cold_log and "cache hit for 'jit_run_chunk'" not in cold_log
    warm, warm_log = train("warm")
    assert warm == cold, "the second, identical run compiled something new"
    # Equal file names alone would not show a hit: jax does not rewrite an existing entry.
    assert "Persistent compilation cache hit for 'jit_run_chunk'" in warm_log, warm_log[-3000:]
    assert "CACHE MISS for 'jit_run_chunk'" not in warm_log
    assert (tmp_path / "cold" / "metrics.jsonl").read_bytes() == (tmp_path / "warm" / "metrics.jsonl").read_bytes()
