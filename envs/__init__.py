"""MJX ports of Gymnasium's InvertedPendulum-v4 and Gymnasium-Robotics' FetchReach.

`envs.make(name)` returns a pure, jittable environment with brax's `Env` interface
(`reset(rng) -> State`, `step(state, action) -> State`), actions in [-1, 1].
"""

from sacla_jax.xla_flags import set_default_xla_flags as _set_default_xla_flags

# Before jax starts its backends: see sacla_jax/xla_flags.py.
_set_default_xla_flags()

from envs.registry import ENV_NAMES, make  # noqa: E402

__all__ = ["ENV_NAMES", "make"]
