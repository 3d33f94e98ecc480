"""`make bench`: env steps/s, and full training-step throughput, compile time, peak memory.

The full step is what training runs: env step of every run + buffer insert + one
gradient step (NLF, WM, critics, actor, temperature, targets). Throughput is run-steps/s
(env steps summed over runs), the median of several timed chunks after compilation.
"Floor" = the step's FLOPs (XLA cost analysis) at this machine's measured float32 matmul
peak; the bench prints the achieved fraction of it. "step MB" is the device memory the
compiled chunk needs per device (XLA memory analysis); "peak MB" is the process's peak so
far (device peak on accelerators, so it includes the matmul probe and earlier rows; the
resident set on the CPU, compilation included). "spread" is (slowest - fastest) / median of
the timed chunks; above 50% the bench says to repeat the row. A row slowed throughout (another
process on a shared GPU) keeps a small spread: compare repeats, not one row.

  python -m sacla_jax.bench                        # both envs, 1 and 20 runs
  python -m sacla_jax.bench --envs pendulum --runs 1,20,80,320 --json out.json
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import time

import jax
import jax.numpy as jnp

import envs
from sacla_jax import settings
from sacla_jax.core.buffer import buffer_sample
from sacla_jax.core.config import SAC_DTYPES, ConfigError, preset
from sacla_jax.core.trainer import make_train, run_keys


def matmul_peak_flops(n: int | None = None, reps: int = 20) -> float:
    """Measured float32 matmul FLOP/s of one device (median of reps), n x n (default 1024 on
    a CPU, 8192 on an accelerator)."""
    n = n or (1024 if jax.default_backend() == "cpu" else 8192)
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f(a).block_until_ready()
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times)


def peak_memory_bytes() -> int:
    """Peak device memory on accelerators, peak resident set size on the CPU."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        return int(stats.get("peak_bytes_in_use", 0))
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def program_memory_bytes(compiled, copies: int = 1) -> int:
    """Device memory one device needs for a compiled program (XLA's memory analysis:
    arguments + outputs - donated aliases + temporaries), run on `copies` blocks of runs
    held at once (config runs_block). Unlike the process peak, it belongs to this program
    alone: on a GPU the peak also holds the matmul-peak probe and every earlier row."""
    stats = compiled.memory_analysis()
    if stats is None:
        return 0
    planned = stats.argument_size_in_bytes + stats.output_size_in_bytes - stats.alias_size_in_bytes
    return int(max(getattr(stats, "peak_memory_in_bytes", 0) or 0, copies * planned + stats.temp_size_in_bytes))


def bench_env(name: str, batch_sizes=(1, 16, 64, 256), steps: int = 200) -> list[dict]:
    env = envs.make(name)
    rows = []
    for batch in batch_sizes:

        def rollout(states, key, batch=batch):
            def body(s, k):
                action = jax.random.uniform(k, (batch, env.action_size), minval=-1, maxval=1)
                return jax.vmap(env.step)(s, action), None

            return jax.lax.scan(body, states, jax.random.split(key, steps))[0]

        f = jax.jit(rollout)
        states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), batch))
        t0 = time.perf_counter()
        jax.block_until_ready(f(states, jax.random.PRNGKey(1)))
        compile_s = time.perf_counter() - t0
        times = []
        for i in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(f(states, jax.random.PRNGKey(i)))
            times.append(time.perf_counter() - t0)
        rate = batch * steps / statistics.median(times)
        rows.append({"env": name, "batch": batch, "steps_per_s": rate, "compile_s": compile_s})
    return rows


def update_flops(trainer, state) -> float:
    """FLOPs of one run's gradient step (XLA cost analysis; loops would hide them)."""
    one = jax.tree_util.tree_map(lambda x: x[0], state.runs)
    batch = buffer_sample(one.buffer, one.key, trainer.config.batch_size)
    compiled = jax.jit(trainer.update).lower(one.learner, batch, one.hp, one.key).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", 0.0))


