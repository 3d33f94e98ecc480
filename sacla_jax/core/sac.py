"""Soft Actor-Critic losses (Haarnoja et al. 2018, with SB3/sbx conventions)."""

import jax
import jax.numpy as jnp


def critic_target(next_q, next_logp, reward, terminated, alpha, gamma):
    """y = r + gamma (1 - terminated) (min_i Q'_i(x', a') - alpha log pi(a'|x')).

    Truncated transitions bootstrap: only `terminated` zeroes the continuation.
    """
    soft_value = jnp.min(next_q, axis=0) - alpha * next_logp
    return jax.lax.stop_gradient(reward + gamma * (1.0 - terminated) * soft_value)


def critic_loss(q, target):
    """0.5 * sum over the twin critics of the mean squared TD error (SB3)."""
    return 0.5 * jnp.sum(jnp.mean((q - target[None]) ** 2, axis=-1))


def actor_loss(q, logp, alpha):
    return jnp.mean(alpha * logp - jnp.min(q, axis=0))


def temperature_loss(log_alpha, logp, target_entropy):
    """Drives the policy entropy towards target_entropy (SB3's ent_coef loss)."""
    return -jnp.mean(log_alpha * (logp + target_entropy))
