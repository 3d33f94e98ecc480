"""One SACLA gradient step for one run: NLF, WM, critics, actor, temperature, targets.

The order is the paper's Algorithm 1. The shaped reward uses the NLF and WM as just
updated in this step. Learning rates, tau, gamma and the method weights come from the
per-run `RunHyperparams`, so this function is vmapped over runs as it is.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from sacla_jax.core import certificate_loss, lyapunov, sac
from sacla_jax.core.buffer import Transition
from sacla_jax.core.config import Config, RunHyperparams
from sacla_jax.core.networks import Actor, LyapunovNet, TwinCritic, WorldModel, deterministic_action, tanh_gaussian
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
    # the cert methods' counterexamples, (cert_cex_batch, d), moved every step; (0, d) in a
    # program without a cert method
    cex: jax.Array


class CertTerms(NamedTuple):
    """What the cert methods' NLF terms take from the env (the trainer builds it)."""

    sample_states: Callable  # (key, n) -> (n, d) uniform states of the env's certificate domain
    lo: jax.Array  # (d,) the domain box: the counterexamples stay in it
    hi: jax.Array
    true_step: Callable | None  # (x (n, d), u (n, a)) -> x' (n, d): the env's step from x; for true-lie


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
    "cert_violation",  # cert: share of domain samples where V falls by less than kappa V (0 elsewhere)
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


def init_learner(nets: Networks, config: Config, key, obs_size: int, action_size: int,
                 cert: CertTerms | None = None):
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
    if config.certificate_terms:  # its own key: the paper's programs draw exactly as before
        cex = cert.sample_states(jax.random.fold_in(key, 5), config.cert_cex_batch)
    else:
        cex = jnp.zeros((0, obs_size), jnp.float32)
    return LearnerState(params, opt, cex)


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


def _nlf_step(nets: Networks, p: Params, opt: OptStates, hp: RunHyperparams, x, g, draws, cert_batch=None):
    """1. Minimise the Lyapunov risk; gradients through V(x~') and V(x) (eq. 3). A cert
    program adds its margin and the certificate terms on `cert_batch` (_CertBatch)."""

    def loss(nlf_params):
        v_fn = _v_fn(nets, nlf_params)
        lie, v_x, v_g = lyapunov.lie_terms(v_fn, x, g, draws)
        if cert_batch is None:
            return lyapunov.lyapunov_risk(lie, v_g), (lie, v_x, jnp.zeros(()))
        hinge = jax.nn.relu(cert_batch.excess(v_fn, hp))
        n = cert_batch.num_domain
        terms = hp.w_domain * jnp.mean(hinge[:n]) + hp.w_cex * jnp.mean(hinge[n:])
        value = certificate_loss.risk_with_margin(lie, v_x, v_g, hp.kappa) + terms
        return value, (lie, v_x, jnp.mean(hinge[:n] > 0))

    (value, (lie, v_x, violation)), grads = jax.value_and_grad(loss, has_aux=True)(p.nlf)
    params, opt_state = _apply(p.nlf, grads, opt.nlf, hp.nlf_lr)
    return params, opt_state, value, lie, v_x, violation


class _CertBatch(NamedTuple):
    """The states of one step's certificate terms: `num_domain` fresh domain samples, then the
    counterexamples, with their closed-loop next states by the WM mean and (true-lie) by the
    env; all constants for the NLF's gradient."""

    states: jax.Array  # (n + c, d)
    goals: jax.Array
    next_wm: jax.Array
    next_true: jax.Array | None
    num_domain: int

    def excess(self, v_fn, hp: RunHyperparams):
        """(n + c,) certificate_loss.relative_excess by the WM's step, or mixed with the env's
        by w_true_lie."""
        v = v_fn(self.states, self.goals)
        wm = certificate_loss.relative_excess(v, v_fn(self.next_wm, self.goals), hp.kappa)
        if self.next_true is None:
            return wm
        true = certificate_loss.relative_excess(v, v_fn(self.next_true, self.goals), hp.kappa)
        return (1.0 - hp.w_true_lie) * wm + hp.w_true_lie * true


