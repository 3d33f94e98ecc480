"""One whole SACLA/POLYC gradient step against a plain reference written from docs/method.md.

The reference takes separate forward passes, writes every loss out by hand (not through
`sac`, `lyapunov` or `world_model`), and steps with `optax.adam`. Only the network
modules and the random draws (the same keys, split as the learner splits them) are
shared, so a wrong sign, a swapped Polyak argument or a climbing optimiser shows here.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sacla_jax.core import sac
from sacla_jax.core.buffer import Transition
from sacla_jax.core.config import RunHyperparams, preset
from sacla_jax.core.networks import Actor
from sacla_jax.core.update import CertTerms, init_learner, make_networks, make_update

B, OBS, ACT = 16, 4, 1
LRS = dict(actor_lr=3e-3, critic_lr=5e-3, alpha_lr=7e-3, nlf_lr=2e-3, wm_lr=4e-3)


def _equilibrium(x):  # the pendulum's: theta and theta_dot at zero
    return x.at[..., 1].set(0.0).at[..., 3].set(0.0)


def _tanh_gaussian_sample(mean, log_std, key):
    """(a, log pi(a)) of tanh(N(mean, std^2)) by the change of variables."""
    z = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    normal_logp = -0.5 * ((z - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
    log_det = 2 * (jnp.log(2.0) - z - jax.nn.softplus(-2 * z))  # log(1 - tanh(z)^2), stably
    return jnp.tanh(z), jnp.sum(normal_logp - log_det, -1)


def _adam_step(params, grads, lr):
    """One optax.adam step from a fresh state (the learner's states are fresh too)."""
    opt = optax.adam(lr)
    updates, _ = opt.update(grads, opt.init(params), params)
    return optax.apply_updates(params, updates)


def _reference(nets, config, p, batch, hp, key):
    k_pi, k_noise, k_next, k_new = jax.random.split(key, 4)
    x, g = batch.obs, _equilibrium(batch.obs)
    gaussian = lambda ap, obs: nets.actor.apply(ap, obs, method=Actor.gaussian)
    u, _ = _tanh_gaussian_sample(*gaussian(p.actor, x), k_pi)

    def draws(wm_params):  # K WM samples of x' for (x, u), the same noise for old and new WM
        mean, log_std = nets.wm.apply(wm_params, x, u)
        noise = jax.random.normal(k_noise, (config.lie_samples, *mean.shape))
        return jax.lax.stop_gradient(mean + jnp.exp(log_std) * noise)

    def lie_and_v_goal(nlf_params, next_states):
        v = lambda s: nets.nlf.apply(nlf_params, s, g)
        lie = jnp.mean(jnp.stack([v(s) for s in next_states]), 0) - v(x)
        return lie, v(g)

    # 1. NLF: E[max(0, LV) + V(g)^2], gradients through V(x') and V(x)
    def nlf_loss(q):
        lie, v_g = lie_and_v_goal(q, draws(p.wm))
        return jnp.mean(jnp.maximum(lie, 0.0) + v_g**2)

    losses = dict(nlf_loss=nlf_loss(p.nlf))
    nlf = _adam_step(p.nlf, jax.grad(nlf_loss)(p.nlf), hp.nlf_lr)

    # 2. WM: Gaussian NLL of x' given (x, a), summed over dimensions
    def wm_loss(q):
        mean, log_std = nets.wm.apply(q, x, batch.action)
        z = (batch.next_obs - mean) / jnp.exp(log_std)
        return jnp.mean(jnp.sum(0.5 * z**2 + log_std + 0.5 * jnp.log(2 * jnp.pi), -1))

    losses["wm_loss"] = wm_loss(p.wm)
    wm = _adam_step(p.wm, jax.grad(wm_loss)(p.wm), hp.wm_lr)

    # the shaped reward with the NLF and WM just updated
    lie, v_g = lie_and_v_goal(nlf, draws(wm))
    reward = hp.w_r * batch.reward + hp.w_L * (jnp.maximum(lie, 0.0) + v_g**2) + hp.w_P * jnp.minimum(0.0, -lie)

    # 3. critics: y = r' + gamma (1 - terminated) (min Q_target(x', a') - alpha log pi(a'|x'))
    alpha = jnp.exp(p.log_alpha)
    a_next, logp_next = _tanh_gaussian_sample(*gaussian(p.actor, batch.next_obs), k_next)
    q_next = nets.critic.apply(p.critic_target, batch.next_obs, a_next)
    y = reward + hp.gamma * (1.0 - batch.terminated) * (jnp.minimum(q_next[0], q_next[1]) - alpha * logp_next)

    def critic_loss(q):
        q1, q2 = nets.critic.apply(q, x, batch.action)
        return 0.5 * (jnp.mean((q1 - y) ** 2) + jnp.mean((q2 - y) ** 2))

    losses["shaped_reward"] = jnp.mean(reward)
    losses["critic_loss"] = critic_loss(p.critic)
    critic = _adam_step(p.critic, jax.grad(critic_loss)(p.critic), hp.critic_lr)

    # 4. actor against the new critics: E[alpha log pi(a|x) - min Q(x, a)]
    def actor_loss(ap):
        a, logp = _tanh_gaussian_sample(*gaussian(ap, x), k_new)
        q1, q2 = nets.critic.apply(critic, x, a)
        return jnp.mean(alpha * logp - jnp.minimum(q1, q2)), logp

    (losses["actor_loss"], logp), actor_grads = jax.value_and_grad(actor_loss, has_aux=True)(p.actor)
    losses["entropy"] = -jnp.mean(logp)
    actor = _adam_step(p.actor, actor_grads, hp.actor_lr)

    # 5. temperature: descend -log_alpha (log pi + target_entropy), target entropy -|A|
    alpha_grad = -jnp.mean(logp + (-ACT))
    log_alpha = _adam_step(p.log_alpha, alpha_grad, hp.alpha_lr)

    # 6. Polyak: target <- tau new + (1 - tau) target
    target = jax.tree_util.tree_map(lambda new, old: hp.tau * new + (1 - hp.tau) * old, critic, p.critic_target)
    params = dict(actor=actor, critic=critic, critic_target=target, nlf=nlf, wm=wm, log_alpha=log_alpha)
    return params, losses


@pytest.fixture(scope="module")
def setup():
    config = preset("pendulum", actor_hidden=(8,), critic_hidden=(8,), nlf_hidden=(8,), wm_hidden=(8,), batch_size=B)
    nets = make_networks(config, OBS, ACT)
    k_init, k_batch, k_perturb = jax.random.split(jax.random.PRNGKey(7), 3)
    state = init_learner(nets, config, k_init, OBS, ACT)
    # a target that differs from the critic, and alpha away from 1, so both matter
    leaves, tree = jax.tree_util.tree_flatten(state.params.critic_target)
    keys = jax.random.split(k_perturb, len(leaves))
    target = tree.unflatten([w + 0.3 * jax.random.normal(k, w.shape) for w, k in zip(leaves, keys, strict=True)])
    state = state._replace(params=state.params._replace(critic_target=target, log_alpha=jnp.float32(-0.7)))
    ks = jax.random.split(k_batch, 4)
    obs = jax.random.normal(ks[0], (B, OBS))
    batch = Transition(
        obs=obs,
        action=jax.random.uniform(ks[1], (B, ACT), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], (B,)),
        next_obs=obs + 0.1 * jax.random.normal(ks[3], (B, OBS)),
        terminated=(jnp.arange(B) % 4 == 0).astype(jnp.float32),
    )
    return config, nets, state, batch, jax.jit(make_update(nets, config, _equilibrium, ACT))


