"""The cert methods' NLF terms: each on a hand-computed case, the counterexample search on a
planted violation, the structural V on the equilibrium set, the paper's methods untouched."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sacla_jax.core import certificate_loss as C
from sacla_jax.core.config import ConfigError, parse_method, preset, run_hyperparams
from sacla_jax.core.networks import LyapunovNet


def test_margin_hinge_and_excess_by_hand():
    v = jnp.array([2.0, 2.0, 0.0, 4.0])
    v_next = jnp.array([1.0, 1.9, 0.5, 4.0])
    # kappa 0.1: the bar is 0.9 V = 1.8, 1.8, 0, 3.6; hinge / (V + delta)
    got = C.margin_hinge(v, v_next, 0.1, delta=1.0)
    np.testing.assert_allclose(got, [0.0, 0.1 / 3.0, 0.5 / 1.0, 0.4 / 5.0], rtol=1e-6)
    np.testing.assert_allclose(C.relative_excess(v, v_next, 0.1, delta=1.0), [-0.8 / 3.0, 0.1 / 3.0, 0.5, 0.08],
                               rtol=1e-6)
    # the denominator is a constant for the gradient: d/dv = -(1 - kappa) / (v + delta) where active
    grad = jax.grad(lambda x: jnp.sum(C.margin_hinge(x, v_next, 0.1, delta=1.0)))(v)
    np.testing.assert_allclose(grad, [0.0, -0.9 / 3.0, -0.9, -0.9 / 5.0], rtol=1e-6)


def test_settle_penalty_by_hand_is_the_hinge_capped_at_one():
    v = jnp.array([2.0, 2.0, 0.0, 1.0])
    v_next = jnp.array([1.0, 1.9, 0.5, 9.0])
    # kappa 0.1, delta 1: hinge 0, 0.1 / 3, 0.5, 8.1 / 2 -> capped at 1
    got = C.settle_penalty(v, v_next, 0.1, delta=1.0)
    np.testing.assert_allclose(got, [0.0, 0.1 / 3.0, 0.5, 1.0], rtol=1e-6)


def test_risk_with_margin_is_the_papers_at_kappa_zero():
    lie = jnp.array([-0.5, 0.2, 0.0])
    v_x, v_g = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.1, 0.0, 0.2])
    paper = jnp.mean(jax.nn.relu(lie) + v_g**2)
    assert float(C.risk_with_margin(lie, v_x, v_g, 0.0)) == pytest.approx(float(paper))
    # kappa 0.5: relu(-0.5 + 0.5) = 0, relu(0.2 + 1) = 1.2, relu(0 + 1.5) = 1.5
    assert float(C.risk_with_margin(lie, v_x, v_g, 0.5)) == pytest.approx((0.0 + 1.2 + 1.5 + 0.01 + 0.04) / 3)


def test_ascent_moves_by_the_step_along_the_gradient_sign_and_stays_in_the_box():
    lo, hi = jnp.array([-1.0, 0.0]), jnp.array([1.0, 4.0])
    x = jnp.array([[0.0, 1.0], [0.99, 3.99]])
    moved = C.ascend(x, lambda y: y[:, 0] - y[:, 1], lo, hi, step=0.1)  # grad (+1, -1)
    np.testing.assert_allclose(moved, [[0.2, 0.6], [1.0, 3.59]], rtol=1e-6)


def test_refresh_replaces_the_given_share():
    x, fresh = jnp.zeros((4000, 2)), jnp.ones((4000, 2))
    out = C.refresh(x, fresh, jax.random.PRNGKey(0), 0.25)
    replaced = np.asarray(out[:, 0] == 1.0)
    assert np.all(out[replaced] == 1.0) and np.all(out[~replaced] == 0.0)
    assert 0.22 < replaced.mean() < 0.28
    assert np.all(C.refresh(x, fresh, jax.random.PRNGKey(1), 0.0) == 0.0)


def test_the_counterexample_search_finds_a_planted_violation():
    """V(x) = |x|^2 and a contracting step x' = 0.5 x, but for a planted bump near (0.6, -0.4)
    where the step pushes outward: from starts around it (a fifth of them inside), the ascent
    walks most points into the bump, where V does not fall (elsewhere the excess is flat)."""
    centre = jnp.array([0.6, -0.4])

    def step(x):
        bump = jnp.exp(-jnp.sum((x - centre) ** 2, -1) / 0.02)[:, None]
        return 0.5 * x + 1.5 * bump * x

    v = lambda x: jnp.sum(x**2, -1)
    excess = lambda x: C.relative_excess(v(x), v(step(x)), 0.1)
    lo, hi = -jnp.ones(2), jnp.ones(2)
    x = jax.random.uniform(jax.random.PRNGKey(2), (64, 2), minval=0.3, maxval=0.9) * jnp.array([1.0, -1.0])
    assert float(jnp.mean(excess(x) > 0)) < 0.5
    for _ in range(60):
        x = C.ascend(x, excess, lo, hi, step=0.005)
    found = np.asarray(excess(x) > 0)
    assert found.mean() > 0.7
    assert np.abs(np.asarray(x)[found] - np.asarray(centre)).max() < 0.25


def test_the_structural_v_is_zero_on_the_equilibrium_set_and_positive_off_it():
    """The pendulum's equilibrium set {theta = theta_dot = 0}, any cart state: V_set(x) =
    V(x, g(x)) of the quadratic form is exactly 0 there and > 0 elsewhere (random nets, points)."""
    import envs

    env = envs.make("pendulum")
    net = LyapunovNet((16, 16), form="quadratic", eps=1e-3)
    for seed in range(3):
        k_init, k_pts, k_cart = jax.random.split(jax.random.PRNGKey(seed), 3)
        params = net.init(k_init, jnp.zeros((1, 4)), jnp.zeros((1, 4)))
        off = jax.random.uniform(k_pts, (512, 4), minval=-2.0, maxval=2.0)
        on = off.at[:, 1].set(0.0).at[:, 3].set(0.0)
        v_set = lambda x, params=params: net.apply(params, x, env.equilibrium(x))
        assert np.all(np.asarray(v_set(on)) == 0.0)
        assert np.all(np.asarray(v_set(off)) > 0.0)


def test_cert_methods_are_data_and_the_papers_methods_get_zero_weights():
    config = preset("pendulum", methods=("sac", "sacla:0.5", "cert:0.5", "cert:0.5:no-margin+true-lie"), seeds=1,
                    cert_kappa=0.2)
    hp = run_hyperparams(config)
    np.testing.assert_allclose(hp.w_r, [1.0, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(hp.w_L, [0.0, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(hp.kappa, [0.0, 0.0, 0.2, 0.0])
    np.testing.assert_allclose(hp.w_domain, [0.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(hp.w_cex, [0.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(hp.w_true_lie, [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(hp.w_settle, [0.0, 0.0, 0.0, 0.0])
    assert config.certificate_terms and config.true_lie_terms and not config.settle_terms
    settle = preset("pendulum", methods=("sacla:0.5", "cert:0.25:settle"), seeds=1)
    np.testing.assert_allclose(run_hyperparams(settle).w_settle, [0.0, 0.75])
    assert settle.settle_terms
    assert not preset("pendulum", methods=("sac", "sacla:0.5")).certificate_terms
    assert parse_method("cert:0.5:true-lie+no-cex").label == "cert:0.5:no-cex+true-lie"
    bad_specs = (("cert:0.5:fast", "unknown cert option 'fast'"), ("sacla:0.5:no-cex", "only cert takes options"))
    for bad, message in bad_specs:
        with pytest.raises(ConfigError, match=message):
            parse_method(bad)


def test_smoothness_loss_by_hand_and_its_weight_is_data():
    a_x = jnp.array([[0.5], [-0.2]])
    a_next = jnp.array([[0.1], [-0.2]])
    a_noisy = jnp.array([[0.5], [0.4]])
    # temporal mean(0.16, 0) + spatial mean(0, 0.36)
    np.testing.assert_allclose(C.smoothness_loss(a_x, a_next, a_noisy), 0.08 + 0.18, rtol=1e-6)
    assert float(C.smoothness_loss(a_x, a_x, a_x)) == 0.0
    config = preset("pendulum", methods=("sacla:0.5", "cert:0.5", "cert:0.5:smooth"), seeds=1, cert_smooth_weight=2.0)
    np.testing.assert_allclose(run_hyperparams(config).w_smooth, [0.0, 0.0, 2.0])
    assert config.smooth_terms and not preset("pendulum", methods=("cert:0.5",)).smooth_terms
    for field, value in (("cert_smooth_noise", 0.0), ("cert_smooth_weight", -1.0)):
        with pytest.raises(ConfigError, match=field):
            preset("pendulum", methods=("cert:0.5:smooth",), **{field: value})


def test_a_step_along_the_smoothness_gradient_makes_the_actor_smoother():
    """update._smoothness_grads on a random actor: a small step against it lowers the loss it is the
    gradient of, and a zero weight gives zero gradients (the other runs of a vmapped program)."""
    from sacla_jax.core import update as U

    config = preset("pendulum", methods=("cert:0.5:smooth",), seeds=1, actor_hidden=(32, 32))
    nets = U.make_networks(config, 4, 1)
    params = nets.actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 4)))
    k_x, k_next, k_noise = jax.random.split(jax.random.PRNGKey(1), 3)
    x = jax.random.normal(k_x, (256, 4))
    next_obs = x + 0.05 * jax.random.normal(k_next, x.shape)
    hp = run_hyperparams(config)._replace(w_smooth=jnp.float32(1.0))

    def loss(ap):
        noisy = x + 0.01 * jax.random.normal(k_noise, x.shape)
        a = [jnp.tanh(nets.actor.apply(ap, obs, method=type(nets.actor).gaussian)[0]) for obs in (x, next_obs, noisy)]
        return C.smoothness_loss(*a)

    grads = U._smoothness_grads(nets, params, hp, x, next_obs, 0.01, k_noise)
    stepped = jax.tree_util.tree_map(lambda p, g: p - 0.05 * g, params, grads)
    assert float(loss(stepped)) < float(loss(params))
    zero = U._smoothness_grads(nets, params, hp._replace(w_smooth=jnp.float32(0.0)), x, next_obs, 0.01, k_noise)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree_util.tree_leaves(zero))
