"""Shared fixtures. Compiled functions are module- or session-scoped: XLA on this CPU is slow."""

import jax
import pytest

import envs  # noqa: F401  (sets XLA_FLAGS before jax is imported)


@pytest.fixture(scope="session")
def pendulum():
    return envs.make("pendulum")


@pytest.fixture(scope="session")
def pendulum_rollout(pendulum):
    """jit(rollout)(state, actions[T,1]) -> (obs[T,4], terminated[T], truncated[T])."""

    def rollout(state, actions):
        def body(s, a):
            s = pendulum.step(s, a)
            return s, (s.obs, s.info["terminated"], s.info["truncated"])

        return jax.lax.scan(body, state, actions)[1]

    return jax.jit(rollout)
