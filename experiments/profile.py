"""Where the time of one training step goes on a GPU: a profiler trace of a few scanned
steps, summed per kernel (HLO op) from the trace the JAX profiler writes.

  python -m experiments.profile --runs 20 --precision highest --steps 50

Prints, per traced step: the wall time, the summed device-kernel time (their difference
is launch latency and idle gaps when the step is latency-bound), the number of kernels,
the time by kind (matmul, copy, other), the time by stage (the step's named scopes, see
STAGES: acting, the env step with each Fetch physics stage, the buffer, each update) and
the top kernels by total time, each with the
shape and the JAX operation of its HLO instruction (a fusion kernel carries its
instruction's name), read from the compiled program; `--hlo FILE` also writes that
program's text.

On the CPU the program runs with `--xla_cpu_enable_xprof_traceme=true` (added to XLA_FLAGS),
so the trace has one host event per executed HLO op (thunk). Their times are made
exclusive (a loop's or a call's own time is what its body's ops leave), the ops are sorted
into kinds (HLO_KINDS: matmul, elementwise and reduce fusions, data movement, control,
other) and the table adds the time per thread and the wall time the ops do not cover
(the thunk executor's dispatch between ops, and waits): wall, untraced, minus the op
time of the busiest thread, and the traced wall in which no thread runs an op.

  python -m experiments.profile --runs 1 --steps 50         # on a CPU-only machine
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time

import jax

import sacla_jax
from sacla_jax.bench import bench_config
from sacla_jax.core.trainer import make_train, run_keys

TRACEME_FLAG = "--xla_cpu_enable_xprof_traceme"
MATMUL_MARKS = ("gemm", "cublas", "cutlass", "xmma", "triton_gemm", "dot")
COPY_MARKS = ("memcpy", "memset", "copy")


def kernel_kind(name: str) -> str:
    lowered = name.lower()
    if any(mark in lowered for mark in MATMUL_MARKS):
        return "matmul"
    if any(mark in lowered for mark in COPY_MARKS):
        return "copy"
    return "other"


def device_kernels(events: list[dict]) -> list[tuple[str, float]]:
    """(op name, microseconds) of every complete event on a GPU device's process. The op
    name is the HLO op the kernel belongs to where the trace gives one, else the kernel."""
    gpu_pids = {
        e["pid"] for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name"
        and str((e.get("args") or {}).get("name", "")).startswith("/device:GPU")
    }
    out = []
    for e in events:
        if e.get("ph") != "X" or e.get("pid") not in gpu_pids:
            continue
        args = e.get("args") or {}
        op = str(args.get("hlo_op") or "")
        # Inside an XLA command buffer (CUDA graph) every kernel carries the buffer's name.
        if not op or op.startswith("command_buffer"):
            op = str(e.get("name", "?"))
        out.append((op, float(e.get("dur", 0.0))))
    return out


# A result shape is one array type (layout braces dropped) or a tuple of them.
HLO_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.-]+) = (\([^=]*?\)|\S+?)(?:\{[^}]*\})? [\w-]+\(")
HLO_OP_NAME = re.compile(r'op_name="([^"]*)"')
HLO_LAYOUT = re.compile(r"\{[^}]*\}")
HLO_HEADER = re.compile(r"^(?:ENTRY )?%?([\w.-]+) \(.*\{$")
HLO_OPCODE = re.compile(r"^\s*(?:ROOT )?%?([\w.-]+) = .*? ([a-z][\w-]*)\((.*)$")
HLO_CALLS = re.compile(r"\bcalls=%?([\w.-]+)")


def hlo_instructions(hlo_text: str) -> dict[str, tuple[str, str]]:
    """Instruction name -> (result shape, JAX op_name metadata) of an HLO module's text.
    Every name is also keyed with its dots as underscores, the way the GPU trace names a
    fusion's kernel (instruction loop_select_fusion.4 runs as kernel loop_select_fusion_4).
    A fusion without op_name metadata (XLA:CPU's XNNPACK fusions) takes the first op_name in
    its fused computation."""
    out, first_op_name, computation = {}, {}, None
    for line in hlo_text.splitlines():
        header = HLO_HEADER.match(line)
        if header:
            computation = header.group(1)
        op_name = HLO_OP_NAME.search(line)
        if op_name and computation:
            first_op_name.setdefault(computation, op_name.group(1))
    for line in hlo_text.splitlines():
        match = HLO_INSTRUCTION.match(line)
        if match:
            op_name, calls = HLO_OP_NAME.search(line), HLO_CALLS.search(line)
            name = op_name.group(1) if op_name else first_op_name.get(calls.group(1), "") if calls else ""
            entry = (HLO_LAYOUT.sub("", match.group(2)), name)
            out[match.group(1)] = entry
            out.setdefault(match.group(1).replace(".", "_"), entry)
    return out


# The named scopes of the training step, in the order a step runs them: those of
# trainer.make_run_step and learner.make_update, and the Fetch substep's physics stages
# (envs/fetch_reach.make_step; the pendulum runs MJX's own step, with MJX's names).
PHYSICS_STAGES = ("kinematics", "com_pos", "crb", "contacts", "constraints", "com_vel", "passive", "rne",
                  "weld_jdot", "solve")
STAGES = ("act", "env_step", *PHYSICS_STAGES, "buffer", "update", "actor_forward", "nlf_update", "wm_update",
          "shaped_reward", "critic_update", "actor_update", "alpha_update", "target_update", "keep_healthy")

_WRAPPER = re.compile(r"^(?:[\w.]+\()+|\)+$")


def stage_of(op_name: str) -> str:
    """The chain of STAGES names in a JAX op_name, e.g. "env_step/kinematics" for
    ".../vmap(env_step)/while/body/kinematics/..."; transformation wrappers such as
    vmap(...) or transpose(jvp(...)) are looked through. "unnamed" where none is."""
    found = [part for part in (_WRAPPER.sub("", c) for c in op_name.split("/")) if part in STAGES]
    return "/".join(dict.fromkeys(found)) or "unnamed"


def stages_named(lowered) -> set[str]:
    """The STAGES that a lowered (not yet compiled) program's op names carry."""
    names = re.findall(r'loc\("([^"]+)"', lowered.as_text(debug_info=True))
    return {stage for name in names for stage in stage_of(name).split("/")} - {"unnamed"}


def stage_table(kernels: list[tuple[str, float]], steps: int, hlo: dict) -> list[tuple[str, float, float]]:
    """(stage, us/step, kernels/step) by stage_of each kernel's HLO op, largest first. A
    fusion kernel counts for the stage of the instruction it is named after; kernels the
    program text does not name (copies, library calls) are "unknown"."""
    total = collections.Counter()
    count = collections.Counter()
    for name, dur in kernels:
        stage = stage_of(hlo[name][1]) if name in hlo else "unknown"
        total[stage] += dur
        count[stage] += 1
    return [(stage, t / steps, count[stage] / steps) for stage, t in total.most_common()]


def kernel_table(kernels: list[tuple[str, float]], steps: int, top: int, hlo: dict | None = None) -> dict:
    """Per-step totals and the top ops of a trace of `steps` training steps; `hlo`
    (hlo_instructions) names each op's shape and JAX operation where it knows the op."""
    hlo = hlo or {}
    total = collections.Counter()
    count = collections.Counter()
    by_kind = collections.Counter()
    for name, dur in kernels:
        total[name] += dur
        count[name] += 1
        by_kind[kernel_kind(name)] += dur
    return {
        "kernel_us_per_step": sum(total.values()) / steps,
        "kernels_per_step": sum(count.values()) / steps,
        "by_kind_us_per_step": {k: v / steps for k, v in by_kind.most_common()},
        "top": [
            {"op": name, "us_per_step": t / steps, "calls_per_step": count[name] / steps,
             "shape": hlo.get(name, ("", ""))[0], "jax_op": hlo.get(name, ("", ""))[1]}
            for name, t in total.most_common(top)
        ],
    }


# XLA:CPU thunk kinds, by the opcodes of a thunk's HLO instruction (or fused computation).
MATMUL_OPS = {"dot", "convolution"}
DATA_OPS = {"copy", "dynamic-update-slice", "dynamic-slice", "gather", "scatter", "slice", "concatenate",
            "transpose", "pad", "reverse", "copy-start", "copy-done"}
CONTROL_OPS = {"while", "conditional", "call"}
SHAPE_OPS = {"parameter", "constant", "bitcast", "broadcast", "reshape", "iota", "tuple", "get-tuple-element"}
HLO_KINDS = ("matmul", "elementwise fusion", "reduce", "data movement", "control", "other")


def hlo_kinds(hlo_text: str) -> dict[str, str]:
    """Instruction name -> one of HLO_KINDS. A fusion is a matmul if it holds a dot (XLA:CPU
    runs such fusions, and custom calls, through its dot or XNNPACK kernels), a reduce if it
    holds a reduce, data movement if it holds only copies, slices, gathers, scatters and
    updates (and shape ops), else an elementwise fusion."""
    opcodes, computation, entries = collections.defaultdict(set), None, []
    for line in hlo_text.splitlines():
        header = HLO_HEADER.match(line)
        if header:
            computation = header.group(1)
            continue
        match = HLO_OPCODE.match(line)
        if match and computation:
            opcodes[computation].add(match.group(2))
            calls = HLO_CALLS.search(match.group(3))
            entries.append((match.group(1), match.group(2), calls.group(1) if calls else ""))

    def kind(opcode: str, inner: set[str]) -> str:
        if opcode in MATMUL_OPS or inner & MATMUL_OPS or opcode == "custom-call":
            return "matmul"
        if opcode in CONTROL_OPS:
            return "control"
        if opcode == "reduce" or "reduce" in inner:
            return "reduce"
        if opcode in DATA_OPS or (opcode == "fusion" and inner & DATA_OPS and not inner - DATA_OPS - SHAPE_OPS):
            return "data movement"
        if opcode == "fusion" or opcode not in ("rng-bit-generator", "sort", "custom-call"):
            return "elementwise fusion"
        return "other"

    out = {}
    for name, opcode, calls in entries:
        inner = set(opcodes.get(calls, ())) if opcode == "fusion" else set()
        out[name] = kind(opcode, inner)
    return out


def host_ops(events: list[dict]) -> list[tuple[str, int, float]]:
    """(HLO op, thread, exclusive microseconds) of every XLA:CPU thunk event of the trace
    (those with an hlo_op argument); an event's own time excludes the events nested in it
    on its thread (a while loop's thunk holds its body's)."""
    by_thread = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and "hlo_op" in (e.get("args") or {}):
            by_thread[e["tid"]].append(e)
    out = []
    for tid, evs in by_thread.items():
        evs.sort(key=lambda e: (e["ts"], -e["dur"]))
        own, stack = [float(e["dur"]) for e in evs], []
        for i, e in enumerate(evs):
            while stack and evs[stack[-1]]["ts"] + evs[stack[-1]]["dur"] <= e["ts"]:
                stack.pop()
            if stack:
                own[stack[-1]] -= float(e["dur"])
            stack.append(i)
        out += [(str(e["args"]["hlo_op"]), tid, max(t, 0.0)) for e, t in zip(evs, own, strict=True)]
    return out


def busy_us(events: list[dict], skip: frozenset = frozenset()) -> float:
    """Microseconds in which at least one thunk event of the trace runs, on any thread, but
    for the ops named in `skip` (the loops, whose events span their bodies)."""
    spans = sorted((e["ts"], e["ts"] + e["dur"]) for e in events
                   if e.get("ph") == "X" and "hlo_op" in (e.get("args") or {}) and e["args"]["hlo_op"] not in skip)
    total, end = 0.0, float("-inf")
    for start, stop in spans:
        if stop > end:
            total += stop - max(start, end)
            end = stop
    return total


def cpu_table(ops: list[tuple[str, int, float]], steps: int, wall_us_per_step: float, kinds: dict) -> dict:
    """Per-step time of the CPU ops by kind and by thread, and the wall time (untraced) the
    busiest thread's ops leave: dispatch between ops and waits for other threads."""
    by_kind, count, by_thread = collections.Counter(), collections.Counter(), collections.Counter()
    for name, tid, dur in ops:
        kind = kinds.get(name, "other")
        by_kind[kind] += dur / steps
        count[kind] += 1 / steps
        by_thread[tid] += dur / steps
    busiest = max(by_thread.values(), default=0.0)
    return {
        "op_us_per_step": sum(by_kind.values()),
        "ops_per_step": sum(count.values()),
        "by_kind": [(k, by_kind[k], count[k]) for k in HLO_KINDS if count[k]],
        "thread_us_per_step": sorted(by_thread.values(), reverse=True),
        "outside_ops_us_per_step": wall_us_per_step - busiest,
    }


def trace_steps(num_runs: int, env: str, steps: int, log_dir: str, sac_dtype: str = "float32",
                timing: dict | None = None, runs_block: int = -1) -> tuple[float, str]:
    """Compile a chunk of `steps` scanned training steps, run it twice untimed (past
    learning_starts) and once timed, then once under the profiler; returns the traced wall
    time and the compiled program's HLO text (`timing["untraced"]` gets the timed run's)."""
    config = bench_config(env, num_runs, steps, 3, sac_dtype=sac_dtype, runs_block=runs_block)
    trainer = make_train(config)
    state = trainer.init(run_keys(config))
    compiled = trainer.run_chunk.lower(state, steps).compile()  # of one block with runs_block (the CPU's)
    run = (lambda s: trainer.run_chunk(s, steps)) if trainer.runs_block else compiled
    for _ in range(2):
        state, _ = run(state)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    state, _ = run(state)
    jax.block_until_ready(state)
    if timing is not None:
        timing["untraced"] = time.perf_counter() - t0
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        t0 = time.perf_counter()
        state, _ = run(state)
        jax.block_until_ready(state)
        wall = time.perf_counter() - t0
    return wall, compiled.as_text()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="pendulum")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--steps", type=int, default=50, help="scanned steps in the traced chunk")
    parser.add_argument("--precision", default="highest", choices=("default", "high", "highest"))
    parser.add_argument("--sac-dtype", default="float32", choices=("float32", "bfloat16"),
                        help="compute dtype of the actor and critics (config sac_dtype)")
    parser.add_argument("--runs-block", type=int, default=-1,
                        help="runs per program (Config.runs_block; -1 the device's default). On the CPU a trace "
                             "of runs_block 1 holds only part of the blocks' ops: profile many runs with 0")
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--json", default=None, help="also write the table to this file")
    parser.add_argument("--hlo", default=None, help="also write the compiled program's HLO text to this file")
    args = parser.parse_args(argv)
    if TRACEME_FLAG not in os.environ.get("XLA_FLAGS", ""):  # per-op events on the CPU
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TRACEME_FLAG}=true".strip()
    sacla_jax.configure(compile_cache=False)
    jax.config.update("jax_default_matmul_precision", args.precision)
    log_dir = tempfile.mkdtemp(prefix="sacla-profile-")
    timing = {}
    wall, hlo_text = trace_steps(args.runs, args.env, args.steps, log_dir, args.sac_dtype, timing,
                                 args.runs_block)
    if args.hlo:
        with open(args.hlo, "w") as f:
            f.write(hlo_text)
    traces = glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not traces:
        raise SystemExit(f"the profiler wrote no perfetto_trace.json.gz under {log_dir}")
    with gzip.open(traces[0]) as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    kernels, hlo = device_kernels(events), hlo_instructions(hlo_text)
    if not kernels and jax.default_backend() == "cpu":
        return print_cpu(args, events, hlo_text, hlo, wall, timing["untraced"])
    table = kernel_table(kernels, args.steps, args.top, hlo)
    table["by_stage"] = stage_table(kernels, args.steps, hlo)
    table.update(env=args.env, runs=args.runs, precision=args.precision, sac_dtype=args.sac_dtype,
                 device=jax.devices()[0].device_kind, wall_us_per_step=wall / args.steps * 1e6)
    print(f"# profile: {args.env}, {args.runs} runs, precision {args.precision}, SAC in {args.sac_dtype}, "
          f"{table['device']}")
    print(f"wall {table['wall_us_per_step']:,.0f} us/step, kernels {table['kernel_us_per_step']:,.0f} us/step "
          f"in {table['kernels_per_step']:,.0f} kernels/step")
    if not table["top"]:
        print("no device kernel events in the trace (the CPU backend records none)")
    print("by kind (us/step): " + ", ".join(f"{k} {v:,.0f}" for k, v in table["by_kind_us_per_step"].items()))
    return _print_stages_and_top(args, table, "kernels", 90)


