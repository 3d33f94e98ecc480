"""Training wrapper: auto-reset that keeps the true final observation and episode stats."""

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper


def _select(done, when_done, otherwise):
    return jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), when_done, otherwise)


class AutoReset(Wrapper):
    """Resets an environment when an episode ends, for replay-buffer training.

    After `step`, `state.obs` is the first observation of the next episode when the episode
    ended, and `state.info["next_obs"]` is always the true next observation of this
    transition (what the buffer must store). `info["terminated"]` and `info["truncated"]`
    stay those of the transition, so the learner bootstraps through truncation only.
    `info["episode_return"]` / `info["episode_length"]` accumulate; `info["last_return"]`
    and `info["last_length"]` hold those of the most recently finished episode.
    """

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        return self._with_stats(state, state.obs, 0.0, 0, 0.0, 0)

    @staticmethod
    def _with_stats(state, next_obs, ep_return, ep_length, last_return, last_length):
        info = {
            **state.info,
            "next_obs": next_obs,
            "episode_return": jnp.asarray(ep_return, jnp.float32),
            "episode_length": jnp.asarray(ep_length, jnp.int32),
            "last_return": jnp.asarray(last_return, jnp.float32),
            "last_length": jnp.asarray(last_length, jnp.int32),
        }
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        inner = state.replace(info={k: v for k, v in state.info.items() if k not in _STATS})
        stepped = self.env.step(inner, action)
        done = stepped.done > 0
        ep_return = state.info["episode_return"] + stepped.reward
        ep_length = state.info["episode_length"] + 1

        rng, reset_rng = jax.random.split(stepped.info["rng"])
        fresh = self.env.reset(reset_rng)
        fresh = fresh.replace(info={**fresh.info, "rng": rng})
        stepped = stepped.replace(info={**stepped.info, "rng": rng})
        carried = _select(done, fresh, stepped)
        # Reward, done and the transition's flags describe the step just taken.
        carried = carried.replace(
            reward=stepped.reward,
            done=stepped.done,
            info={
                **carried.info,
                "terminated": stepped.info["terminated"],
                "truncated": stepped.info["truncated"],
            },
        )
        return self._with_stats(
            carried,
            stepped.obs,
            jnp.where(done, 0.0, ep_return),
            jnp.where(done, 0, ep_length),
            jnp.where(done, ep_return, state.info["last_return"]),
            jnp.where(done, ep_length, state.info["last_length"]),
        )


_STATS = ("next_obs", "episode_return", "episode_length", "last_return", "last_length")
