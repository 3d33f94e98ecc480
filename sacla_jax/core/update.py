"""One SACLA gradient step for one run: NLF, WM, critics, actor, temperature, targets.

The order is the paper's Algorithm 1. The shaped reward uses the NLF and WM as just
updated in this step. Learning rates, tau, gamma and the method weights come from the
per-run `RunHyperparams`, so this function is vmapped over runs as it is.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from sacla_jax.core import lyapunov, sac
from sacla_jax.core.buffer import Transition
from sacla_jax.core.config import Config, RunHyperparams
from sacla_jax.core.networks import Actor, LyapunovNet, TwinCritic, WorldModel, tanh_gaussian
from sacla_jax.core.world_model import gaussian_nll


class Params(NamedTuple):
    actor: dict
    critic: dict
    critic_target: dict
    nlf: dict
    wm: dict
    log_alpha: jax.Array


class OptStates(NamedTuple):
    actor: optax.OptState
    critic: optax.OptState
    nlf: optax.OptState
    wm: optax.OptState
    alpha: optax.OptState


class LearnerState(NamedTuple):
    params: Params
    opt: OptStates


METRIC_NAMES = (
    "critic_loss",
    "actor_loss",
    "nlf_loss",
    "wm_loss",
    "alpha",
    "entropy",
    "mean_v",
    "neg_lie_share",
    "shaped_reward",
)


class Networks(NamedTuple):
    actor: Actor
    critic: TwinCritic
    nlf: LyapunovNet
    wm: WorldModel


def make_networks(config: Config, obs_size: int, action_size: int) -> Networks:
    sac_dtype = None if config.sac_dtype == "float32" else jnp.dtype(config.sac_dtype)
    return Networks(
        actor=Actor(config.actor_hidden, action_size, config.log_std_min, config.log_std_max, sac_dtype),
        critic=TwinCritic(config.critic_hidden, sac_dtype),
        nlf=LyapunovNet(config.nlf_hidden, config.nlf_form, config.nlf_eps),
        wm=WorldModel(config.wm_hidden, obs_size, config.wm_min_log_std, config.wm_max_log_std),
    )


# Adam's moment estimates only; the per-run learning rate is applied by `_apply`, so it
# can be a vmapped leaf instead of a constant baked into the optimiser.
_ADAM = optax.scale_by_adam()


def _apply(params, grads, opt_state, lr):
    updates, opt_state = _ADAM.update(grads, opt_state, params)
    params = jax.tree_util.tree_map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state


def init_learner(nets: Networks, config: Config, key, obs_size: int, action_size: int):
    k_actor, k_critic, k_nlf, k_wm = jax.random.split(key, 4)
    obs = jnp.zeros((1, obs_size))
    act = jnp.zeros((1, action_size))
    params = Params(
        actor=nets.actor.init(k_actor, obs),
        critic=(critic := nets.critic.init(k_critic, obs, act)),
        critic_target=critic,
        nlf=nets.nlf.init(k_nlf, obs, obs),
        wm=nets.wm.init(k_wm, obs, act),
        log_alpha=jnp.log(jnp.asarray(config.init_alpha, jnp.float32)),
    )
    opt = OptStates(
        actor=_ADAM.init(params.actor),
        critic=_ADAM.init(params.critic),
        nlf=_ADAM.init(params.nlf),
        wm=_ADAM.init(params.wm),
        alpha=_ADAM.init(params.log_alpha),
    )
    return LearnerState(params, opt)


def actor_forward(nets: Networks, actor_params, x, next_obs):
    """The actor's (mean, log_std) on x and on x' from ONE forward pass over [x; x'], and
    its VJP on the x half (for `actor_loss_and_grad`); the backward skips the x' rows."""
    (pi_x, pi_next), pi_vjp = jax.vjp(
        lambda ap: nets.actor.apply(ap, x, next_obs, method=Actor.gaussian_pair), actor_params
    )
    return pi_x, pi_next, pi_vjp


def actor_loss_and_grad(nets: Networks, critic_params, x, pi_x, pi_vjp, alpha, key):
    """SAC's actor loss on x and its gradient w.r.t. the actor params, carried back through
    the forward pass `actor_forward` already did (x' is a constant there)."""

    def loss(pi):
        action, logp = tanh_gaussian(*pi).sample_and_log_prob(seed=key)
        return sac.actor_loss(nets.critic.apply(critic_params, x, action), logp, alpha), logp

    (value, logp), pi_grad = jax.value_and_grad(loss, has_aux=True)(pi_x)
    (grads,) = pi_vjp((pi_grad, jax.tree_util.tree_map(jnp.zeros_like, pi_grad)))
    return value, logp, grads


def _v_fn(nets: Networks, nlf_params):
    return lambda x, g: nets.nlf.apply(nlf_params, x, g)


def _wm_draws(nets: Networks, config: Config, wm_params, x, u, noise_key):
    """WM next-state draws for (x, u); the same noise_key gives the same noise."""
    mean, log_std = nets.wm.apply(wm_params, x, u)
    draws = lyapunov.sample_next_states(
        mean, log_std, noise_key, num_samples=config.lie_samples, estimator=config.lie_estimator
    )
    return jax.lax.stop_gradient(draws)


def _nlf_step(nets: Networks, p: Params, opt: OptStates, hp: RunHyperparams, x, g, draws):
    """1. Minimise the Lyapunov risk; gradients through V(x~') and V(x) (eq. 3)."""

    def loss(nlf_params):
        lie, v_x, v_g = lyapunov.lie_terms(_v_fn(nets, nlf_params), x, g, draws)
        return lyapunov.lyapunov_risk(lie, v_g), (lie, v_x)

    (value, (lie, v_x)), grads = jax.value_and_grad(loss, has_aux=True)(p.nlf)
    params, opt_state = _apply(p.nlf, grads, opt.nlf, hp.nlf_lr)
    return params, opt_state, value, lie, v_x


def _wm_step(nets: Networks, p: Params, opt: OptStates, hp: RunHyperparams, batch: Transition):
    """2. Gaussian NLL on the replayed transitions."""

    def loss(wm_params):
        mean, log_std = nets.wm.apply(wm_params, batch.obs, batch.action)
        return gaussian_nll(mean, log_std, batch.next_obs)

    value, grads = jax.value_and_grad(loss)(p.wm)
    params, opt_state = _apply(p.wm, grads, opt.wm, hp.wm_lr)
    return params, opt_state, value


def _critic_step(nets: Networks, p: Params, opt: OptStates, hp: RunHyperparams, batch: Transition,
                 reward, next_pi, key):
    """3. Twin critics on the shaped reward; only `terminated` stops bootstrapping."""
    alpha = jnp.exp(p.log_alpha)
    next_action, next_logp = tanh_gaussian(*next_pi).sample_and_log_prob(seed=key)
    next_q = nets.critic.apply(p.critic_target, batch.next_obs, next_action)
    target = sac.critic_target(next_q, next_logp, reward, batch.terminated, alpha, hp.gamma)

    def loss(critic_params):
        return sac.critic_loss(nets.critic.apply(critic_params, batch.obs, batch.action), target)

    value, grads = jax.value_and_grad(loss)(p.critic)
    params, opt_state = _apply(p.critic, grads, opt.critic, hp.critic_lr)
    return params, opt_state, value


def _actor_step(nets: Networks, p: Params, opt: OptStates, hp: RunHyperparams, x, pi_x, pi_vjp,
                critic_params, key):
    """4. Actor against the updated critics."""
    value, logp, grads = actor_loss_and_grad(nets, critic_params, x, pi_x, pi_vjp, jnp.exp(p.log_alpha), key)
    params, opt_state = _apply(p.actor, grads, opt.actor, hp.actor_lr)
    return params, opt_state, value, logp


def _alpha_step(p: Params, opt: OptStates, hp: RunHyperparams, logp, target_entropy: float):
    """5. Temperature, towards the target entropy -|A|."""
    grad = jax.grad(sac.temperature_loss)(p.log_alpha, jax.lax.stop_gradient(logp), target_entropy)
    return _apply(p.log_alpha, grad, opt.alpha, hp.alpha_lr)


def make_update(nets: Networks, config: Config, equilibrium, action_size: int):
    """update(learner_state, batch, hp, key) -> (learner_state, metrics dict)."""
    target_entropy = -float(action_size)

    def update(state: LearnerState, batch: Transition, hp: RunHyperparams, key):
        p, opt = state
        k_pi, k_noise, k_next, k_new = jax.random.split(key, 4)
        x = batch.obs
        g = equilibrium(x)
        # One actor forward over [x; x'] with the step's (old) actor: it gives u ~ pi(x) for
        # the Lie derivative, a' ~ pi(x') for the critic target and, by its VJP, the actor
        # loss's gradient. Same distributions as three separate forwards, fewer and larger
        # matmuls (a 512-row matmul costs little more than a 256-row one on the CPU).
        pi_x, pi_next, pi_vjp = jax.named_call(actor_forward, name="actor_forward")(nets, p.actor, x, batch.next_obs)
        # On-policy Lie derivative from off-policy states: u ~ pi(x), x~' ~ f_xi(x, u).
        u = jax.lax.stop_gradient(tanh_gaussian(*pi_x).sample(seed=k_pi))

        with jax.named_scope("nlf_update"):
            nlf_params, nlf_opt, nlf_loss, lie_old, v_old = _nlf_step(
                nets, p, opt, hp, x, g, _wm_draws(nets, config, p.wm, x, u, k_noise)
            )
        wm_params, wm_opt, wm_loss = jax.named_call(_wm_step, name="wm_update")(nets, p, opt, hp, batch)
        # The shaped reward uses the NLF and WM as just updated (same u, same WM noise).
        with jax.named_scope("shaped_reward"):
            lie, _, v_g = lyapunov.lie_terms(
                _v_fn(nets, nlf_params), x, g, _wm_draws(nets, config, wm_params, x, u, k_noise)
            )
            reward = jax.lax.stop_gradient(lyapunov.shaped_reward(batch.reward, lie, v_g, hp.w_r, hp.w_L, hp.w_P))
        pi_next = jax.lax.stop_gradient(pi_next)
        critic_params, critic_opt, critic_loss = jax.named_call(_critic_step, name="critic_update")(
            nets, p, opt, hp, batch, reward, pi_next, k_next)
        actor_params, actor_opt, actor_loss, logp = jax.named_call(_actor_step, name="actor_update")(
            nets, p, opt, hp, x, pi_x, pi_vjp, critic_params, k_new)
        log_alpha, alpha_opt = jax.named_call(_alpha_step, name="alpha_update")(p, opt, hp, logp, target_entropy)
        # 6. Target networks (Polyak).
        with jax.named_scope("target_update"):
            critic_target = optax.incremental_update(critic_params, p.critic_target, hp.tau)

        new_state = LearnerState(
            Params(actor_params, critic_params, critic_target, nlf_params, wm_params, log_alpha),
            OptStates(actor_opt, critic_opt, nlf_opt, wm_opt, alpha_opt),
        )
        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "nlf_loss": nlf_loss,
            "wm_loss": wm_loss,
            "alpha": jnp.exp(p.log_alpha),
            "entropy": -jnp.mean(logp),
            "mean_v": jnp.mean(v_old),
            "neg_lie_share": jnp.mean(lie_old < 0),
            "shaped_reward": jnp.mean(reward),
        }
        return new_state, metrics

    return update
