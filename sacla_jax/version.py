"""The installed package's version ("0+unknown" in a source tree that was never installed)."""

from importlib import metadata

try:
    __version__ = metadata.version("sacla-jax")
except metadata.PackageNotFoundError:
    __version__ = "0+unknown"
