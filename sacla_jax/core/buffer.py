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
