"""MJX ports of Gymnasium's InvertedPendulum-v4 and Gymnasium-Robotics' FetchReach.

`envs.make(name)` returns a pure, jittable environment with brax's `Env` interface
(`reset(rng) -> State`, `step(state, action) -> State`), actions in [-1, 1].
"""

import os as _os

# jaxlib 0.10's CPU fusion emitters make MJX kinematics on deep trees ~1000x slower.
# Set the flag before jax is imported, unless the user chose their own XLA_FLAGS.
if "XLA_FLAGS" not in _os.environ:
    _os.environ["XLA_FLAGS"] = "--xla_cpu_use_fusion_emitters=false"

from envs.registry import ENV_NAMES, make  # noqa: E402

__all__ = ["ENV_NAMES", "make"]