@pytest.mark.parametrize("weights", [(1.0, 0.0, 0.0), (0.5, 0.5, 0.0), (0.5, 0.0, 0.5)], ids=["sac", "sacla", "polyc"])
def test_one_update_equals_the_plain_reference(setup, weights):
    config, nets, state, batch, update = setup
    hp = RunHyperparams(*map(jnp.float32, weights), gamma=jnp.float32(0.97), tau=jnp.float32(0.05),
                        **{k: jnp.float32(v) for k, v in LRS.items()})
    key = jax.random.PRNGKey(3)
    new, metrics = update(state, batch, hp, key)
    ref, losses = _reference(nets, config, state.params, batch, hp, key)
    # The losses and the mean shaped reward: Adam's first step moves each weight by about
    # lr * sign(gradient), so these, not the parameters, show the gradients' sizes.
    for name, expected in losses.items():
        assert float(metrics[name]) == pytest.approx(float(expected), rel=1e-5, abs=1e-7), name
    for name, expected in ref.items():
        got = getattr(new.params, name)
        leaves = jax.tree_util.tree_leaves
        before = leaves(getattr(state.params, name))
        assert max(np.abs(a - b).max() for a, b in zip(leaves(got), before, strict=True)) > 1e-4, f"{name} did not move"
        for a, b in zip(leaves(got), leaves(expected), strict=True):
            # Adam's first step is lr * g / (|g| + eps): tiny gradients make it sensitive
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=2e-6, err_msg=name)
    assert float(metrics["alpha"]) == pytest.approx(np.exp(-0.7), rel=1e-6)


