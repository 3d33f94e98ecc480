"""Replay buffer of fixed-size JAX arrays, carried inside the scanned training state.

It stores the TRUE next observation (never the auto-reset one) and `terminated` apart
from `truncated`: only termination stops bootstrapping.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array


class Buffer(NamedTuple):
    data: Transition  # each field has a leading capacity axis
    position: jax.Array  # next slot to write
    size: jax.Array  # filled slots


def buffer_init(capacity: int, obs_size: int, action_size: int) -> Buffer:
    zeros = lambda *shape: jnp.zeros((capacity, *shape), jnp.float32)
    data = Transition(zeros(obs_size), zeros(action_size), zeros(), zeros(obs_size), zeros())
    return Buffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def buffer_add(buffer: Buffer, transition: Transition) -> Buffer:
    """Write one transition at `position`, wrapping around when full."""
    capacity = buffer.data.reward.shape[0]
    data = jax.tree_util.tree_map(
        lambda store, x: jax.lax.dynamic_update_index_in_dim(store, x, buffer.position, 0),
        buffer.data,
        transition,
    )
    return Buffer(data, (buffer.position + 1) % capacity, jnp.minimum(buffer.size + 1, capacity))


def buffer_sample(buffer: Buffer, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample, with replacement, from the filled slots only."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree_util.tree_map(lambda store: store[idx], buffer.data)


def buffer_add_and_sample(buffer: Buffer, transition: Transition, key: jax.Array, batch_size: int):
    """(buffer_add(buffer, transition), buffer_sample(that buffer, key, batch_size)), bit for
    bit, in a form that XLA:CPU writes in place.

    Sampling the written buffer let XLA fuse the write into the gather, which then read
    the buffer as it was while the write changed it: XLA copied two of the five buffer
    arrays twice every step (8 MB a step at 1 pendulum run, 0 at 10 runs a device). Here
    the batch is gathered from the buffer before the write and the rows that drew the
    written slot are patched with the new transition; each written value is made to depend
    on its array's gathered rows (a select on isnan(r) & ~isnan(r), always false), so XLA
    orders the gather before the in-place write instead of copying."""
    capacity = buffer.data.reward.shape[0]
    size = jnp.minimum(buffer.size + 1, capacity)
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(size, 1))
    hit = idx == buffer.position

    def one(store, x):
        rows = store[idx]
        r = rows.reshape(-1)[0]
        x = jnp.where(jnp.isnan(r) & ~jnp.isnan(r), r, x)  # == x; orders the gather first
        store = jax.lax.dynamic_update_index_in_dim(store, x, buffer.position, 0)
        return store, jnp.where(hit.reshape((-1,) + (1,) * (rows.ndim - 1)), x[None], rows)

    pairs = [one(store, x) for store, x in zip(buffer.data, transition, strict=True)]
    data, batch = Transition(*(p[0] for p in pairs)), Transition(*(p[1] for p in pairs))
    return Buffer(data, (buffer.position + 1) % capacity, size), batch
