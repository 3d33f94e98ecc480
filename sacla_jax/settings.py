"""The process's XLA and JAX settings, in one place; the entry points apply them.

`configure()` must run before JAX starts its backends (the command line, `make bench`
and the experiments call it first thing; from Python, call `sacla_jax.configure()` before
any JAX computation). It uses JAX's own options and keeps every value the user set:
- the CPU device count (`jax_num_cpu_devices`): one device per core, so the runs axis is
  sharded over the cores (XLA runs a batched matmul on one thread; two devices nearly
  double a 20-run program on 2 cores). Kept when JAX_NUM_CPU_DEVICES or XLA_FLAGS'
  --xla_force_host_platform_device_count says otherwise;
- on jaxlib 0.10 only, `--xla_cpu_use_fusion_emitters=false`, appended to the user's
  XLA_FLAGS unless they name the flag: with the emitters, MJX kinematics on a deep tree
  (Fetch) run about 1000x slower on the CPU (later jaxlibs reject the flag);
- the persistent compilation cache (`jax_compilation_cache_dir`) in
  $XDG_CACHE_HOME/sacla_jax/xla (else ~/.cache/sacla_jax/xla), unless
  JAX_COMPILATION_CACHE_DIR names another folder; JAX_ENABLE_COMPILATION_CACHE=false turns
  it off. A second run of the same shapes then skips compiling.

`scan_compiler_options` gives the per-program XLA options of the training chunk; they
depend on the program's shape, so they are passed to jit rather than set globally: on a
GPU the scan body's kernels run as a command buffer (CUDA graph), and the CONCURRENT
scheduling (built from the buffers' dependencies, so independent kernels overlap) pays
while the kernels are small: measured on one H100 (TF32, pendulum), 1.29x at 20 runs per
device, 1.15x at 80, 0.89x at 320; Fetch 1.37x at 20. Only the order of the kernels
changes, not their results.
"""

from __future__ import annotations

import os
import warnings
from importlib import metadata
from pathlib import Path

import jax
from jax._src import xla_bridge  # backends_are_initialized: no public equivalent

FUSION_FLAG = "--xla_cpu_use_fusion_emitters"
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
CONCURRENT_GRAPH_MAX_RUNS_PER_DEVICE = 80
SCHEDULING_OPTION = "xla_gpu_command_buffer_scheduling_mode"


class SettingsError(ValueError):
    """A setting cannot be applied (a cache folder that cannot be created, ...)."""


def cpu_cores() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def needs_fusion_flag() -> bool:
    """jaxlib 0.10's CPU fusion emitters make Fetch's kinematics ~1000x slower."""
    try:
        return metadata.version("jaxlib").startswith("0.10.")
    except metadata.PackageNotFoundError:
        return False


def xla_flags_with_defaults(user_flags: str) -> str:
    """The user's XLA_FLAGS with the fusion flag appended where jaxlib needs it and the
    user did not choose it themselves."""
    if not needs_fusion_flag() or FUSION_FLAG in user_flags:
        return user_flags
    return f"{user_flags} {FUSION_FLAG}=false".strip()


def cpu_device_count(environ) -> int | None:
    """The CPU device count to set, or None where the user chose one already."""
    if environ.get("JAX_NUM_CPU_DEVICES") or DEVICE_COUNT_FLAG in environ.get("XLA_FLAGS", ""):
        return None
    return cpu_cores()


def default_cache_folder(environ) -> Path:
    return Path(environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "sacla_jax" / "xla"


def _backends_started() -> bool:
    return xla_bridge.backends_are_initialized()


def configure(environ=None, compile_cache: bool = True) -> None:
    """Apply the defaults above; safe to call more than once. Before JAX's backends start
    it sets everything; after, only the compile cache (and it warns once that the device
    count and flags came too late)."""
    environ = os.environ if environ is None else environ
    if _backends_started():
        _warn_late()
    else:
        flags = xla_flags_with_defaults(environ.get("XLA_FLAGS", ""))
        if flags:
            environ["XLA_FLAGS"] = flags
        count = cpu_device_count(environ)
        if count is not None:
            jax.config.update("jax_num_cpu_devices", count)
    if compile_cache:
        enable_compile_cache(environ)


_late_warned = []


def _warn_late() -> None:
    if _late_warned or not needs_fusion_flag() or FUSION_FLAG in os.environ.get("XLA_FLAGS", ""):
        return
    _late_warned.append(True)
    warnings.warn(f"sacla_jax.configure() ran after JAX started, so XLA_FLAGS lacks {FUSION_FLAG}=false: "
                  "on jaxlib 0.10 Fetch steps about 1000x slower on the CPU. Call it before any JAX "
                  "computation, or set the flag in XLA_FLAGS yourself", stacklevel=3)


def enable_compile_cache(environ=None) -> Path | None:
    """The persistent compilation cache in our folder, unless the user chose one (or turned
    it off with JAX_ENABLE_COMPILATION_CACHE=false); returns the folder in use."""
    environ = os.environ if environ is None else environ
    if environ.get("JAX_ENABLE_COMPILATION_CACHE", "").strip().lower() in ("0", "false", "no", "off"):
        return None
    chosen = jax.config.jax_compilation_cache_dir
    folder = Path(chosen) if chosen else default_cache_folder(environ)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise SettingsError(f"JAX_COMPILATION_CACHE_DIR: cannot create the compile-cache folder {folder}: "
                            f"{err}") from err
    if not chosen:
        jax.config.update("jax_compilation_cache_dir", str(folder))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return folder


def scan_compiler_options(runs_per_device: int, backend: str) -> dict[str, str]:
    """XLA options for the training chunk of `runs_per_device` runs on `backend` (see the
    module docstring); empty where the user's XLA_FLAGS already choose the scheduling."""
    if backend != "gpu" or SCHEDULING_OPTION in os.environ.get("XLA_FLAGS", ""):
        return {}
    if runs_per_device <= CONCURRENT_GRAPH_MAX_RUNS_PER_DEVICE:
        return {SCHEDULING_OPTION: "CONCURRENT"}
    return {}
