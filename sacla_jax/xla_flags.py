"""XLA flags that must be set before jax starts its backends (imported first by the package).

- jaxlib 0.10's CPU fusion emitters make MJX kinematics on deep trees (Fetch) ~1000x
  slower: turn them off there (newer jaxlibs reject the flag, so only on 0.10).
- One host device per core, so the runs axis can be sharded over the cores: XLA runs a
  batched (vmapped) matmul on one thread, sharding puts each core to work.
A user who sets XLA_FLAGS keeps exactly their own flags, and is warned if they leave out
the first.

Per-program options (`scan_compiler_options`) are passed to jit instead, as they depend
on the program's shape:
- On a GPU the scan body's kernels run as a command buffer (CUDA graph). XLA orders its
  nodes as its latency-hiding schedule (LHS, one chain); CONCURRENT builds the graph from
  the buffers' dependencies, so independent kernels (the env step, the networks' updates)
  can overlap. That pays while the kernels are small. H100, TF32, pendulum (session 10, same
  call): 20 runs 18.7k -> 24.2k run-steps/s (1.29x), 80 runs 36.1k -> 41.4k (1.15x),
  320 runs 38.6k -> 34.4k (0.89x); Fetch at 20 runs 3.5k -> 4.7k (1.37x, session 11).
  So CONCURRENT up to 80 runs per device.
  Only the order changes: with the GEMM autotuner off, both train bit for bit alike
  (session 11, experiments/gpu/same_results.py). With it on, any two compilations may pick
  other matmul algorithms, so two processes differ anyway (README, Reliability).
"""

import os
import warnings
from importlib import metadata

FUSION_FLAG = "--xla_cpu_use_fusion_emitters"


def default_xla_flags() -> str:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    flags = [f"--xla_force_host_platform_device_count={max(1, cores)}"]
    try:
        jaxlib_version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        jaxlib_version = ""
    if jaxlib_version.startswith("0.10."):
        flags.insert(0, f"{FUSION_FLAG}=false")
    return " ".join(flags)


CONCURRENT_GRAPH_MAX_RUNS_PER_DEVICE = 80
SCHEDULING_OPTION = "xla_gpu_command_buffer_scheduling_mode"


def scan_compiler_options(runs_per_device: int, backend: str) -> dict[str, str]:
    """XLA options for the training chunk of `runs_per_device` runs on `backend` (see the
    module docstring); empty where the user's XLA_FLAGS already choose the scheduling."""
    if backend != "gpu" or SCHEDULING_OPTION in os.environ.get("XLA_FLAGS", ""):
        return {}
    if runs_per_device <= CONCURRENT_GRAPH_MAX_RUNS_PER_DEVICE:
        return {SCHEDULING_OPTION: "CONCURRENT"}
    return {}


def missing_fusion_flag(user_flags: str) -> bool:
    """Whether `user_flags` leave out the flag without which jaxlib 0.10 steps Fetch ~1000x
    slower (the device count matters less, and not at all on a GPU: no warning for it)."""
    return FUSION_FLAG in default_xla_flags() and FUSION_FLAG not in user_flags


_warned_of = set()  # the user flags warned of: both packages call set_default_xla_flags


def set_default_xla_flags() -> None:
    if "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = default_xla_flags()
        return
    user_flags = os.environ["XLA_FLAGS"]
    if missing_fusion_flag(user_flags) and user_flags not in _warned_of:
        _warned_of.add(user_flags)
        warnings.warn(f"XLA_FLAGS is set, so sacla-jax adds none of its own flags, but without "
                      f"{FUSION_FLAG}=false jaxlib 0.10 steps Fetch about 1000x slower on the CPU: "
                      "add it to XLA_FLAGS", stacklevel=3)
