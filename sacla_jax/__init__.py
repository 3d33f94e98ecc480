"""sacla-jax: SACLA (neural Lyapunov functions with self-supervised RL) in JAX/Flax on MJX."""

from sacla_jax.xla_flags import set_default_xla_flags as _set_default_xla_flags

# Before jax starts its backends: see sacla_jax/xla_flags.py.
_set_default_xla_flags()


def load(path, run: int = 0):
    """Load an exported model: returns Model(policy(obs), V(obs), wm(obs, act))."""
    from sacla_jax.export import load as _load

    return _load(path, run)


__all__ = ["load"]
