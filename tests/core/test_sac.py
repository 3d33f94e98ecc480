"""SAC pieces of the learner: the actor gradient taken through the shared forward pass."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sacla_jax.core import sac
from sacla_jax.core.config import preset
from sacla_jax.core.update import actor_forward, actor_loss_and_grad, make_networks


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
    from sacla_jax.core.networks import leading_rows_dot_general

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


def _bf16_pair():
    """The same parameters in float32 and bfloat16 SAC networks (sac_dtype changes no shapes)."""
    nets32 = make_networks(preset("pendulum", actor_hidden=(64, 64), critic_hidden=(64, 64)), 4, 1)
    nets16 = make_networks(
        preset("pendulum", actor_hidden=(64, 64), critic_hidden=(64, 64), sac_dtype="bfloat16"), 4, 1
    )
    k_a, k_c, k_x, k_u = jax.random.split(jax.random.PRNGKey(1), 4)
    x = jax.random.normal(k_x, (128, 4))
    u = jax.random.uniform(k_u, (128, 1), minval=-1.0, maxval=1.0)
    return nets32, nets16, nets16.actor.init(k_a, x), nets16.critic.init(k_c, x, u), x, u


def _cosine(a, b):
    a, b = np.ravel(a), np.ravel(b)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def test_bfloat16_sac_networks_compute_in_bfloat16_with_float32_parameters_and_outputs():
    nets32, nets16, actor_params, critic_params, x, u = _bf16_pair()
    assert {leaf.dtype for leaf in jax.tree_util.tree_leaves((actor_params, critic_params))} == {np.dtype("float32")}
    jaxpr = str(jax.make_jaxpr(lambda p: nets16.critic.apply(p, x, u))(critic_params))
    assert "bf16" in jaxpr and "bf16" not in str(jax.make_jaxpr(lambda p: nets32.critic.apply(p, x, u))(critic_params))

    q16, q32 = nets16.critic.apply(critic_params, x, u), nets32.critic.apply(critic_params, x, u)
    mean16, log_std16 = nets16.actor.apply(actor_params, x, method=type(nets16.actor).gaussian)
    mean32, log_std32 = nets32.actor.apply(actor_params, x, method=type(nets32.actor).gaussian)
    for low, full in ((q16, q32), (mean16, mean32), (log_std16, log_std32)):
        assert low.dtype == jnp.float32 and low.shape == full.shape
        err = np.abs(np.asarray(low) - np.asarray(full)).max() / np.abs(np.asarray(full)).max()
        assert 0 < err < 3e-2  # bfloat16's 8-bit mantissa: close, and really rounded

    # The critic loss's gradient: float32 leaves pointing where float32's do.
    target = jnp.zeros(x.shape[0])
    g16 = jax.grad(lambda p: sac.critic_loss(nets16.critic.apply(p, x, u), target))(critic_params)
    g32 = jax.grad(lambda p: sac.critic_loss(nets32.critic.apply(p, x, u), target))(critic_params)
    for a, b in zip(jax.tree_util.tree_leaves(g16), jax.tree_util.tree_leaves(g32), strict=True):
        assert a.dtype == jnp.float32 and _cosine(a, b) > 0.99


def test_bfloat16_actor_gradient_through_shared_forward_matches_float32():
    # The shared forward's custom VJP (leading_rows_dot_general) runs on bfloat16 operands.
    nets32, nets16, actor_params, critic_params, x, _ = _bf16_pair()
    next_obs = x[::-1] * 0.5
    grads = {}
    for name, nets in (("bf16", nets16), ("f32", nets32)):
        pi_x, _, pi_vjp = actor_forward(nets, actor_params, x, next_obs)
        value, _, grads[name] = actor_loss_and_grad(
            nets, critic_params, x, pi_x, pi_vjp, jnp.float32(0.3), jax.random.PRNGKey(2)
        )
        assert np.isfinite(value)
    for a, b in zip(jax.tree_util.tree_leaves(grads["bf16"]), jax.tree_util.tree_leaves(grads["f32"]), strict=True):
        assert a.dtype == jnp.float32 and _cosine(a, b) > 0.98
