"""World-model loss: Gaussian negative log-likelihood (paper eq. 4-6)."""

import math

import jax.numpy as jnp

LOG_2PI = math.log(2 * math.pi)  # a Python float: importing must not start JAX's backends


def gaussian_log_prob(mean, log_std, x):
    """log N(x; mean, diag(exp(log_std))^2), summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return -jnp.sum(0.5 * z**2 + log_std + 0.5 * LOG_2PI, axis=-1)


def gaussian_nll(mean, log_std, target):
    """Mean over the batch of -log f(x' | x, u). The paper's eq. 6 is twice this, less a
    constant: (mu - x')^T Sigma^-1 (mu - x') + log det Sigma."""
    return -jnp.mean(gaussian_log_prob(mean, log_std, target))
