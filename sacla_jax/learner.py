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

from sacla_jax import lyapunov, sac
from sacla_jax.buffer import Transition
from sacla_jax.config import Config, RunHyperparams
from sacla_jax.networks import Actor, LyapunovNet, TwinCritic, WorldModel
from sacla_jax.world_model import gaussian_nll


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
    return Networks(
        actor=Actor(config.actor_hidden, action_size, config.log_std_min, config.log_std_max),
        critic=TwinCritic(config.critic_hidden),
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


def make_update(nets: Networks, config: Config, equilibrium, action_size: int):
    """update(learner_state, batch, hp, key) -> (learner_state, metrics dict)."""
    target_entropy = -float(action_size)
    lie_kwargs = dict(num_samples=config.lie_samples, estimator=config.lie_estimator)

    def v_fn(nlf_params):
        return lambda x, g: nets.nlf.apply(nlf_params, x, g)

    def update(state: LearnerState, batch: Transition, hp: RunHyperparams, key):
        p, opt = state
        k_pi, k_wm, k_next, k_new = jax.random.split(key, 4)
        x = batch.obs
        g = equilibrium(x)

        # On-policy Lie derivative from off-policy states: u ~ pi(x), x~' ~ f_xi(x, u).
        u = jax.lax.stop_gradient(nets.actor.apply(p.actor, x).sample(seed=k_pi))
        noise_key = k_wm  # the same draws are reused after the NLF/WM update

        def wm_draws(wm_params):
            mean, log_std = nets.wm.apply(wm_params, x, u)
            draws = lyapunov.sample_next_states(mean, log_std, noise_key, **lie_kwargs)
            return jax.lax.stop_gradient(draws)

        draws = wm_draws(p.wm)

        # 1. NLF: minimise the Lyapunov risk, gradients through V(x~') and V(x).
        def nlf_loss(nlf_params):
            lie = lyapunov.lie_derivative(v_fn(nlf_params), x, g, draws)
            v_goal = nets.nlf.apply(nlf_params, g, g)
            return lyapunov.lyapunov_risk(lie, v_goal), lie

        (nlf_loss_value, lie_old), nlf_grads = jax.value_and_grad(nlf_loss, has_aux=True)(p.nlf)
        nlf_params, nlf_opt = _apply(p.nlf, nlf_grads, opt.nlf, hp.nlf_lr)

        # 2. WM: Gaussian NLL on the replayed transitions.
        def wm_loss(wm_params):
            mean, log_std = nets.wm.apply(wm_params, x, batch.action)
            return gaussian_nll(mean, log_std, batch.next_obs)

        wm_loss_value, wm_grads = jax.value_and_grad(wm_loss)(p.wm)
        wm_params, wm_opt = _apply(p.wm, wm_grads, opt.wm, hp.wm_lr)

        # Shaped reward with the NLF and WM as just updated.
        v_new = v_fn(nlf_params)
        lie = lyapunov.lie_derivative(v_new, x, g, wm_draws(wm_params))
        v_goal = v_new(g, g)
        reward = lyapunov.shaped_reward(batch.reward, lie, v_goal, hp.w_r, hp.w_L, hp.w_P)
        reward = jax.lax.stop_gradient(reward)

        # 3. Critics.
        alpha = jnp.exp(p.log_alpha)
        next_action, next_logp = nets.actor.apply(p.actor, batch.next_obs).sample_and_log_prob(
            seed=k_next
        )
        target = sac.critic_target(
            nets.critic.apply(p.critic_target, batch.next_obs, next_action),
            next_logp,
            reward,
            batch.terminated,
            alpha,
            hp.gamma,
        )

        def critic_loss(critic_params):
            return sac.critic_loss(nets.critic.apply(critic_params, x, batch.action), target)

        critic_loss_value, critic_grads = jax.value_and_grad(critic_loss)(p.critic)
        critic_params, critic_opt = _apply(p.critic, critic_grads, opt.critic, hp.critic_lr)

        # 4. Actor, against the updated critics.
        def actor_loss(actor_params):
            action, logp = nets.actor.apply(actor_params, x).sample_and_log_prob(seed=k_new)
            q = nets.critic.apply(critic_params, x, action)
            return sac.actor_loss(q, logp, alpha), logp

        (actor_loss_value, logp), actor_grads = jax.value_and_grad(actor_loss, has_aux=True)(
            p.actor
        )
        actor_params, actor_opt = _apply(p.actor, actor_grads, opt.actor, hp.actor_lr)

        # 5. Temperature, towards the target entropy -|A|.
        alpha_loss, alpha_grad = jax.value_and_grad(sac.temperature_loss)(
            p.log_alpha, jax.lax.stop_gradient(logp), target_entropy
        )
        log_alpha, alpha_opt = _apply(p.log_alpha, alpha_grad, opt.alpha, hp.alpha_lr)

        # 6. Target networks (Polyak).
        critic_target = optax.incremental_update(critic_params, p.critic_target, hp.tau)

        new_state = LearnerState(
            Params(actor_params, critic_params, critic_target, nlf_params, wm_params, log_alpha),
            OptStates(actor_opt, critic_opt, nlf_opt, wm_opt, alpha_opt),
        )
        metrics = {
            "critic_loss": critic_loss_value,
            "actor_loss": actor_loss_value,
            "nlf_loss": nlf_loss_value,
            "wm_loss": wm_loss_value,
            "alpha": alpha,
            "entropy": -jnp.mean(logp),
            "mean_v": jnp.mean(v_fn(p.nlf)(x, g)),
            "neg_lie_share": jnp.mean(lie_old < 0),
            "shaped_reward": jnp.mean(reward),
        }
        return new_state, metrics

    return update
