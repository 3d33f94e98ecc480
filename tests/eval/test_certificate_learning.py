"""Learning a certifiable V with the cert method's terms (core/certificate_loss.py) on a linear system,
certified by the pure grid certifier (eval/certify.py) with rigorous interval bounds of the network.

x' = A x on the box D; the analytic reference is the largest sublevel set of the Lyapunov-equation
quadratic x^T P x inside D (the set the certifier's own linear-system test recovers). A structural V,
||phi(x) - phi(0)||^2 + eps ||x||^2 with phi a small tanh MLP, is trained from a random start on domain
samples and ascended counterexamples with the margin hinge, then certified."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sacla_jax.core import certificate_loss
from sacla_jax.eval import certify as C
from sacla_jax.eval import ibp

A = np.array([[0.95, 0.5], [-0.1, 0.9]])  # a slow, strongly non-normal rotation, spectral radius 0.95
LO, HI = np.array([-1.0, -1.5]), np.array([1.0, 1.5])
P = C.solve_discrete_lyapunov(A, np.eye(2))
C_STAR = float(np.min(HI**2 / np.diag(np.linalg.inv(P))))  # largest {x^T P x < c} inside the box
EPS, KAPPA = 0.01, 0.02
SIZES = (2, 16, 4)


def init_layers(key):
    keys = jax.random.split(key, len(SIZES) - 1)
    return [(jax.random.normal(k, (m, n)) / np.sqrt(m), jnp.zeros(n))
            for k, (m, n) in zip(keys, itertools.pairwise(SIZES), strict=True)]


def phi(layers, x):
    for w, b in layers[:-1]:
        x = jnp.tanh(x @ w + b)
    w, b = layers[-1]
    return x @ w + b


def v_fn(layers, x):
    return jnp.sum((phi(layers, x) - phi(layers, jnp.zeros(2))) ** 2, -1) + EPS * jnp.sum(x**2, -1)


def train(layers, key, steps=1500, batch=256, cex_batch=64):
    """Adam on the mean margin hinge over fresh domain samples and counterexamples moved by the
    cert method's ascent (and refreshed), as the cert methods' NLF step does with the env's step."""
    lo, hi = jnp.asarray(LO, jnp.float32), jnp.asarray(HI, jnp.float32)
    a = jnp.asarray(A.T, jnp.float32)
    k_cex, k_loop = jax.random.split(key)
    opt = optax.adam(3e-3)

    def excess(params, x):
        return certificate_loss.relative_excess(v_fn(params, x), v_fn(params, x @ a), KAPPA)

    def step(carry, k):
        params, opt_state, cex = carry
        k_dom, k_fresh, k_keep = jax.random.split(k, 3)
        x = jnp.concatenate([jax.random.uniform(k_dom, (batch, 2), minval=lo, maxval=hi), cex])
        def hinge(p):
            return jnp.mean(certificate_loss.margin_hinge(v_fn(p, x), v_fn(p, x @ a), KAPPA))

        loss, grad = jax.value_and_grad(hinge)(params)
        updates, opt_state = opt.update(grad, opt_state)
        params = optax.apply_updates(params, updates)
        moved = certificate_loss.ascend(cex, lambda y: excess(params, y), lo, hi, 0.01)
        fresh = jax.random.uniform(k_fresh, cex.shape, minval=lo, maxval=hi)
        return (params, opt_state, certificate_loss.refresh(moved, fresh, k_keep, 0.05)), loss

    cex = jax.random.uniform(k_cex, (cex_batch, 2), minval=lo, maxval=hi)
    (layers, _, _), losses = jax.lax.scan(jax.jit(step), (layers, opt.init(layers), cex),
                                          jax.random.split(k_loop, steps))
    return layers, np.asarray(losses)


def certify_learned(layers):
    layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in layers]
    target = np.asarray(phi(layers, np.zeros(2)))

    def v(x):
        return v_fn(layers, x)

    def lip_v(centres, half):
        return ibp.squared_distance_grad_bound(layers, "tanh", centres - half, centres + half, target, EPS)

    grid = np.stack(np.meshgrid(np.linspace(LO[0], HI[0], 21) / 10, np.linspace(LO[1], HI[1], 21) / 10), -1)
    with C.x64():
        hole = float(np.max(np.asarray(v(jnp.asarray(grid.reshape(-1, 2))))))  # V over the box D / 10
    lip_a = float(np.linalg.norm(A, 2))
    cert = C.certify(lambda x: x @ A.T, v, LO, HI, 0.2, lip_v=lip_v, lip_f=lambda c, h: jnp.full(c.shape[0], lip_a),
                     hole_level=hole, refine=C.Refine(8, max_evaluations=400_000), batch_size=4096)
    return cert, v


def certified_share(layers, points):
    cert, v = certify_learned(layers)
    with C.x64():
        v_points = np.asarray(v(jnp.asarray(points)))
        dv = np.asarray(v(jnp.asarray(points @ A.T))) - v_points
    return cert, v_points, dv


def test_trained_structural_v_certifies_nearly_the_analytic_set():
    """From a random start that certifies 7 % of the analytic set, training reaches 82 % of it (87-89 %
    for seeds 1-3): the bar is 70 %, and at least 3x the start."""
    k_init, k_train = jax.random.split(jax.random.PRNGKey(0))
    start = init_layers(k_init)
    layers, losses = train(start, k_train)
    assert losses[-100:].mean() < 0.1 * losses[:100].mean(), (losses[:100].mean(), losses[-100:].mean())
    points = np.stack(np.meshgrid(np.linspace(LO[0], HI[0], 201), np.linspace(LO[1], HI[1], 201)), -1).reshape(-1, 2)
    analytic = float(np.mean(np.einsum("ni,ij,nj->n", points, P, points) < C_STAR))
    cert, v_points, dv = certified_share(layers, points)
    certified = v_points < cert.level
    assert cert.level > cert.hole_level  # beyond the hole
    assert certified.mean() >= 0.7 * analytic, (certified.mean(), analytic)
    outside_hole = certified & (v_points > cert.hole_level)
    assert outside_hole.any() and np.all(dv[outside_hole] < 0)  # sound on the points
    start_cert, start_v, _ = certified_share(start, points)
    assert np.mean(start_v < start_cert.level) * 3 <= certified.mean()
