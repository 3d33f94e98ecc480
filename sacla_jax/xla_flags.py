"""XLA flags that must be set before jax starts its backends (imported first by the package).

- jaxlib 0.10's CPU fusion emitters make MJX kinematics on deep trees (Fetch) ~1000x
  slower: turn them off.
- One host device per core, so the runs axis can be sharded over the cores: XLA runs a
  batched (vmapped) matmul on one thread, sharding puts each core to work.
A user who sets XLA_FLAGS keeps exactly their own flags.
"""

import os


def set_default_xla_flags() -> None:
    if "XLA_FLAGS" in os.environ:
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    os.environ["XLA_FLAGS"] = (
        f"--xla_cpu_use_fusion_emitters=false --xla_force_host_platform_device_count={max(1, cores)}"
    )