def print_cpu(args, events: list[dict], hlo_text: str, hlo: dict, wall: float, untraced: float) -> int:
    """The CPU tables: by kind, by stage, by thread, the top ops (see the module docstring)."""
    ops = host_ops(events)
    if not ops:
        raise SystemExit(f"no per-op events in the trace: is {TRACEME_FLAG}=true in XLA_FLAGS?")
    wall_us, traced_us = untraced / args.steps * 1e6, wall / args.steps * 1e6
    kinds = hlo_kinds(hlo_text)
    table = cpu_table(ops, args.steps, wall_us, kinds)
    loops = frozenset(name for name, kind in kinds.items() if kind == "control")
    table["idle_us_per_step"] = traced_us - busy_us(events, loops) / args.steps
    leaves = [(name, dur) for name, _, dur in ops]
    table["by_stage"] = stage_table(leaves, args.steps, hlo)
    table["top"] = kernel_table(leaves, args.steps, args.top, hlo)["top"]
    table.update(env=args.env, runs=args.runs, devices=jax.device_count(), precision=args.precision,
                 sac_dtype=args.sac_dtype, wall_us_per_step=wall_us, traced_wall_us_per_step=traced_us)
    op_us = table["op_us_per_step"]
    print(f"# CPU profile: {args.env}, {args.runs} runs on {jax.device_count()} devices, {args.steps} steps, "
          f"jax {jax.__version__}")
    print(f"wall {wall_us:,.0f} us/step untraced ({traced_us:,.0f} traced); ops {op_us:,.0f} us/step "
          f"over all threads in {table['ops_per_step']:,.0f} ops/step; per thread "
          + ", ".join(f"{t:,.0f}" for t in table["thread_us_per_step"] if t > 0.005 * op_us))
    print(f"outside the ops (wall - busiest thread's ops): {table['outside_ops_us_per_step']:,.0f} us/step "
          f"({table['outside_ops_us_per_step'] / wall_us:.0%} of wall); no op on any thread: "
          f"{table['idle_us_per_step']:,.0f} us/step of the traced wall")
    print("\n| kind | us/step | share of op time | ops/step |\n| --- | ---: | ---: | ---: |")
    for kind, us, n in table["by_kind"]:
        print(f"| {kind} | {us:,.0f} | {us / op_us:.0%} | {n:,.0f} |")
    return _print_stages_and_top(args, table, "ops", 60)


def _print_stages_and_top(args, table: dict, unit: str, op_width: int) -> int:
    """The by-stage and top-op tables (unit: kernels or ops), then the JSON if asked."""
    print(f"\n| stage | us/step | {unit}/step |\n| --- | ---: | ---: |")
    for stage, us, n in table["by_stage"]:
        print(f"| {stage} | {us:,.1f} | {n:,.1f} |")
    print("\n| op | us/step | calls/step | shape | JAX op |\n| --- | ---: | ---: | --- | --- |")
    for row in table["top"]:
        jax_op = row["jax_op"].removeprefix("jit(run_chunk)/while/body/")[-110:]
        print(f"| {row['op'][:op_width]} | {row['us_per_step']:,.1f} | {row['calls_per_step']:.1f} | "
              f"{row['shape'][:40]} | {jax_op} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(table, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
