"""The profile's trace reduction (experiments/profile.py), GPU and CPU, on hand-made traces,
and its HLO attribution on a real compiled program."""

import jax
import jax.numpy as jnp
import pytest

from experiments.profile import (
    PHYSICS_STAGES,
    STAGES,
    busy_us,
    cpu_table,
    device_kernels,
    hlo_instructions,
    hlo_kinds,
    host_ops,
    kernel_kind,
    kernel_table,
    stage_of,
    stage_table,
    stages_named,
)


def _trace():
    meta = lambda pid, name: {"ph": "M", "pid": pid, "name": "process_name", "args": {"name": name}}
    kernel = lambda pid, name, dur, hlo_op=None: {
        "ph": "X", "pid": pid, "name": name, "dur": dur, "args": {"hlo_op": hlo_op} if hlo_op else {}
    }
    return [
        meta(1, "/host:CPU"),
        meta(7, "/device:GPU:0"),
        kernel(1, "PjitFunction(run_chunk)", 5000.0),  # host event: not a kernel
        kernel(7, "loop_select_fusion_4", 40.0, hlo_op="command_buffer_49"),  # named by kernel
        kernel(7, "loop_select_fusion_4", 42.0, hlo_op="command_buffer_49"),
        kernel(7, "sm90_xmma_gemm_f32f32_tf32f32", 10.0, hlo_op="gemm_fusion_dot_1"),  # named by op
        kernel(7, "memcpy32_post", 2.0),
    ]


def test_kernel_table_sums_gpu_kernels_per_step_by_op():
    kernels = device_kernels(_trace())
    assert sorted(kernels) == sorted([
        ("loop_select_fusion_4", 40.0), ("loop_select_fusion_4", 42.0),
        ("gemm_fusion_dot_1", 10.0), ("memcpy32_post", 2.0),
    ])
    hlo = {"loop_select_fusion_4": ("f32[320,200000,4]", "jit(run_chunk)/while/body/scatter")}
    table = kernel_table(kernels, steps=2, top=2, hlo=hlo)
    assert table["kernel_us_per_step"] == pytest.approx(47.0)
    assert table["kernels_per_step"] == 2.0
    assert table["by_kind_us_per_step"] == {"other": 41.0, "matmul": 5.0, "copy": 1.0}
    assert table["top"][0] == {
        "op": "loop_select_fusion_4", "us_per_step": 41.0, "calls_per_step": 1.0,
        "shape": "f32[320,200000,4]", "jax_op": "jit(run_chunk)/while/body/scatter",
    }
    assert table["top"][1]["op"] == "gemm_fusion_dot_1" and table["top"][1]["shape"] == ""
    assert [kernel_kind(n) for n in ("wrapped_dot", "memset32", "input_reduce_fusion")] == ["matmul", "copy", "other"]


def test_hlo_instructions_name_shapes_and_jax_ops_of_a_compiled_program():
    x = jnp.ones((8, 3))
    text = jax.jit(lambda a: jnp.tanh(a @ a.T) + 1.0).lower(x).compile().as_text()
    instructions = hlo_instructions(text)
    assert any(s == "f32[8,3]" for s, _ in instructions.values())  # the argument
    results = [(s, op) for s, op in instructions.values() if s == "f32[8,8]"]
    assert results and any("jit(<lambda>)" in op for _, op in results)


def test_trace_kernel_names_find_their_instruction_and_tuple_shapes():
    # Two lines as the GPU compiler prints them (session 10, H100): the trace calls the
    # first one's kernel loop_select_fusion_4, and its result is a tuple.
    text = (
        "  %loop_select_fusion.4 = (f32[320,2,256,256]{3,2,1,0}, f32[320,2,256,256]{3,2,1,0}) "
        "fusion(%a, %b), kind=kLoop, calls=%fused_select.4, "
        'metadata={op_name="jit(run_chunk)/while/body/select_n" scheduling_name="x"}\n'
        "  %loop_subtract_fusion.2 = f32[320,2,256,256]{3,2,1,0} fusion(%c), kind=kLoop, "
        'calls=%fused_subtract.2, metadata={op_name="jit(run_chunk)/while/body/sub"}\n'
    )
    hlo = hlo_instructions(text)
    assert hlo["loop_select_fusion_4"] == (
        "(f32[320,2,256,256], f32[320,2,256,256])", "jit(run_chunk)/while/body/select_n"
    )
    assert hlo["loop_subtract_fusion.2"] == hlo["loop_subtract_fusion_2"] == (
        "f32[320,2,256,256]", "jit(run_chunk)/while/body/sub"
    )


def test_same_results_names_every_leaf_that_differs():
    import numpy as np

    from experiments.same_results import differences

    a = {"['w']": np.arange(4.0, dtype=np.float32), "['n']": np.array([np.nan]), "['k']": np.zeros(2)}
    assert differences(a, dict(a)) == []
    b = {**a, "['w']": a["['w']"] + np.float32([0, 0, 1e-6, 0])}
    b.pop("['k']")
    b["['x']"] = np.ones(1)
    out = differences(a, b)
    assert out[:2] == ["['k']: only in one file", "['x']: only in one file"]
    assert len(out) == 3 and out[2].startswith("['w']: differs, largest gap 9.54e-07")


