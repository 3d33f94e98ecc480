"""Speed of the MJX FetchReach port: env steps per second and compile time per batch size.

`bench_fetch()` returns rows {env, batch, steps_per_s, compile_s}; steps_per_s counts
env steps (each 20 physics substeps) summed over the batch. With `c_loop=True` it adds a
row for Gymnasium-Robotics' own C MuJoCo loop (one env, batch 1) for comparison.
"""


from __future__ import annotations

import time

import jax

import envs  # noqa: F401  (sets XLA_FLAGS before the XLA backend starts)
from envs.fetch_reach import FetchReach, patch_gymnasium_robotics


def _rollout_fn(env, batch: int, steps: int):
    """Jitted: reset `batch` envs and take `steps` random steps (as a training loop would)."""

    def run(key):
        keys = jax.random.split(key, batch)
        state = jax.vmap(env.reset)(keys)

        def body(carry, k):
            s = carry
            a = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(s, a), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state.obs

    return jax.jit(run)


def bench_fetch(batch_sizes=(1, 16, 64, 256), steps: int = 50, env=None,
                c_loop: bool = False) -> list[dict]:
    env = FetchReach() if env is None else env
    rows = []
    for batch in batch_sizes:
        fn = _rollout_fn(env, batch, steps)
        key = jax.random.PRNGKey(0)
        t0 = time.perf_counter()
        fn = fn.lower(key).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(fn(key))  # warm-up
        t0 = time.perf_counter()
        jax.block_until_ready(fn(jax.random.PRNGKey(1)))
        dt = time.perf_counter() - t0
        rows.append({"env": "fetch_reach", "batch": batch,
                     "steps_per_s": batch * steps / dt, "compile_s": compile_s})
    if c_loop:
        rows.append(bench_gymnasium(steps=max(steps, 200)))
    return rows


def bench_gymnasium(steps: int = 500) -> dict:
    """Gymnasium-Robotics FetchReach-v4 (C MuJoCo), one env, random actions."""
    import gymnasium as gym
    import gymnasium_robotics
    import numpy as np

    patch_gymnasium_robotics()
    gym.register_envs(gymnasium_robotics)
    genv = gym.make("FetchReach-v4").unwrapped
    genv.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, 4))
    t0 = time.perf_counter()
    for i, a in enumerate(actions):
        if i % 50 == 0:
            genv.reset()
        genv.step(a)
    dt = time.perf_counter() - t0
    return {"env": "fetch_reach (gymnasium C)", "batch": 1, "steps_per_s": steps / dt,
            "compile_s": 0.0}


if __name__ == "__main__":
    for row in bench_fetch(c_loop=True):
        print(f"{row['env']:28s} batch {row['batch']:4d}  {row['steps_per_s']:10.0f} steps/s"
              f"  compile {row['compile_s']:6.1f} s")
