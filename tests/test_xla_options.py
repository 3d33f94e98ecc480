"""Per-program XLA options: CONCURRENT command-buffer scheduling for small GPU programs only."""

import os

import jax
import jax.numpy as jnp
import pytest

from sacla_jax.xla_flags import CONCURRENT_GRAPH_MAX_RUNS_PER_DEVICE, SCHEDULING_OPTION, scan_compiler_options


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
    import sacla_jax.trainer as trainer_module
    from sacla_jax.config import preset
    from sacla_jax.trainer import make_train, run_keys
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


def test_user_xla_flags_without_the_fusion_flag_are_warned_of_on_jaxlib_0_10(monkeypatch):
    from importlib import metadata

    from sacla_jax import xla_flags

    needed = metadata.version("jaxlib").startswith("0.10.")
    assert xla_flags.missing_fusion_flag("--xla_gpu_autotune_level=0") == needed
    assert not xla_flags.missing_fusion_flag(f"{xla_flags.FUSION_FLAG}=false")
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    if needed:
        with pytest.warns(UserWarning, match="1000x slower"):
            xla_flags.set_default_xla_flags()
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=1"  # kept as given
