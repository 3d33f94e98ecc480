"""SAC pieces of the learner: the actor gradient taken through the shared forward pass."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def test_leading_rows_dot_general_is_exact_and_skips_the_other_rows_backward():
    # Reference: autodiff of [x_top @ w ; stop_gradient(x_bottom @ w)] by plain matmuls.
    from sacla_jax.networks import leading_rows_dot_general

    n, m, d, k = 16, 48, 32, 24
    kx, kw, kg = jax.random.split(jax.random.PRNGKey(1), 3)
    lhs, w = jax.random.normal(kx, (n + m, d)), jax.random.normal(kw, (d, k))
    cot = jax.random.normal(kg, (n, k))
    dot = leading_rows_dot_general(n)
    dims = (((1,), (0,)), ((), ()))

    def ours(lhs, w):
        return jnp.sum(dot(lhs, w, dims)[:n] * cot)

    def ref(lhs, w):
        return jnp.sum((lhs[:n] @ w) * cot)

    np.testing.assert_allclose(dot(lhs, w, dims), lhs @ w, rtol=1e-6)
    for g, r in zip(jax.grad(ours, (0, 1))(lhs, w), jax.grad(ref, (0, 1))(lhs, w), strict=True):
        np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-5)

    # The backward's matmuls cover n rows, not n + m: XLA's FLOP count of the gradient
    # is below that of differentiating the full matmul with a zero cotangent on the rest.
    def full(lhs, w):
        return jnp.sum((lhs @ w) * jnp.concatenate([cot, jnp.zeros((m, k))]))

    def flops(fn):
        return jax.jit(jax.grad(fn, 1)).lower(lhs, w).compile().cost_analysis()["flops"]

    assert flops(ours) < 0.7 * flops(full)
    with pytest.raises(ValueError, match="leading_rows_dot_general"):
        dot(lhs[None], w, (((2,), (0,)), ((), ())))