def bench_config(name: str, num_runs: int, chunk: int, chunks: int, capacity: int = 0, sac_dtype: str = "float32",
                 runs_block: int = -1, methods: tuple[str, ...] = (), nlf_form: str = "abs"):
    """The config of one bench row: `methods` x num_runs / len(methods) seeds when given; else the
    paper's four methods when num_runs is a multiple of 4, else SACLA(0.5) seeds. The replay
    buffer has the capacity of a full-length run of the env's preset (capacity 0), as in
    training: XLA's handling of the buffer arrays costs time in proportion to their size."""
    if methods:
        if num_runs % len(methods):
            raise ConfigError(f"--runs: {num_runs} runs do not split evenly over the {len(methods)} --methods")
        seeds = num_runs // len(methods)
    else:
        seeds = max(1, num_runs // 4) if num_runs % 4 == 0 else num_runs
        methods = ("sac", "sacla:0.5", "sacla:1", "polyc:0.5") if num_runs % 4 == 0 else ("sacla:0.5",)
    full = preset(name)
    capacity = capacity or full.buffer_capacity
    steps = max(full.total_steps, capacity, chunk * (chunks + 2))
    return preset(name, methods=tuple(methods), seeds=seeds, total_steps=steps, buffer_size=capacity,
                  sac_dtype=sac_dtype, runs_block=runs_block, nlf_form=nlf_form)


def chunk_spread(times) -> float:
    """(slowest - fastest) / median of the timed chunks: how far the chunks disagree. A row
    whose chunks spread widely was disturbed partway (a shared machine), so its median is
    suspect; a uniformly slow row keeps a small spread, and only a repeat exposes it."""
    return (max(times) - min(times)) / statistics.median(times)


SPREAD_WARN = 0.5  # above this the bench says to repeat the row (quiet 2-core CPU: 100-step chunks spread 9-28%)


def bench_training(name: str, num_runs: int, chunk: int, chunks: int, peak: float, capacity: int = 0,
                   sac_dtype: str = "float32", runs_block: int = -1, methods: tuple[str, ...] = (),
                   nlf_form: str = "abs") -> dict:
    """One row: full training-step throughput of `num_runs` runs (see bench_config)."""
    config = bench_config(name, num_runs, chunk, chunks, capacity, sac_dtype, runs_block, methods, nlf_form)
    trainer = make_train(config)
    state = trainer.init(run_keys(config))
    t0 = time.perf_counter()
    compiled = trainer.run_chunk.lower(state, chunk).compile()  # of one block with runs_block
    compile_s = time.perf_counter() - t0
    blocks = 1
    if trainer.runs_block:  # one program per block: the other devices compile it in the untimed chunk
        blocks = trainer.num_padded // trainer.mesh.devices.size // trainer.runs_block
        memory, compiled = compiled, lambda s: trainer.run_chunk(s, chunk)
    flops_per_run_step = update_flops(trainer, state)
    # One untimed chunk first: past learning_starts, every timed step has its gradient step.
    # Waited for: dispatch is asynchronous, and the first timed chunk would otherwise carry
    # the rest of this one (the median of 3 or more chunks hid it; the spread shows it).
    state, _ = compiled(state)
    jax.block_until_ready(state)
    times = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, _ = compiled(state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    rate = num_runs * chunk / statistics.median(times)
    devices = trainer.mesh.devices.size
    # The host's CPU devices share its cores, and one device's matmul (the peak probe) already
    # runs on all of them: on the CPU the floor is the host's peak, whatever the device count.
    machine_peak = peak if jax.default_backend() == "cpu" else peak * devices
    floor_rate = machine_peak / flops_per_run_step if flops_per_run_step else float("nan")
    return {
        "env": name,
        "runs": num_runs,
        "devices": devices,
        "run_steps_per_s": rate,
        "chunk_spread": chunk_spread(times),
        "per_run_steps_per_s": rate / num_runs,
        "compile_s": compile_s,
        "gflop_per_run_step": flops_per_run_step / 1e9,
        "floor_run_steps_per_s": floor_rate,
        "fraction_of_floor": rate / floor_rate if flops_per_run_step else float("nan"),
        "program_memory_mb": program_memory_bytes(memory if trainer.runs_block else compiled, blocks) / 2**20,
        "peak_memory_mb": peak_memory_bytes() / 2**20,
        "buffer_capacity": config.buffer_capacity,
        "sac_dtype": sac_dtype,
        "compiler_options": dict(trainer.compiler_options),
        "runs_block": trainer.runs_block,
        "methods": list(config.methods),
        "seeds": config.seeds,
        "nlf_form": config.nlf_form,
    }


def _counts(text: str) -> tuple[int, ...]:
    """A comma-separated list of positive integers (--runs, --env-batches)."""
    try:
        counts = tuple(int(c) for c in text.split(",") if c.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integers") from None
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give one or more counts of at least 1")
    return counts


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer of at least 1")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--envs", default="pendulum,fetch_reach")
    parser.add_argument("--runs", type=_counts, default="1,20")
    parser.add_argument("--env-batches", type=_counts, default="1,16,64,256")
    parser.add_argument("--chunk", type=_positive, default=200, help="steps per timed chunk")
    parser.add_argument("--chunks", type=_positive, default=5, help="timed chunks (median reported)")
    parser.add_argument("--precision", default="highest", choices=("default", "high", "highest"))
    parser.add_argument("--skip-env", action="store_true")
    parser.add_argument(
        "--capacity", type=int, default=0,
        help="replay-buffer capacity per run (default: that of a full-length run of the env's preset)",
    )
    parser.add_argument(
        "--sac-dtype", default="float32", choices=SAC_DTYPES,
        help="compute dtype of the actor and critics (config sac_dtype; bfloat16 changes the numerics)",
    )
    parser.add_argument(
        "--runs-block", type=int, default=-1,
        help="config runs_block: runs per compiled block (0: one program over all runs; -1, the default: "
             "1 on a CPU, else 0)",
    )
    parser.add_argument(
        "--methods", default="",
        help="comma-separated methods of every training row, e.g. cert:0.5 (default: the paper's four when the "
             "run count is a multiple of 4, else sacla:0.5); the runs split evenly over them",
    )
    parser.add_argument("--nlf-form", default="abs", choices=("abs", "quadratic"), help="config nlf_form")
    parser.add_argument("--json", default=None, help="also write the rows to this file")
    return parser


def _method_list(text: str) -> tuple[str, ...]:
    return tuple(m.strip() for m in text.split(",") if m.strip())


def _env_rows(names: list[str], batches: tuple[int, ...]) -> list[dict]:
    """The env step alone, per batch size: printed as a table, returned as rows."""
    print("\n| env | batch | env steps/s | compile s |\n| --- | ---: | ---: | ---: |")
    rows = []
    for name in names:
        for row in bench_env(name, batches):
            rows.append(row)
            print(f"| {name} | {row['batch']} | {row['steps_per_s']:,.0f} | {row['compile_s']:.1f} |")
    return rows


def _train_rows(names: list[str], args, peak: float) -> list[dict]:
    """The whole training step, per env and run count: printed as a table, returned as rows."""
    print("\n| env | runs | devices | block | run-steps/s | per run | compile s | GFLOP/step | floor | of floor "
          "| step MB | peak MB | buffer | spread |\n| --- " + "| ---: " * 13 + "|")
    rows = []
    for name in names:
        for num_runs in args.runs:
            row = bench_training(name, num_runs, args.chunk, args.chunks, peak, args.capacity, args.sac_dtype,
                                 args.runs_block, _method_list(args.methods), args.nlf_form)
            rows.append(row)
            print(f"| {name} | {num_runs} | {row['devices']} | {row['runs_block'] or 'all'} | "
                  f"{row['run_steps_per_s']:,.0f} | "
                  f"{row['per_run_steps_per_s']:,.0f} | {row['compile_s']:.1f} | "
                  f"{row['gflop_per_run_step']:.3f} | {row['floor_run_steps_per_s']:,.0f} | "
                  f"{row['fraction_of_floor']:.0%} | {row['program_memory_mb']:,.0f} | "
                  f"{row['peak_memory_mb']:,.0f} | {row['buffer_capacity']:,} | {row['chunk_spread']:.1%} |",
                  flush=True)
    for row in rows:
        if row["chunk_spread"] > SPREAD_WARN:
            print(f"- {row['env']}, {row['runs']} runs: the timed chunks spread {row['chunk_spread']:.0%} "
                  "(slowest - fastest, of the median): something disturbed it partway; repeat the row")
        print(f"- {row['env']}, {row['runs']} runs: {', '.join(row['methods'])} x {row['seeds']} seed(s), "
              f"nlf_form {row['nlf_form']}")
        if row["compiler_options"]:
            print(f"- {row['env']}, {row['runs']} runs: XLA options {row['compiler_options']} (sacla_jax/settings.py)")
    return rows


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    settings.configure(compile_cache=False)  # compile times are part of what it measures
    names = [n for n in args.envs.split(",") if n]
    unknown = sorted(set(names) - set(envs.ENV_NAMES))
    if unknown or not names:
        parser.error(f"--envs: unknown env(s) {', '.join(unknown) or '(none given)'}; "
                        f"choose from {', '.join(envs.ENV_NAMES)}")
    jax.config.update("jax_default_matmul_precision", args.precision)
    device = jax.devices()[0]
    print(f"# sacla-jax bench on {device.platform}: {device.device_kind}, {len(jax.devices())} device(s), "
          f"{platform.processor() or platform.machine()}, matmul precision {args.precision}, "
          f"SAC networks in {args.sac_dtype}")
    peak = matmul_peak_flops()
    where = "on one device, which runs on all cores" if device.platform == "cpu" else "per device"
    print(f"measured float32 matmul peak: {peak / 1e9:,.0f} GFLOP/s {where}")
    out = {"device": device.device_kind, "platform": device.platform, "matmul_peak_gflops": peak / 1e9}
    if not args.skip_env:
        out["env"] = _env_rows(names, args.env_batches)
    out["train"] = _train_rows(names, args, peak)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
