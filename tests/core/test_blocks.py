"""Runs blocks (config runs_block): the split of the sharded runs axis into per-device
blocks and the join back, and the padding to whole blocks. Whether a run then gets the
same bits in any layout is the slow test in tests/test_faults.py."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sacla_jax.core.config import preset
from sacla_jax.core.sharding import device_blocks, join_blocks, padded_runs, runs_mesh, runs_sharding
from sacla_jax.core.trainer import resolved_runs_block


def _runs(count: int, mesh):
    """A pytree of two leaves whose leading axis is the run index, sharded over the mesh."""
    tree = {"a": jnp.arange(count, dtype=jnp.float32), "b": jnp.arange(count * 6, dtype=jnp.int32).reshape(count, 2, 3)}
    return jax.device_put(tree, runs_sharding(mesh))


@pytest.mark.parametrize("block", [1, 3])
def test_blocks_hold_each_devices_runs_in_order_and_join_back(block):
    mesh = runs_mesh(6, 2)
    devices = mesh.devices.size
    count = padded_runs(6, mesh, block)
    tree = _runs(count, mesh)
    blocks = device_blocks(tree, mesh, block)
    per_device = count // devices
    assert [len(b) for b in blocks] == [per_device // block] * devices
    for d, device in enumerate(mesh.devices.flat):
        for i, part in enumerate(blocks[d]):
            first = d * per_device + i * block
            np.testing.assert_array_equal(part["a"], np.arange(first, first + block))
            assert part["b"].shape == (block, 2, 3) and part["b"].devices() == {device}
    joined = join_blocks(blocks, mesh)
    for key in tree:
        np.testing.assert_array_equal(joined[key], tree[key])
        assert joined[key].sharding.is_equivalent_to(tree[key].sharding, tree[key].ndim)


def test_join_along_the_runs_axis_of_stacked_metrics():
    # metrics come back [T, block] per block: joined along axis 1, sharded there
    mesh = runs_mesh(4, 2)
    devices = mesh.devices.size
    blocks = [[jax.device_put(jnp.full((5, 1), float(d * 10 + i)), device) for i in range(4 // devices)]
              for d, device in enumerate(mesh.devices.flat)]
    joined = join_blocks(blocks, mesh, axis=1)
    assert joined.shape == (5, 4)
    expected = [d * 10 + i for d in range(devices) for i in range(4 // devices)]
    np.testing.assert_array_equal(np.asarray(joined)[0], expected)


def test_runs_are_padded_to_whole_blocks_on_every_device():
    mesh = runs_mesh(5, 2)
    devices = mesh.devices.size
    assert padded_runs(5, mesh, 1) == -(-5 // devices) * devices
    assert padded_runs(5, mesh, 2) == -(-5 // (2 * devices)) * 2 * devices
    assert padded_runs(5, mesh, 0) == padded_runs(5, mesh, 1)  # one program over all runs: the mesh only


def test_auto_block_is_one_run_on_the_cpu_and_all_runs_elsewhere():
    config = preset("pendulum")
    assert config.runs_block == -1
    assert resolved_runs_block(config, "cpu") == 1
    assert resolved_runs_block(config, "gpu") == 0
    assert resolved_runs_block(config.replace(runs_block=4), "gpu") == 4
    assert resolved_runs_block(config.replace(runs_block=0), "cpu") == 0
