"""Lie derivative, Lyapunov risk and the shaped reward (paper eq. 1-3, 8-9).

All functions are pure and batched over a leading sample axis. `v_fn(x, g) -> V` is the
NLF with its parameters bound; gradients flow through V(x') as well as V(x) (eq. 3).
"""

import jax
import jax.numpy as jnp


def sample_next_states(mean, log_std, key, num_samples: int, estimator: str):
    """WM next-state draws of shape (K, B, d): K samples, or the mean once ("mean")."""
    if estimator == "mean":
        return mean[None]
    noise = jax.random.normal(key, (num_samples, *mean.shape), mean.dtype)
    return mean[None] + jnp.exp(log_std)[None] * noise


def lie_terms(v_fn, x, g, next_states):
    """(LV(x), V(x), V(g)) from ONE evaluation of V over the rows [x; x~'_1..K; g].

    LV(x) = E[V(x~') - V(x)] over the K WM draws (paper eq. 1), each of shape (B,). One
    forward of (K+2)B rows instead of K+2 forwards of B rows: on the CPU the small NLF's
    cost is per op, not per row."""
    k, b, d = next_states.shape
    rows = jnp.concatenate([x[None], next_states, g[None]]).reshape(-1, d)
    goals = jnp.broadcast_to(g, (k + 2, b, g.shape[-1])).reshape(-1, g.shape[-1])
    v = v_fn(rows, goals).reshape(k + 2, b)
    v_x, v_next, v_g = v[0], v[1:-1], v[-1]
    return v_next.mean(0) - v_x, v_x, v_g


def lie_derivative(v_fn, x, g, next_states):
    """LV(x) = E[V(x~') - V(x)] over the K WM draws (paper eq. 1), shape (B,)."""
    return lie_terms(v_fn, x, g, next_states)[0]


def lyapunov_loss(lie, v_goal):
    """Per-sample Loss_psi(x) = max(0, LV(x)) + V(g)^2: the hinge is applied per sample."""
    return jax.nn.relu(lie) + v_goal**2


def lyapunov_risk(lie, v_goal):
    """J_V(psi) = E_x[max(0, LV(x)) + V(g)^2], the NLF loss to minimise (eq. 2)."""
    return jnp.mean(lyapunov_loss(lie, v_goal))


def shaped_reward(reward, lie, v_goal, w_r, w_L, w_P):
    """r' = w_r r + w_L Loss_psi(x) + w_P min(0, -LV(x)) (docs/method.md).

    SAC (1, 0, 0); SACLA(beta) (1-beta, beta, 0) pays the agent for visiting states where
    the NLF is wrong; POLYC(beta) (1-beta, 0, beta) penalises positive Lie derivatives.
    """
    return w_r * reward + w_L * lyapunov_loss(lie, v_goal) + w_P * jnp.minimum(0.0, -lie)
