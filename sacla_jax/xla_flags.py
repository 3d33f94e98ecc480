"""XLA flags that must be set before jax starts its backends (imported first by the package).

- jaxlib 0.10's CPU fusion emitters make MJX kinematics on deep trees (Fetch) ~1000x
  slower: turn them off there (newer jaxlibs reject the flag, so only on 0.10).
- One host device per core, so the runs axis can be sharded over the cores: XLA runs a
  batched (vmapped) matmul on one thread, sharding puts each core to work.
A user who sets XLA_FLAGS keeps exactly their own flags.
"""

import os
from importlib import metadata


def default_xla_flags() -> str:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    flags = [f"--xla_force_host_platform_device_count={max(1, cores)}"]
    try:
        jaxlib_version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        jaxlib_version = ""
    if jaxlib_version.startswith("0.10."):
        flags.insert(0, "--xla_cpu_use_fusion_emitters=false")
    return " ".join(flags)


def set_default_xla_flags() -> None:
    if "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = default_xla_flags()
