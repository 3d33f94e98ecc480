"""sacla-jax: SACLA (neural Lyapunov functions with self-supervised RL) in JAX/Flax on MJX.

  import sacla_jax
  sacla_jax.configure()                       # XLA/JAX settings, before any JAX computation
  model = sacla_jax.load("runs/x/export", run=0)
"""

from sacla_jax.version import __version__


def __getattr__(name):
    # Imported when first asked for, so that `import sacla_jax` (and any of its small modules,
    # such as the run lock) stays cheap: `load` pulls in orbax, Flax and the envs, and
    # `configure` JAX.
    if name == "configure":
        from sacla_jax.settings import configure

        return configure
    if name == "load":
        from sacla_jax.rundir.export import load

        return load
    raise AttributeError(f"module 'sacla_jax' has no attribute {name!r}")


__all__ = ["__version__", "configure", "load"]
