"""Runs laid out along a 1-D device mesh: the same program on 1 CPU, 1 GPU or 8 GPUs.

Every leaf of the training state has a leading runs axis; it is split evenly over the
mesh's "runs" axis. A run count that does not divide evenly is padded with copies of the
last run; the padding is computed but never reported. On a CPU host, sacla_jax exposes
one XLA device per core (see settings.py) because XLA runs a batched matmul on a single
thread: two devices doubled the 20-run matmul throughput on the 2-core CI machine.
Multi-host: call jax.distributed.initialize() before training; jax.devices() then lists
every host's devices and the same mesh spans them.

Blocks (config.runs_block >= 1): each device's runs are cut into blocks of a fixed size and
every block is trained by the same single-device program (trainer._blocked_chunk);
device_blocks and join_blocks move the runs between the global arrays and the blocks.
"""

from __future__ import annotations

import functools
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


def padded_runs(num_runs: int, mesh: Mesh, block: int = 1) -> int:
    """Runs computed: num_runs rounded up to whole blocks of `block` runs on every device."""
    size = mesh.devices.size * max(1, block)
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


@functools.partial(jax.jit, static_argnums=1)
def _split(arrays: list, block: int) -> list[list]:
    count = arrays[0].shape[0] // block
    return [[x[i * block:(i + 1) * block] for x in arrays] for i in range(count)]


@functools.partial(jax.jit, static_argnums=1)
def _join(blocks: list[list], axis: int) -> list:
    return [jax.numpy.concatenate(parts, axis) for parts in zip(*blocks, strict=True)]


def local_devices(mesh: Mesh) -> list:
    """The mesh's devices this process drives, in mesh order."""
    return [d for d in mesh.devices.flat if d.process_index == jax.process_index()]


def device_blocks(tree, mesh: Mesh, block: int) -> list[list]:
    """[device][block] -> the pytree of that block's `block` runs on that device (local
    devices in mesh order), from a pytree whose leaves have a leading runs axis sharded over
    the mesh. A device holding a single block passes its buffers on uncopied."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    devices = local_devices(mesh)
    where = {d: i for i, d in enumerate(devices)}
    local = [[None] * len(leaves) for _ in devices]
    for j, leaf in enumerate(leaves):
        for shard in leaf.addressable_shards:
            local[where[shard.device]][j] = shard.data
    out = []
    for arrays in local:
        blocks = [arrays] if arrays[0].shape[0] == block else _split(arrays, block)
        out.append([treedef.unflatten(b) for b in blocks])
    return out


def join_blocks(blocks: list[list], mesh: Mesh, axis: int = 0):
    """The inverse of device_blocks: [device][block] pytrees -> one pytree of global arrays,
    each device's blocks concatenated along `axis` and that axis sharded over the mesh."""
    treedef = jax.tree_util.tree_structure(blocks[0][0])
    per_device = [
        jax.tree_util.tree_leaves(b[0]) if len(b) == 1 else _join([jax.tree_util.tree_leaves(x) for x in b], axis)
        for b in blocks
    ]
    sharding = NamedSharding(mesh, PartitionSpec(*([None] * axis), "runs"))
    leaves = []
    for j, first in enumerate(per_device[0]):
        shape = list(first.shape)
        shape[axis] *= mesh.devices.size
        parts = [arrays[j] for arrays in per_device]
        leaves.append(jax.make_array_from_single_device_arrays(tuple(shape), sharding, parts))
    return jax.tree_util.tree_unflatten(treedef, leaves)
