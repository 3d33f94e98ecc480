"""Name -> environment class, imported lazily so `import envs` stays cheap."""

import importlib

_REGISTRY = {
    "pendulum": ("envs.pendulum", "InvertedPendulum"),
    "fetch_reach": ("envs.fetch_reach", "FetchReach"),
}
ENV_NAMES = tuple(_REGISTRY)


def make(name: str, **kwargs):
    """Build the environment called `name` (one of ENV_NAMES)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown environment {name!r}; valid names: {', '.join(ENV_NAMES)}")
    module_name, class_name = _REGISTRY[name]
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(**kwargs)