def test_the_nlf_and_wm_losses_fall_after_their_own_step(setup):
    # Descending, not climbing: a second look at the same batch after one update gives a
    # lower NLF and WM loss. (The critic's target moves with the step, so its loss need not.)
    config, nets, state, batch, update = setup
    hp = RunHyperparams(*map(jnp.float32, (0.5, 0.5, 0.0)), gamma=jnp.float32(0.97), tau=jnp.float32(0.05),
                        **{k: jnp.float32(v) for k, v in LRS.items()})
    key = jax.random.PRNGKey(4)
    once, m1 = update(state, batch, hp, key)
    _, m2 = update(once, batch, hp, key)
    for name in ("nlf_loss", "wm_loss"):
        assert float(m2[name]) < float(m1[name]), name


def test_temperature_rises_when_entropy_is_below_target():
    # log pi = 2 > -target_entropy = 1 (entropy below target): the gradient on log_alpha is
    # negative, so gradient descent raises alpha; at high entropy it lowers it.
    low_entropy, high_entropy = jnp.full((8,), 2.0), jnp.full((8,), -3.0)
    assert float(jax.grad(sac.temperature_loss)(0.0, low_entropy, -1.0)) == pytest.approx(-1.0)
    assert float(jax.grad(sac.temperature_loss)(0.0, high_entropy, -1.0)) == pytest.approx(4.0)


def test_critic_target_and_losses_by_hand():
    q_next = jnp.array([[1.0, 2.0], [3.0, 0.5]])  # twin critics x 2 samples
    y = sac.critic_target(q_next, jnp.array([0.5, -1.0]), jnp.array([1.0, 2.0]), jnp.array([0.0, 1.0]), 0.2, 0.9)
    # sample 0: 1 + 0.9 (min(1, 3) - 0.2 * 0.5) = 1.81; sample 1 terminated: 2
    np.testing.assert_allclose(y, [1.81, 2.0], rtol=1e-6)
    q = jnp.array([[2.0, 2.0], [1.0, 3.0]])
    # 0.5 * (mean((0.19, 0)^2) + mean((-0.81, 1)^2))
    assert float(sac.critic_loss(q, y)) == pytest.approx(0.5 * (0.19**2 / 2 + (0.81**2 + 1.0) / 2), rel=1e-5)
    # actor: mean(alpha logp - min q) = mean(0.2 * (0.5, -1) - (1, 2))
    assert float(sac.actor_loss(q, jnp.array([0.5, -1.0]), 0.2)) == pytest.approx((0.1 - 1.0 - 0.2 - 2.0) / 2)


def test_the_settle_penalty_lowers_the_shaped_reward_by_its_weight(setup):
    """cert:BETA:settle: the mean shaped reward falls by w_settle x the capped relative hinge
    of V_set along the replayed steps, written out here with the NLF the step produced."""
    _, nets, state, batch, _ = setup
    config = preset("pendulum", methods=("cert:0.5:settle",), actor_hidden=(8,), critic_hidden=(8,),
                    nlf_hidden=(8,), wm_hidden=(8,), batch_size=B, cert_domain_batch=8, cert_cex_batch=8)
    lo, hi = -jnp.ones(OBS), jnp.ones(OBS)
    cert = CertTerms(lambda key, n: jax.random.uniform(key, (n, OBS), minval=lo, maxval=hi), lo, hi, None)
    state = state._replace(cex=cert.sample_states(jax.random.PRNGKey(5), config.cert_cex_batch))
    update = jax.jit(make_update(nets, config, _equilibrium, ACT, cert))
    kappa, w_settle = 0.1, 0.5
    hp = RunHyperparams(*map(jnp.float32, (0.5, 0.5, 0.0)), gamma=jnp.float32(0.97), tau=jnp.float32(0.05),
                        **{k: jnp.float32(v) for k, v in LRS.items()}, kappa=jnp.float32(kappa),
                        w_domain=jnp.float32(1.0), w_cex=jnp.float32(1.0))
    key = jax.random.PRNGKey(6)
    new, without = update(state, batch, hp, key)
    _, with_settle = update(state, batch, hp._replace(w_settle=jnp.float32(w_settle)), key)
    v_set = lambda s: nets.nlf.apply(new.params.nlf, s, _equilibrium(s))
    v_x, v_next = v_set(batch.obs), v_set(batch.next_obs)
    hinge = np.minimum(1.0, np.maximum(0.0, v_next - (1 - kappa) * v_x) / (v_x + 1e-6))
    assert 0.0 < hinge.mean() < 1.0  # the case exercises the hinge, not only its cap or zero
    drop = float(without["shaped_reward"]) - float(with_settle["shaped_reward"])
    assert drop == pytest.approx(w_settle * float(hinge.mean()), rel=1e-4)