def test_stage_of_looks_through_transformations_and_keeps_the_chain():
    body = "jit(run_chunk)/while/body/closed_call/"
    assert stage_of(body + "vmap(env_step)/while/body/kinematics/add") == "env_step/kinematics"
    assert stage_of(body + "vmap(update)/transpose(jvp(critic_update))/vmap(jvp(TwinCritic))/Dense_1/dot_general") \
        == "update/critic_update"
    assert stage_of(body + "vmap(jit(_where))/select_n") == "unnamed"
    assert stage_of("") == "unnamed"
    # A scope that is not a stage is skipped, and a repeated one counts once.
    assert stage_of(body + "vmap(update)/jit(_normal)/vmap(update)/wm_update/add") == "update/wm_update"


def test_stage_table_sums_kernels_by_the_stage_of_their_instruction():
    hlo = {
        "loop_add_fusion_1": ("f32[20,14]", "jit(run_chunk)/while/body/vmap(env_step)/kinematics/add"),
        "gemm_fusion_dot_3": ("f32[20,256,256]", "jit(run_chunk)/while/body/vmap(update)/critic_update/dot"),
    }
    kernels = [("loop_add_fusion_1", 3.0), ("loop_add_fusion_1", 5.0), ("gemm_fusion_dot_3", 10.0),
               ("memcpy32_post", 2.0)]
    assert stage_table(kernels, steps=2, hlo=hlo) == [
        ("update/critic_update", 5.0, 0.5), ("env_step/kinematics", 4.0, 1.0), ("unknown", 1.0, 0.5),
    ]


def test_the_training_step_names_every_stage_it_runs():
    from sacla_jax.core.config import preset
    from sacla_jax.core.trainer import make_train, run_keys
    from tests.conftest import TINY

    config = preset("pendulum", methods=("sacla:0.5",), seeds=1, **TINY)
    trainer = make_train(config)
    state = jax.eval_shape(trainer.init, run_keys(config))
    named = stages_named(trainer.run_chunk.lower(state, 2))
    # The pendulum runs MJX's own step; the Fetch physics stages are tested with its env.
    assert set(STAGES) - set(PHYSICS_STAGES) <= named


_CPU_HLO = """HloModule m

%fused_dot (p0: f32[4,4], p1: f32[4,4]) -> f32[4,4] {
  %p0 = f32[4,4]{1,0} parameter(0)
  %p1 = f32[4,4]{1,0} parameter(1)
  ROOT %d = f32[4,4]{1,0} dot(%p0, %p1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

%fused_dus (p0: f32[8,4], p1: f32[1,4], p2: s32[]) -> f32[8,4] {
  %p0 = f32[8,4]{1,0} parameter(0)
  %p1 = f32[1,4]{1,0} parameter(1)
  %p2 = s32[] parameter(2)
  %z = s32[] constant(0)
  ROOT %u = f32[8,4]{1,0} dynamic-update-slice(%p0, %p1, %p2, %z)
}

%fused_add (p0: f32[4,4]) -> f32[4,4] {
  %p0 = f32[4,4]{1,0} parameter(0)
  ROOT %a = f32[4,4]{1,0} add(%p0, %p0), metadata={op_name="jit(f)/update/critic_update/add"}
}

ENTRY %main (a: f32[4,4], b: f32[8,4], c: f32[1,4], i: s32[]) -> f32[4,4] {
  %a = f32[4,4]{1,0} parameter(0)
  %ynn_fusion = f32[4,4]{1,0} fusion(%a, %a), kind=kCustom, calls=%fused_dot
  %dus_fusion = f32[8,4]{1,0} fusion(%b, %c, %i), kind=kLoop, calls=%fused_dus
  %copy.1 = f32[4,4]{1,0} copy(%ynn_fusion)
  ROOT %add_fusion = f32[4,4]{1,0} fusion(%copy.1), kind=kLoop, calls=%fused_add
}
"""


def test_cpu_ops_are_exclusive_and_sorted_by_kind():
    kinds = hlo_kinds(_CPU_HLO)
    assert kinds["ynn_fusion"] == "matmul"
    assert kinds["dus_fusion"] == kinds["copy.1"] == "data movement"
    assert kinds["add_fusion"] == "elementwise fusion"
    assert hlo_instructions(_CPU_HLO)["add_fusion"][1] == "jit(f)/update/critic_update/add"
    op = lambda name, ts, dur, tid=1: {"ph": "X", "tid": tid, "ts": ts, "dur": dur, "name": name,
                                       "args": {"hlo_op": name}}
    events = [op("while.1", 0.0, 100.0), op("ynn_fusion", 10.0, 50.0), op("add_fusion", 70.0, 20.0),
              op("copy.1", 5.0, 30.0, tid=2), {"ph": "X", "tid": 1, "ts": 0.0, "dur": 500.0, "name": "x"}]
    ops = sorted(host_ops(events))
    assert ops == [("add_fusion", 1, 20.0), ("copy.1", 2, 30.0), ("while.1", 1, 30.0), ("ynn_fusion", 1, 50.0)]
    table = cpu_table(ops, steps=2, wall_us_per_step=80.0, kinds={**kinds, "while.1": "control"})
    assert table["op_us_per_step"] == 65.0
    assert dict((k, us) for k, us, _ in table["by_kind"]) == {
        "matmul": 25.0, "elementwise fusion": 10.0, "data movement": 15.0, "control": 15.0}
    assert table["thread_us_per_step"] == [50.0, 15.0]
    assert table["outside_ops_us_per_step"] == 30.0
    assert busy_us(events) == 100.0  # while.1 covers its body
    assert busy_us(events, frozenset({"while.1"})) == 75.0  # copy.1 overlaps ynn_fusion on another thread
