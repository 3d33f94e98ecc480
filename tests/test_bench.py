"""`make bench`'s row configs (no compiling): the runs and the buffer a row measures."""

import pytest

from sacla_jax.bench import bench_config
from sacla_jax.core.config import ConfigError, preset


@pytest.mark.parametrize("env", ["pendulum", "fetch_reach"])
def test_row_has_the_buffer_of_a_full_length_run(env):
    config = bench_config(env, 20, chunk=200, chunks=3)
    assert config.buffer_capacity == preset(env).buffer_capacity
    assert config.num_runs == 20
    assert set(config.methods) == {"sac", "sacla:0.5", "sacla:1", "polyc:0.5"}


def test_capacity_and_odd_run_counts():
    config = bench_config("pendulum", 3, chunk=200, chunks=3, capacity=5000)
    assert config.buffer_capacity == 5000
    assert config.num_runs == 3 and config.methods == ("sacla:0.5",)
    # a buffer smaller than one batch is refused by the config, naming the field
    with pytest.raises(ConfigError, match="batch_size"):
        bench_config("pendulum", 1, chunk=200, chunks=3, capacity=100)


def test_program_memory_counts_arguments_outputs_and_donation():
    import jax
    import jax.numpy as jnp

    from sacla_jax.bench import program_memory_bytes

    x = jnp.ones((256, 1024), jnp.float32)  # 1 MiB
    kept = jax.jit(lambda a: a * 2.0).lower(x).compile()
    donated = jax.jit(lambda a: a * 2.0, donate_argnums=0).lower(x).compile()
    # input and output both live: 2 MiB; donated, the output reuses the input: 1 MiB
    assert program_memory_bytes(kept) >= 2 * 2**20
    assert 2**20 <= program_memory_bytes(donated) < 2 * 2**20


def test_chunk_spread_flags_a_row_disturbed_partway():
    from sacla_jax.bench import SPREAD_WARN, chunk_spread

    steady = [1.00, 1.02, 0.99, 1.01, 1.00]
    assert chunk_spread(steady) == pytest.approx(0.03)
    assert chunk_spread(steady) < SPREAD_WARN
    # one chunk of five ran at a third of the speed: the median barely moves, the spread shows it
    disturbed = [1.00, 1.02, 3.00, 1.01, 1.00]
    assert chunk_spread(disturbed) == pytest.approx(2.0 / 1.01)
    assert chunk_spread(disturbed) > SPREAD_WARN


@pytest.mark.parametrize("argv, message", [
    (["--runs", "1,x"], "argument --runs: '1,x' is not a comma-separated list of integers"),
    (["--runs", "0"], "give one or more counts of at least 1"),
    (["--env-batches", ""], "give one or more counts of at least 1"),
    (["--chunks", "0"], "'0' is not an integer of at least 1"),
    (["--chunk", "ten"], "'ten' is not an integer of at least 1"),
    (["--envs", "pendulum,cartpole"], "--envs: unknown env(s) cartpole; choose from pendulum, fetch_reach"),
])
def test_bad_arguments_stop_before_anything_is_compiled(argv, message, capsys):
    from sacla_jax.bench import main

    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


def test_good_counts_parse():
    from sacla_jax.bench import _parser

    args = _parser().parse_args(["--runs", "1, 20,320", "--chunks", "3"])
    assert args.runs == (1, 20, 320) and args.chunks == 3 and args.env_batches == (1, 16, 64, 256)


def test_methods_row_splits_the_runs_over_them():
    config = bench_config("pendulum", 4, chunk=200, chunks=3, methods=("cert:0.5", "sacla:0.5"), nlf_form="quadratic")
    assert config.methods == ("cert:0.5", "sacla:0.5") and config.seeds == 2 and config.num_runs == 4
    assert config.nlf_form == "quadratic"
    with pytest.raises(ConfigError, match="--methods"):
        bench_config("pendulum", 3, chunk=200, chunks=3, methods=("cert:0.5", "sac"))
