"""Replay buffer: wrap-around, sampling only filled slots, terminated vs truncated."""

import jax
import jax.numpy as jnp
import numpy as np

from sacla_jax.core import sac
from sacla_jax.core.buffer import Transition, buffer_add, buffer_init, buffer_sample


def _transition(i: float, terminated: float = 0.0) -> Transition:
    return Transition(
        obs=jnp.full((3,), i),
        action=jnp.full((1,), -i),
        reward=jnp.asarray(i),
        next_obs=jnp.full((3,), i + 0.5),
        terminated=jnp.asarray(terminated),
    )


def test_wrap_around_overwrites_oldest():
    buf = buffer_init(4, 3, 1)
    for i in range(6):
        buf = buffer_add(buf, _transition(float(i)))
    assert int(buf.size) == 4 and int(buf.position) == 2
    np.testing.assert_array_equal(buf.data.reward, [4.0, 5.0, 2.0, 3.0])
    np.testing.assert_array_equal(buf.data.next_obs[:, 0], [4.5, 5.5, 2.5, 3.5])


def test_samples_only_filled_slots():
    buf = buffer_init(100, 3, 1)
    for i in range(1, 6):
        buf = buffer_add(buf, _transition(float(i)))
    batch = buffer_sample(buf, jax.random.PRNGKey(0), 2000)
    rewards = np.asarray(batch.reward)
    assert set(np.unique(rewards)) == {1.0, 2.0, 3.0, 4.0, 5.0}
    # rows stay aligned across fields
    np.testing.assert_array_equal(batch.obs[:, 0], rewards)
    np.testing.assert_array_equal(batch.next_obs[:, 0], rewards + 0.5)
    counts = np.bincount(rewards.astype(int))[1:]
    assert counts.min() > 300  # roughly uniform over the 5 filled slots


def test_sampling_under_vmap_respects_each_runs_fill():
    # Run 0 holds 2 transitions, run 1 holds 5: a sampler using one run's size for both
    # would draw run 0's empty slots (reward 0) or never run 1's last three.
    def filled(run: int, count: int):
        buf = buffer_init(8, 3, 1)
        for i in range(1, count + 1):
            buf = buffer_add(buf, _transition(float(i) + 10 * run))
        return buf

    bufs = jax.tree_util.tree_map(lambda *b: jnp.stack(b), filled(0, 2), filled(1, 5))
    assert list(np.asarray(bufs.size)) == [2, 5]
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    batch = jax.vmap(buffer_sample, in_axes=(0, 0, None))(bufs, keys, 256)
    assert set(np.unique(batch.reward[0])) == {1.0, 2.0}
    assert set(np.unique(batch.reward[1])) == {11.0, 12.0, 13.0, 14.0, 15.0}


def test_terminated_stops_bootstrap_truncated_does_not():
    next_q = jnp.array([[2.0, 2.0], [3.0, 3.0]])  # (critics, batch): min is 2
    next_logp = jnp.zeros(2)
    reward = jnp.ones(2)
    terminated = jnp.array([1.0, 0.0])  # second transition is a truncation: still bootstraps
    y = sac.critic_target(next_q, next_logp, reward, terminated, alpha=0.5, gamma=0.9)
    np.testing.assert_allclose(y, [1.0, 1.0 + 0.9 * 2.0])


def test_autoreset_keeps_true_next_obs_and_flags(pendulum):
    from envs.wrappers import AutoReset

    env = AutoReset(pendulum)
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(200):
        prev_obs = state.obs
        state = step(state, jnp.ones(1))
        if state.done:
            break
    assert state.done == 1.0 and state.info["terminated"] == 1.0 and state.info["truncated"] == 0.0
    final = np.asarray(state.info["next_obs"])
    assert abs(final[1]) > 0.2  # the true terminal observation, pole past the limit
    assert np.all(np.abs(np.asarray(state.obs)) <= 0.01)  # while obs is a fresh reset
    assert not np.allclose(final, prev_obs)
    assert state.info["last_length"] == state.info["last_return"] > 0
    assert state.info["episode_length"] == 0


def test_add_and_sample_equals_add_then_sample():
    # The trainer's fused form gathers from the buffer before the write and patches the
    # rows that hit the written slot: the same buffer and batch as add, then sample, bit
    # for bit, whether the buffer is empty, filling or wrapping around, and under vmap.
    from sacla_jax.core.buffer import buffer_add_and_sample

    fused = jax.jit(buffer_add_and_sample, static_argnums=3)
    for count in (0, 1, 3, 4, 7):
        buf = buffer_init(4, 3, 1)
        for i in range(count):
            buf = buffer_add(buf, _transition(float(i)))
        new = _transition(100.0, terminated=1.0)
        key = jax.random.PRNGKey(count)
        want_buf = buffer_add(buf, new)
        want = buffer_sample(want_buf, key, 64)
        got_buf, got = fused(buf, new, key, 64)
        leaves = jax.tree_util.tree_leaves
        for a, b in zip(leaves((got_buf, got)), leaves((want_buf, want)), strict=True):
            np.testing.assert_array_equal(a, b)
        assert 100.0 in np.asarray(got.reward)  # the new transition is drawn

    stack = lambda *trees: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)
    bufs = stack(buffer_init(4, 3, 1), buffer_add(buffer_init(4, 3, 1), _transition(1.0)))
    news = stack(_transition(7.0), _transition(8.0))
    keys = jax.random.split(jax.random.PRNGKey(9), 2)
    got_buf, got = jax.vmap(buffer_add_and_sample, in_axes=(0, 0, 0, None))(bufs, news, keys, 32)
    want_buf = jax.vmap(buffer_add)(bufs, news)
    want = jax.vmap(buffer_sample, in_axes=(0, 0, None))(want_buf, keys, 32)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves((got_buf, got)), leaves((want_buf, want)), strict=True):
        np.testing.assert_array_equal(a, b)
