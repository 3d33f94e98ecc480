"""Lie derivative, Lyapunov risk and shaped reward against hand computation and closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.linalg
from jax import flatten_util

from sacla_jax.core import lyapunov
from sacla_jax.core.config import parse_method
from sacla_jax.core.networks import LyapunovNet

# A tiny batch, computed by hand with V(x, g) = a * ||x - g||^2.
X = jnp.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
X_NEXT = jnp.array([[0.5, 0.0], [0.0, 3.0], [1.0, 1.0]])  # decrease, increase, equal
G = jnp.zeros_like(X)


def quad_v(a):
    return lambda x, g: a * jnp.sum((x - g) ** 2, -1)


def test_lie_derivative_and_risk_by_hand():
    lie = lyapunov.lie_derivative(quad_v(2.0), X, G, X_NEXT[None])
    # V(x) = 2, 8, 4 ; V(x') = 0.5, 18, 4  ->  LV = -1.5, 10, 0
    np.testing.assert_allclose(lie, [-1.5, 10.0, 0.0])
    v_goal = jnp.array([0.1, 0.0, 0.2])
    np.testing.assert_allclose(lyapunov.lyapunov_loss(lie, v_goal), [0.01, 10.0, 0.04], rtol=1e-6)
    # Per-sample hinge: mean(0, 10, 0) + mean(V(g)^2), not max(0, -sum LV) over the batch.
    np.testing.assert_allclose(lyapunov.lyapunov_risk(lie, v_goal), (10.0 + 0.05) / 3, rtol=1e-6)


def test_lie_derivative_averages_the_k_draws():
    draws = jnp.stack([X_NEXT, X])  # second draw: no change
    lie = lyapunov.lie_derivative(quad_v(1.0), X, G, draws)
    np.testing.assert_allclose(lie, 0.5 * np.array([-0.75, 5.0, 0.0]))


@pytest.mark.parametrize(
    "spec, expected",
    [
        # r = 1, LV = [-1.5, 10, 0], V(g) = [0.1, 0, 0.2]; Loss = [0.01, 10, 0.04]
        ("sac", [1.0, 1.0, 1.0]),
        ("sacla:0.5", [0.5 + 0.005, 0.5 + 5.0, 0.5 + 0.02]),
        ("sacla:1", [0.01, 10.0, 0.04]),
        ("polyc:0.5", [0.5, 0.5 - 5.0, 0.5]),
    ],
)
def test_shaped_reward_per_method(spec, expected):
    w_r, w_l, w_p = parse_method(spec).weights
    lie = jnp.array([-1.5, 10.0, 0.0])
    v_goal = jnp.array([0.1, 0.0, 0.2])
    reward = lyapunov.shaped_reward(jnp.ones(3), lie, v_goal, w_r, w_l, w_p)
    np.testing.assert_allclose(reward, expected, rtol=1e-6)


def test_risk_gradient_flows_through_next_state_value():
    """d/da of J_V for V = a||x||^2: mean(1[LV>0](||x'||^2 - ||x||^2)) + 2 V(g) dV(g)/da.

    With a stop-gradient on V(x') (the authors' code) the first term would be -||x||^2.
    """
    g = jnp.full_like(X, 0.5)

    def risk(a):
        lie = lyapunov.lie_derivative(quad_v(a), X, G, X_NEXT[None])
        return lyapunov.lyapunov_risk(lie, quad_v(a)(g, G))

    a = 2.0
    sq, sq_next, sq_goal = (np.sum(np.asarray(z) ** 2, -1) for z in (X, X_NEXT, g))
    active = a * (sq_next - sq) > 0
    analytic = np.mean(active * (sq_next - sq)) + np.mean(2 * (a * sq_goal) * sq_goal)
    np.testing.assert_allclose(jax.grad(risk)(a), analytic, rtol=1e-6)
    stopped = np.mean(active * (-sq)) + np.mean(2 * (a * sq_goal) * sq_goal)
    assert abs(analytic - stopped) > 1.0


def test_risk_gradient_of_network_matches_finite_differences():
    # The structural form is smooth, so float32 central differences are accurate; the
    # points sit well away from the hinge's kink (|LV| > 0.9).
    net = LyapunovNet((8,), "quadratic", 1e-3)
    params = net.init(jax.random.PRNGKey(0), X, G)
    flat, unravel = flatten_util.ravel_pytree(params)
    x_next = X * jnp.array([[0.5], [1.5], [3.0]])
    g = jnp.full_like(X, 0.3)

    def risk(theta):
        v = lambda x, g: net.apply(unravel(theta), x, g)
        lie = lyapunov.lie_derivative(v, X, g, x_next[None])
        return lyapunov.lyapunov_risk(lie, v(g, g))

    grad = jax.grad(risk)(flat)
    direction = jax.random.normal(jax.random.PRNGKey(1), flat.shape)
    h = 3e-3
    fd = (risk(flat + h * direction) - risk(flat - h * direction)) / (2 * h)
    np.testing.assert_allclose(jnp.dot(grad, direction), fd, rtol=1e-2)


# A linear stable system x' = A x with the quadratic Lyapunov function of A^T P A - P = -Q.
A = np.array([[0.9, 0.2], [-0.1, 0.8]])


def test_closed_form_quadratic_lyapunov_function():
    p = scipy.linalg.solve_discrete_lyapunov(A.T, np.eye(2))  # A^T P A - P = -I
    x = jax.random.uniform(jax.random.PRNGKey(2), (64, 2), minval=-1, maxval=1)
    v = lambda s, g: jnp.einsum("bi,ij,bj->b", s - g, jnp.asarray(p, jnp.float32), s - g)
    lie = lyapunov.lie_derivative(v, x, jnp.zeros_like(x), (x @ A.T)[None])
    np.testing.assert_allclose(lie, -jnp.sum(x**2, -1), rtol=1e-4, atol=1e-5)


def _train_nlf_on_linear_system(form: str, steps: int):
    net = LyapunovNet((32, 32), form, 1e-3)
    a = jnp.asarray(A, jnp.float32)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)), jnp.zeros((1, 2)))
    tx = optax.adam(3e-3)

    def loss(p, x):
        v = lambda s, g: net.apply(p, s, g)
        g = jnp.zeros_like(x)
        return lyapunov.lyapunov_risk(lyapunov.lie_derivative(v, x, g, (x @ a.T)[None]), v(g, g))

    def step(carry, key):
        p, opt = carry
        x = jax.random.uniform(key, (256, 2), minval=-1, maxval=1)
        grads = jax.grad(loss)(p, x)
        updates, opt = tx.update(grads, opt)
        return (optax.apply_updates(p, updates), opt), None

    keys = jax.random.split(jax.random.PRNGKey(1), steps)
    (params, _), _ = jax.jit(lambda c: jax.lax.scan(step, c, keys))((params, tx.init(params)))
    axis = jnp.linspace(-1, 1, 21)
    grid = jnp.stack([m.ravel() for m in jnp.meshgrid(axis, axis)], 1)
    grid = grid[jnp.linalg.norm(grid, axis=1) > 0]  # LV(g) = 0 exactly at the origin
    v = lambda s, g: net.apply(params, s, g)
    lie = lyapunov.lie_derivative(v, grid, jnp.zeros_like(grid), (grid @ a.T)[None])
    return float(jnp.mean(lie < 0)), float(jnp.mean(v(jnp.zeros((1, 2)), jnp.zeros((1, 2)))))


def test_nlf_learns_linear_system_structural_form():
    # (V(g) = 0 holds by construction in this form, so only the decrease is learned)
    share, _ = _train_nlf_on_linear_system("quadratic", 3000)
    assert share >= 0.99, share


def test_nlf_learns_linear_system_paper_form():
    # |net(x)| + eps: measured 96.6% of the 440-point grid after 3000 steps.
    share, v0 = _train_nlf_on_linear_system("abs", 3000)
    assert share >= 0.95, share
    assert v0 < 0.05