def _settle_penalty(nets: Networks, nlf_params, v_x, next_obs, equilibrium, hp: RunHyperparams):
    """certificate_loss.settle_penalty on the replayed transitions, with V_set(x) = V(x, g(x))
    on both sides, as the certificate measures it; v_x = V_set(x) is the Lie terms' own."""
    v_next = _v_fn(nets, nlf_params)(next_obs, equilibrium(next_obs))
    return certificate_loss.settle_penalty(v_x, v_next, hp.kappa)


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


def _smoothness_grads(nets: Networks, actor_params, hp: RunHyperparams, x, next_obs, noise_std: float, key):
    """w_smooth x the gradient of certificate_loss.smoothness_loss w.r.t. the actor (cert:BETA:smooth)."""
    noisy = x + noise_std * jax.random.normal(key, x.shape, x.dtype)
    n = x.shape[0]

    def loss(ap):
        mean, _ = nets.actor.apply(ap, jnp.concatenate([x, next_obs, noisy]), method=Actor.gaussian)
        a = jnp.tanh(mean)
        return certificate_loss.smoothness_loss(a[:n], a[n:2 * n], a[2 * n:])

    return jax.tree_util.tree_map(lambda g: hp.w_smooth * g, jax.grad(loss)(actor_params))


def _actor_step(nets: Networks, p: Params, opt: OptStates, hp: RunHyperparams, x, pi_x, pi_vjp,
                critic_params, key, smooth=None):
    """4. Actor against the updated critics; smooth: (next_obs, noise std, key) adds the smoothness
    loss's gradient (a cert run with smooth; compiled in only then)."""
    value, logp, grads = actor_loss_and_grad(nets, critic_params, x, pi_x, pi_vjp, jnp.exp(p.log_alpha), key)
    if smooth is not None:
        extra = _smoothness_grads(nets, p.actor, hp, x, *smooth)
        grads = jax.tree_util.tree_map(jnp.add, grads, extra)
    params, opt_state = _apply(p.actor, grads, opt.actor, hp.actor_lr)
    return params, opt_state, value, logp


def _alpha_step(p: Params, opt: OptStates, hp: RunHyperparams, logp, target_entropy: float):
    """5. Temperature, towards the target entropy -|A|."""
    grad = jax.grad(sac.temperature_loss)(p.log_alpha, jax.lax.stop_gradient(logp), target_entropy)
    return _apply(p.log_alpha, grad, opt.alpha, hp.alpha_lr)


def _closed_loop_next(nets: Networks, actor_params, wm_params, cert: CertTerms, x, with_true: bool):
    """The closed loop's next state from x under the deterministic action tanh(mean): by the
    WM mean, and by the env's step when `with_true` (else None)."""
    u = deterministic_action(nets.actor.apply(actor_params, x))
    next_wm = nets.wm.apply(wm_params, x, u)[0]
    return next_wm, (cert.true_step(x, u) if with_true else None)


def _cert_batch(nets: Networks, config: Config, cert: CertTerms, equilibrium, p: Params, cex, key) -> _CertBatch:
    states = jnp.concatenate([cert.sample_states(key, config.cert_domain_batch), cex])
    next_wm, next_true = jax.lax.stop_gradient(
        _closed_loop_next(nets, p.actor, p.wm, cert, states, config.true_lie_terms))
    return _CertBatch(states, equilibrium(states), next_wm, next_true, config.cert_domain_batch)


