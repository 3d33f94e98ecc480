"""Runs laid out along a 1-D device mesh: the same program on 1 CPU, 1 GPU or 8 GPUs.

Every leaf of the training state has a leading runs axis; it is split evenly over the
mesh's "runs" axis. A run count that does not divide evenly is padded with copies of the
last run; the padding is computed but never reported. On a CPU host, sacla_jax exposes
one XLA device per core (see settings.py) because XLA runs a batched matmul on a single
thread: two devices doubled the 20-run matmul throughput on the 2-core CI machine.
Multi-host: call jax.distributed.initialize() before training; jax.devices() then lists
every host's devices and the same mesh spans them.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def runs_mesh(num_runs: int, max_devices: int = 0) -> Mesh:
    """A 1-D mesh over as many devices as help: never more devices than runs."""
    devices = jax.devices()
    count = len(devices) if max_devices <= 0 else min(max_devices, len(devices))
    count = max(1, min(count, num_runs))
    return Mesh(np.array(devices[:count]), ("runs",))


def padded_runs(num_runs: int, mesh: Mesh) -> int:
    size = mesh.devices.size
    return int(math.ceil(num_runs / size) * size)


def pad_runs(tree, num_padded: int):
    """Pad every leaf's leading axis to num_padded by repeating the last entry."""

    def pad(x):
        extra = num_padded - x.shape[0]
        if extra == 0:
            return x
        return jax.numpy.concatenate([x, jax.numpy.repeat(x[-1:], extra, axis=0)])

    return jax.tree_util.tree_map(pad, tree)


def runs_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec("runs"))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())
