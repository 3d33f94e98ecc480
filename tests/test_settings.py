"""Per-program XLA options: CONCURRENT command-buffer scheduling for small GPU programs only."""

import os

import jax
import jax.numpy as jnp
import pytest

from sacla_jax.settings import CONCURRENT_GRAPH_MAX_RUNS_PER_DEVICE, SCHEDULING_OPTION, scan_compiler_options


def test_concurrent_graphs_for_few_runs_per_gpu_only(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    concurrent = {SCHEDULING_OPTION: "CONCURRENT"}
    assert scan_compiler_options(1, "gpu") == concurrent
    assert scan_compiler_options(CONCURRENT_GRAPH_MAX_RUNS_PER_DEVICE, "gpu") == concurrent
    assert scan_compiler_options(CONCURRENT_GRAPH_MAX_RUNS_PER_DEVICE + 1, "gpu") == {}  # 320 runs: 0.89x
    assert scan_compiler_options(20, "cpu") == {}


def test_the_users_xla_flags_choose_the_scheduling(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", f"--{SCHEDULING_OPTION}=SERIALIZE")
    assert scan_compiler_options(20, "gpu") == {}


def test_the_option_name_and_value_are_ones_xla_parses():
    # XLA validates the option on any backend: a typo in the name or value fails here.
    fn = lambda x: x * 2.0
    compiled = jax.jit(fn, compiler_options={SCHEDULING_OPTION: "CONCURRENT"}).lower(jnp.ones(3)).compile()
    assert float(compiled(jnp.ones(3))[0]) == 2.0
    with pytest.raises(Exception, match="not a valid enum value"):
        jax.jit(fn, compiler_options={SCHEDULING_OPTION: "CONCURRENTLY"}).lower(jnp.ones(3)).compile()


def test_the_trainer_compiles_with_the_options_it_reports(monkeypatch, pendulum):
    # On this CPU the training chunk gets no per-program option, and says so.
    import sacla_jax.core.trainer as trainer_module
    from sacla_jax.core.config import preset
    from sacla_jax.core.trainer import make_train, run_keys
    from tests.conftest import TINY

    config = preset("pendulum", methods=("sac", "sacla:0.5"), seeds=2, **TINY)
    trainer = make_train(config)
    expected = scan_compiler_options(trainer.num_padded // trainer.mesh.size, "cpu")
    assert dict(trainer.compiler_options) == expected == {}
    hash(trainer)  # the in-training evaluation is cached on the trainer
    # and what scan_compiler_options returns does reach run_chunk's compilation: an
    # invalid value makes it fail (uncached trainer: the env is passed in)
    monkeypatch.setattr(trainer_module, "scan_compiler_options", lambda *a: {SCHEDULING_OPTION: "CONCURRENTLY"})
    bad = make_train(config.replace(seeds=1), env=pendulum)
    assert dict(bad.compiler_options) == {SCHEDULING_OPTION: "CONCURRENTLY"}
    with pytest.raises(Exception, match="not a valid enum value"):
        bad.run_chunk(bad.init(run_keys(bad.config)), 2)


def test_the_users_xla_flags_are_kept_and_the_fusion_flag_added_only_where_needed(monkeypatch):
    from importlib import metadata

    from sacla_jax import settings

    needed = metadata.version("jaxlib").startswith("0.10.")
    assert settings.needs_fusion_flag() == needed
    mine = "--xla_gpu_autotune_level=0"
    expected = f"{mine} {settings.FUSION_FLAG}=false" if needed else mine
    assert settings.xla_flags_with_defaults(mine) == expected
    chosen = f"{mine} {settings.FUSION_FLAG}=true"  # the user's own choice of the flag wins
    assert settings.xla_flags_with_defaults(chosen) == chosen


def test_the_cpu_device_count_is_the_users_where_they_chose_one():
    from sacla_jax import settings

    assert settings.cpu_device_count({}) == settings.cpu_cores() >= 1
    assert settings.cpu_device_count({"JAX_NUM_CPU_DEVICES": "3"}) is None
    assert settings.cpu_device_count({"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}) is None


def test_configure_in_a_fresh_process_sets_the_device_count_and_keeps_user_flags(tmp_path):
    """In a new process: one CPU device per core by JAX's own option, and the user's XLA_FLAGS
    kept (the fusion flag appended on jaxlib 0.10)."""
    import subprocess
    import sys

    from sacla_jax import settings

    code = ("import os, jax, sacla_jax; sacla_jax.configure(compile_cache=False); "
            "print(len(jax.devices('cpu')), os.environ['XLA_FLAGS'])")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env["XLA_FLAGS"] = "--xla_cpu_enable_fast_math=false"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    count, flags = proc.stdout.split(" ", 1)
    assert int(count) == settings.cpu_cores()
    assert flags.strip() == settings.xla_flags_with_defaults("--xla_cpu_enable_fast_math=false")
    env["JAX_NUM_CPU_DEVICES"] = "3"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.stdout.split(" ", 1)[0] == "3", proc.stderr
