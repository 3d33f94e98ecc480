"""Flax modules: tanh-Gaussian actor, twin critics, neural Lyapunov function, Gaussian WM."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    activation: str = "relu"
    dtype: Any = None  # compute dtype (None: the inputs'); parameters stay float32

    @nn.compact
    def __call__(self, x):
        act = {"relu": nn.relu, "tanh": nn.tanh}[self.activation]
        for width in self.hidden:
            x = act(nn.Dense(width, dtype=self.dtype)(x))
        return nn.Dense(self.out, dtype=self.dtype)(x)


def leading_rows_dot_general(n: int):
    """A `dot_general` for nn.Dense where only the first `n` rows of the input carry a
    gradient. The forward is one matmul over all rows; the backward's two matmuls use the
    first n rows only. Exact when the outputs' other rows are constants (stop_gradient):
    the actor's one forward over [x; x'] is differentiated on x alone, and this saves the
    x' half of its backward (about 10% of the gradient step's FLOPs on the CPU)."""

    @jax.custom_vjp
    def dot(lhs, rhs):
        return lhs @ rhs

    def fwd(lhs, rhs):
        return lhs @ rhs, (lhs, rhs)

    def bwd(res, g):
        lhs, rhs = res
        g_top = g[:n]
        d_lhs = jnp.concatenate([g_top @ rhs.T, jnp.zeros((lhs.shape[0] - n, lhs.shape[1]), lhs.dtype)])
        return d_lhs, lhs[:n].T @ g_top

    dot.defvjp(fwd, bwd)

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
        if lhs.ndim != 2 or dimension_numbers != (((1,), (0,)), ((), ())):
            raise ValueError(f"leading_rows_dot_general: a (rows, in) @ (in, out) matmul only, got {lhs.shape}")
        return dot(lhs, rhs)

    return dot_general


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian policy; log-std clipped as in SB3/sbx.

    `apply(params, obs)` gives the distribution; `apply(params, obs, method=Actor.gaussian)`
    gives its (mean, log_std) alone; `method=Actor.gaussian_pair` gives them on x and on x'
    from one forward, differentiable on x only (for the learner's batched forward)."""

    hidden: Sequence[int]
    action_size: int
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    dtype: Any = None  # compute dtype of the layers; the heads come out float32

    def _heads(self, obs, dot_general=None):
        dense = functools.partial(nn.Dense, dot_general=dot_general, dtype=self.dtype)
        h = obs
        for width in self.hidden:
            h = nn.relu(dense(width)(h))
        mean = dense(self.action_size)(h).astype(jnp.float32)
        log_std = dense(self.action_size)(h).astype(jnp.float32)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)

    @nn.compact
    def gaussian(self, obs) -> tuple[jax.Array, jax.Array]:
        return self._heads(obs)

    @nn.compact
    def gaussian_pair(self, x, x_next):
        """((mean, log_std) on x, stop_gradient((mean, log_std) on x_next)), one forward pass
        over [x; x_next] whose backward skips the x_next rows (same parameters as gaussian)."""
        n = x.shape[0]
        mean, log_std = self._heads(jnp.concatenate([x, x_next]), leading_rows_dot_general(n))
        on_next = jax.lax.stop_gradient((mean[n:], log_std[n:]))
        return (mean[:n], log_std[:n]), on_next

    def __call__(self, obs) -> distrax.Distribution:
        return tanh_gaussian(*self.gaussian(obs))


def tanh_gaussian(mean, log_std) -> distrax.Distribution:
    """tanh(N(mean, exp(log_std)^2)), with the tanh's log-det in log_prob."""
    base = distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))
    return distrax.Transformed(base, distrax.Block(distrax.Tanh(), ndims=1))


def deterministic_action(dist: distrax.Transformed) -> jax.Array:
    """tanh of the Gaussian mean: the policy's deterministic action."""
    return jnp.tanh(dist.distribution.mean())


class TwinCritic(nn.Module):
    """Two independent Q networks evaluated as one batched module: q of shape (2, ...)."""

    hidden: Sequence[int]
    dtype: Any = None  # compute dtype of the layers; q comes out float32

    @nn.compact
    def __call__(self, obs, action):
        q_net = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )
        q = q_net(self.hidden, 1, dtype=self.dtype)(jnp.concatenate([obs, action], -1))[..., 0]
        return q.astype(jnp.float32)


class LyapunovNet(nn.Module):
    """V_psi(x, g) > 0.

    form "abs" (paper): |net(x)| + eps.
    form "quadratic" (structural option): ||phi(x) - phi(g)||^2 + eps ||x - g||^2, which is
    zero at g exactly and positive elsewhere.
    """

    hidden: Sequence[int]
    form: str = "abs"
    eps: float = 1e-3

    @nn.compact
    def __call__(self, x, g):
        if self.form == "abs":
            return jnp.abs(MLP(self.hidden, 1, "tanh")(x)[..., 0]) + self.eps
        phi = MLP(self.hidden, self.hidden[-1], "tanh")
        diff = phi(x) - phi(g)
        return jnp.sum(diff**2, -1) + self.eps * jnp.sum((x - g) ** 2, -1)


class WorldModel(nn.Module):
    """Diagonal Gaussian over the next state, parameterised as the change x' - x.

    The log-std is bounded softly between min_log_std and max_log_std (PETS), so the NLL
    cannot run away by shrinking or inflating the variance without limit.
    """

    hidden: Sequence[int]
    state_size: int
    min_log_std: float = -10.0
    max_log_std: float = 0.5

    @nn.compact
    def __call__(self, obs, action):
        out = MLP(self.hidden, 2 * self.state_size)(jnp.concatenate([obs, action], -1))
        delta_mean, raw_log_std = jnp.split(out, 2, axis=-1)
        log_std = self.max_log_std - nn.softplus(self.max_log_std - raw_log_std)
        log_std = self.min_log_std + nn.softplus(log_std - self.min_log_std)
        return obs + delta_mean, log_std
