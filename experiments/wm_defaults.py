"""Why the WM default is 64-64 ReLU at lr 1e-3, not the authors' one layer of 16 at 3e-5.

Both fit the same random-action pendulum transitions (50k to train on, 10k held out,
batch 256, Adam); printed: held-out NLL and the one-step error of the mean as a % of each
state variable's spread, after 3k, 20k and 200k steps (one WM step per env step in
training, so 200k is the whole pendulum run).
Run from the repo root: python -m experiments.wm_defaults (about 2 minutes on 2 CPU cores).
"""

import time

import jax
import numpy as np
import optax

import envs
import sacla_jax
from envs.wrappers import AutoReset
from sacla_jax.core.networks import WorldModel
from sacla_jax.core.world_model import gaussian_nll

CANDIDATES = (("authors: 1x16 ReLU, lr 3e-5", (16,), 3e-5), ("ours: 64-64 ReLU, lr 1e-3", (64, 64), 1e-3))
CHECKPOINTS = (3_000, 20_000, 200_000)
TRAIN, HELD_OUT = 50_000, 10_000


def collect(env, key, steps):
    """(obs, action, true next obs) of `steps` random-action transitions."""

    def body(carry, _):
        state, key = carry
        key, k = jax.random.split(key)
        action = jax.random.uniform(k, (1,), minval=-1, maxval=1)
        nxt = env.step(state, action)
        return (nxt, key), (state.obs, action, nxt.info["next_obs"])

    return jax.jit(lambda c: jax.lax.scan(body, c, None, steps))((env.reset(key), key))[1]


def fit(data, hidden, lr):
    """Yields (steps, held-out NLL, one-step error % of spread) at each of CHECKPOINTS."""
    obs, act, nxt = data
    wm, tx = WorldModel(hidden, obs.shape[1]), optax.adam(lr)
    held_out = np.arange(TRAIN, TRAIN + HELD_OUT)

    def loss(p, idx):
        mean, log_std = wm.apply(p, obs[idx], act[idx])
        return gaussian_nll(mean, log_std, nxt[idx])

    def step(carry, key):
        p, opt = carry
        idx = jax.random.randint(key, (256,), 0, TRAIN)
        updates, opt = tx.update(jax.grad(loss)(p, idx), opt)
        return (optax.apply_updates(p, updates), opt), None

    run = jax.jit(lambda c, keys: jax.lax.scan(step, c, keys)[0])
    params = wm.init(jax.random.PRNGKey(1), obs[:1], act[:1])
    carry, done = (params, tx.init(params)), 0
    for target in CHECKPOINTS:
        carry = run(carry, jax.random.split(jax.random.PRNGKey(done + 2), target - done))
        done = target
        mean, _ = wm.apply(carry[0], obs[held_out], act[held_out])
        err = np.abs(np.asarray(mean - nxt[held_out])).mean(0) / np.asarray(nxt[held_out]).std(0)
        yield target, float(loss(carry[0], held_out)), 100 * err


def main():
    sacla_jax.configure()
    data = collect(AutoReset(envs.make("pendulum")), jax.random.PRNGKey(0), TRAIN + HELD_OUT)
    print("one-step error in % of the spread of x, theta, x_dot, theta_dot")
    for name, hidden, lr in CANDIDATES:
        start = time.perf_counter()
        for steps, nll, err in fit(data, hidden, lr):
            print(f"{name}: {steps:>7,} steps: held-out NLL {nll:7.2f}, one-step error {np.round(err, 2)} %")
        print(f"  ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
