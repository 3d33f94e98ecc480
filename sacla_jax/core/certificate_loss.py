"""The certificate-oriented NLF terms (the `cert:BETA` methods): a decrease condition with a
margin, on states beyond the replay buffer, and the counterexamples that keep finding where
it fails. Pure and batched over a leading sample axis, like lyapunov.py.

The paper's risk asks only `LV(x) < 0` at replayed states. A certified sublevel set needs
more: `V(F(x)) - V(x) <= -m` with a margin everywhere in the set, where F is the closed loop
(the deterministic policy's action, then the dynamics). So the NLF of a cert method also
minimises

    kappa-margin hinge   max(0, V(F(x)) - (1 - kappa) V(x)) / (V(x) + delta)

on uniform samples of the env's certificate domain and on a persistent set of
counterexamples, moved each step by one signed-gradient ascent step on the violation
before its hinge (relative_excess). The hinge is divided by V(x) (a constant for the gradient): the condition is
about the relative decrease, and V cannot satisfy it by shrinking.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

DELTA = 1e-6  # keeps the relative hinge finite where V(x) is 0 (the equilibrium set)


def relative_excess(v_x, v_next, kappa, delta: float = DELTA):
    """Per sample (V(x') - (1 - kappa) V(x)) / (V(x) + delta), V(x) held constant in the
    denominator: how far one step falls short of the decrease the margin asks, <= 0 where V
    falls by at least the fraction kappa. The counterexamples climb it: unlike the hinge it
    has a gradient where the condition holds, so they move towards where it fails."""
    return (v_next - (1.0 - kappa) * v_x) / (jax.lax.stop_gradient(v_x) + delta)


def margin_hinge(v_x, v_next, kappa, delta: float = DELTA):
    """Per sample max(0, relative_excess): 0 where V falls by at least the fraction kappa."""
    return jax.nn.relu(relative_excess(v_x, v_next, kappa, delta))


def settle_penalty(v_x, v_next, kappa, delta: float = DELTA):
    """Per transition min(1, margin_hinge) on the env's own step x -> x' (cert:BETA:settle):
    the shaped reward subtracts it, so the policy is paid for steps that contract V by the
    fraction kappa, near the equilibrium too, where the relative form does not vanish with
    V. Capped at 1 so that one penalised step costs at most one step's weight."""
    return jnp.minimum(1.0, margin_hinge(v_x, v_next, kappa, delta))


def smoothness_loss(a_x, a_next, a_noisy):
    """The actor's smoothness (cert:BETA:smooth, after CAPS, Mysore et al. 2021), on deterministic
    actions (n, a): mean ||a(x) - a(x')||^2 over replayed transitions (temporal) plus mean
    ||a(x) - a(x + sigma eps)||^2 (spatial). Squared, so its gradient vanishes with the
    difference. A policy whose action jumps at the scale of the tolerance box has no
    linearisation there, and no quadratic certifies it (docs/limitations.md)."""
    temporal = jnp.mean(jnp.sum((a_x - a_next) ** 2, -1))
    spatial = jnp.mean(jnp.sum((a_x - a_noisy) ** 2, -1))
    return temporal + spatial


def risk_with_margin(lie, v_x, v_goal, kappa):
    """The paper's Lyapunov risk with a margin on the replayed states,
    E[max(0, LV(x) + kappa V(x)) + V(g)^2]: the paper's eq. 2 at kappa = 0."""
    return jnp.mean(jax.nn.relu(lie + kappa * v_x) + v_goal**2)


def ascend(x, violation_fn, lo, hi, step):
    """One signed-gradient ascent step of every row of x (n, d) on violation_fn(x) -> (n,),
    `step` a fraction of the domain's width per axis, the result clipped into [lo, hi]."""
    grad = jax.grad(lambda y: jnp.sum(violation_fn(y)))(x)
    return jnp.clip(x + step * (hi - lo) * jnp.sign(grad), lo, hi)


def refresh(x, fresh, key, fraction: float):
    """Replace each row of x by the same row of `fresh` with probability `fraction`, so the
    counterexamples keep exploring the domain instead of settling in one corner."""
    keep = jax.random.uniform(key, (x.shape[0], 1)) >= fraction
    return jnp.where(keep, x, fresh)
