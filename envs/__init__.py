"""MJX ports of Gymnasium's InvertedPendulum-v4 and Gymnasium-Robotics' FetchReach.

`envs.make(name)` returns a pure, jittable environment with brax's `Env` interface
(`reset(rng) -> State`, `step(state, action) -> State`), actions in [-1, 1], plus what
the evaluation needs: `reset_to(obs)`, `equilibrium(obs)` and the ROA test points
(`roa_point_sets`). This package imports nothing from sacla_jax.
"""

from envs.quiet_import import import_mjx_quietly

import_mjx_quietly()  # before brax, which imports mujoco.mjx too

from envs.registry import ENV_NAMES, env_class, make  # noqa: E402
from envs.roa_points import PointSet  # noqa: E402

__all__ = ["ENV_NAMES", "PointSet", "env_class", "make"]
