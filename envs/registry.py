"""Name -> environment class, imported lazily so `import envs` stays cheap."""

import importlib

_REGISTRY = {
    "pendulum": ("envs.pendulum", "InvertedPendulum"),
    "fetch_reach": ("envs.fetch_reach", "FetchReach"),
}
ENV_NAMES = tuple(_REGISTRY)


def env_class(name: str):
    """The environment class called `name` (one of ENV_NAMES), without building it."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(ENV_NAMES)}")
    module_name, class_name = _REGISTRY[name]
    return getattr(importlib.import_module(module_name), class_name)


def make(name: str, **kwargs):
    """Build the environment called `name` (one of ENV_NAMES)."""
    return env_class(name)(**kwargs)
