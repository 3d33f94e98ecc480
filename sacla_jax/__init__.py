"""sacla-jax: SACLA (neural Lyapunov functions with self-supervised RL) in JAX/Flax on MJX."""

import os as _os

# jaxlib 0.10's CPU fusion emitters make MJX kinematics on deep trees ~1000x slower; set the
# flag before jax starts, unless the user chose their own XLA_FLAGS (see envs/__init__.py).
if "XLA_FLAGS" not in _os.environ:
    _os.environ["XLA_FLAGS"] = "--xla_cpu_use_fusion_emitters=false"


def load(path, run: int = 0):
    """Load an exported model: returns Model(policy(obs), V(obs), wm(obs, act))."""
    from sacla_jax.export import load as _load

    return _load(path, run)


__all__ = ["load"]
