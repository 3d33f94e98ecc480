"""SAC pieces of the learner: the actor gradient taken through the shared forward pass."""

import jax
import jax.numpy as jnp
import numpy as np

from sacla_jax import sac
from sacla_jax.config import preset
from sacla_jax.learner import actor_forward, actor_loss_and_grad, make_networks


def test_actor_gradient_through_shared_forward_equals_direct_autodiff():
    # The learner runs the actor once over [x; x'] and carries the actor loss back through
    # that pass's VJP. Reference: plain autodiff of the same loss through a forward on x
    # alone, with the same noise.
    config = preset("pendulum", actor_hidden=(32, 32), critic_hidden=(32, 32))
    nets = make_networks(config, 4, 1)
    k_a, k_c, k_x, k_n, k_s = jax.random.split(jax.random.PRNGKey(0), 5)
    x = jax.random.normal(k_x, (64, 4))
    next_obs = jax.random.normal(k_n, (64, 4))
    actor_params = nets.actor.init(k_a, x)
    critic_params = nets.critic.init(k_c, x, jnp.zeros((64, 1)))
    alpha = jnp.float32(0.3)

    pi_x, pi_next, pi_vjp = actor_forward(nets, actor_params, x, next_obs)
    value, _, grads = actor_loss_and_grad(nets, critic_params, x, pi_x, pi_vjp, alpha, k_s)

    def direct(ap):
        action, logp = nets.actor.apply(ap, x).sample_and_log_prob(seed=k_s)
        return sac.actor_loss(nets.critic.apply(critic_params, x, action), logp, alpha)

    ref_value, ref_grads = jax.value_and_grad(direct)(actor_params)
    np.testing.assert_allclose(value, ref_value, rtol=1e-5)
    flat, ref_flat = jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref_grads)
    assert any(np.abs(g).max() > 1e-4 for g in ref_flat)  # a real gradient, not all zeros
    for g, r in zip(flat, ref_flat, strict=True):
        np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-6)
    # The x' half is the actor on x' itself (it feeds the critic target).
    mean_next, log_std_next = nets.actor.apply(actor_params, next_obs, method=type(nets.actor).gaussian)
    np.testing.assert_allclose(pi_next[0], mean_next, atol=1e-6)
    np.testing.assert_allclose(pi_next[1], log_std_next, atol=1e-6)