def _move_counterexamples(nets: Networks, config: Config, cert: CertTerms, equilibrium, p: Params,
                          hp: RunHyperparams, cex, key):
    """One ascent step of every counterexample on the violation of the updated NLF (before its
    hinge, so that satisfied points move too), then a share of them redrawn from the domain."""

    def violation(y):
        next_wm, next_true = _closed_loop_next(nets, p.actor, p.wm, cert, y, config.true_lie_terms)
        return _CertBatch(y, equilibrium(y), next_wm, next_true, 0).excess(_v_fn(nets, p.nlf), hp)

    k_fresh, k_keep = jax.random.split(key)
    moved = certificate_loss.ascend(cex, violation, cert.lo, cert.hi, config.cert_cex_step)
    fresh = cert.sample_states(k_fresh, cex.shape[0])
    return jax.lax.stop_gradient(certificate_loss.refresh(moved, fresh, k_keep, config.cert_cex_refresh))


def make_update(nets: Networks, config: Config, equilibrium, action_size: int, cert: CertTerms | None = None):
    """update(learner_state, batch, hp, key) -> (learner_state, metrics dict). A program with
    a cert method needs `cert` (the env's certificate domain)."""
    target_entropy = -float(action_size)
    if config.certificate_terms and cert is None:
        raise ValueError("make_update: a program with a cert method needs the env's CertTerms")

    def update(state: LearnerState, batch: Transition, hp: RunHyperparams, key):
        p, opt, cex = state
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
            cert_batch, k_cex = None, None
            if config.certificate_terms:  # keys of their own: the paper's programs draw as before
                k_domain, k_cex = jax.random.split(jax.random.fold_in(key, 7))
                cert_batch = _cert_batch(nets, config, cert, equilibrium, p, cex, k_domain)
            nlf_params, nlf_opt, nlf_loss, lie_old, v_old, violation = _nlf_step(
                nets, p, opt, hp, x, g, _wm_draws(nets, config, p.wm, x, u, k_noise), cert_batch
            )
        wm_params, wm_opt, wm_loss = jax.named_call(_wm_step, name="wm_update")(nets, p, opt, hp, batch)
        # The shaped reward uses the NLF and WM as just updated (same u, same WM noise).
        with jax.named_scope("shaped_reward"):
            lie, v_x, v_g = lyapunov.lie_terms(
                _v_fn(nets, nlf_params), x, g, _wm_draws(nets, config, wm_params, x, u, k_noise)
            )
            reward = lyapunov.shaped_reward(batch.reward, lie, v_g, hp.w_r, hp.w_L, hp.w_P)
            if config.settle_terms:  # compiled in only then: the other programs are unchanged
                settle = _settle_penalty(nets, nlf_params, v_x, batch.next_obs, equilibrium, hp)
                reward = reward - hp.w_settle * settle
            reward = jax.lax.stop_gradient(reward)
        pi_next = jax.lax.stop_gradient(pi_next)
        critic_params, critic_opt, critic_loss = jax.named_call(_critic_step, name="critic_update")(
            nets, p, opt, hp, batch, reward, pi_next, k_next)
        smooth = None
        if config.smooth_terms:  # a key of its own: the other programs draw as before
            smooth = (batch.next_obs, config.cert_smooth_noise, jax.random.fold_in(key, 11))
        actor_params, actor_opt, actor_loss, logp = jax.named_call(_actor_step, name="actor_update")(
            nets, p, opt, hp, x, pi_x, pi_vjp, critic_params, k_new, smooth)
        log_alpha, alpha_opt = jax.named_call(_alpha_step, name="alpha_update")(p, opt, hp, logp, target_entropy)
        # 6. Target networks (Polyak).
        with jax.named_scope("target_update"):
            critic_target = optax.incremental_update(critic_params, p.critic_target, hp.tau)

        new_params = Params(actor_params, critic_params, critic_target, nlf_params, wm_params, log_alpha)
        if config.certificate_terms:
            with jax.named_scope("counterexamples"):
                cex = _move_counterexamples(nets, config, cert, equilibrium, new_params, hp, cex, k_cex)
        new_state = LearnerState(new_params, OptStates(actor_opt, critic_opt, nlf_opt, wm_opt, alpha_opt), cex)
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
            "cert_violation": violation,
        }
        return new_state, metrics

    return update
