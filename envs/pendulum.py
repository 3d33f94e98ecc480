"""MJX port of Gymnasium's InvertedPendulum-v4.

Same XML (vendored unchanged from gymnasium 1.4.0), RK4 with dt 0.02 and frame_skip 2,
observation [x, theta, x_dot, theta_dot], reward 1 per step, terminated when
|theta| > 0.2 or the observation is not finite, truncated at 1000 steps, reset
qpos, qvel = 0 + U(-0.01, 0.01). Actions arrive in [-1, 1] and are scaled to the
actuator's ctrlrange [-3, 3] here (MuJoCo would clamp to it anyway).
"""

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src import support as mjx_support

from envs.newton import newton, spd_solve

XML_PATH = Path(__file__).parent / "assets" / "pendulum" / "inverted_pendulum.xml"


class InvertedPendulum(Env):
    """InvertedPendulum-v4 on MJX. Equilibrium g: theta = theta_dot = 0, cart kept as is."""

    max_episode_steps = 1000
    frame_skip = 2
    theta_limit = 0.2
    reset_noise = 0.01
    action_scale = 3.0
    # Observation columns that define the equilibrium (theta, theta_dot); the cart position
    # and velocity are not part of the task, so g keeps them from the state itself.
    equilibrium_columns = (1, 3)

    def __init__(self, solver_iterations: int = 2, ls_iterations: int = 4, solver: str = "unrolled"):
        if solver not in ("unrolled", "mjx"):
            raise ValueError(f"solver must be 'unrolled' or 'mjx', got {solver!r}")
        self.mj_model = mujoco.MjModel.from_xml_path(str(XML_PATH))
        # The only constraints are the two joint limits: Newton is exact in one step without
        # an active limit and, measured against Gymnasium over the parity sequences, gives
        # the same states with 2 iterations and 4 line-search steps as with the defaults
        # (100 / 50) when a limit is active (1 iteration does not).
        self.mj_model.opt.iterations = solver_iterations
        self.mj_model.opt.ls_iterations = ls_iterations
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data0 = mjx.make_data(self.mjx_model)
        # "unrolled" (default): MJX's stages with our loop-free solver and RK4 (see
        # `envs.newton`); "mjx": mjx.step itself, kept as the reference the tests compare to.
        self._physics_step = self._unrolled_step if solver == "unrolled" else partial(mjx.step, self.mjx_model)

    @property
    def observation_size(self) -> int:
        return 4

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return float(self.mj_model.opt.timestep) * self.frame_skip

    def _state_from(self, qpos, qvel, rng, steps=0) -> State:
        data = self._data0.replace(qpos=qpos, qvel=qvel)
        obs = self._obs(data)
        zero = jnp.zeros((), jnp.float32)
        info = {
            "terminated": zero,
            "truncated": zero,
            "steps": jnp.asarray(steps, jnp.int32),
            "rng": rng,
        }
        return State(pipeline_state=data, obs=obs, reward=zero, done=zero, metrics={}, info=info)

    def reset(self, rng: jax.Array) -> State:
        rng, key_pos, key_vel = jax.random.split(rng, 3)
        n, m = self.reset_noise, self.mj_model
        qpos = self._data0.qpos + jax.random.uniform(key_pos, (m.nq,), minval=-n, maxval=n)
        qvel = self._data0.qvel + jax.random.uniform(key_vel, (m.nv,), minval=-n, maxval=n)
        return self._state_from(qpos, qvel, rng)

    def reset_to(self, obs: jax.Array, rng: jax.Array | None = None) -> State:
        """Start from a given observation [x, theta, x_dot, theta_dot]."""
        obs = jnp.asarray(obs, jnp.float32)
        rng = jax.random.PRNGKey(0) if rng is None else rng
        return self._state_from(obs[:2], obs[2:], rng)

    def step(self, state: State, action: jax.Array) -> State:
        ctrl = jnp.clip(action, -1.0, 1.0) * self.action_scale
        data = state.pipeline_state.replace(ctrl=ctrl)
        for _ in range(self.frame_skip):  # unrolled: a loop here would be a GPU sync per substep
            data = self._physics_step(data)
        obs = self._obs(data)
        steps = state.info["steps"] + 1
        terminated = jnp.logical_or(~jnp.all(jnp.isfinite(obs)), jnp.abs(obs[1]) > self.theta_limit)
        # Gymnasium's TimeLimit sets truncated independently of terminated.
        truncated = steps >= self.max_episode_steps
        info = {
            **state.info,
            "terminated": terminated.astype(jnp.float32),
            "truncated": truncated.astype(jnp.float32),
            "steps": steps,
        }
        done = jnp.logical_or(terminated, truncated).astype(jnp.float32)
        return state.replace(
            pipeline_state=data, obs=obs, reward=jnp.ones((), jnp.float32), done=done, info=info
        )

    def _forward(self, d):
        """mjx.forward for this model, with `envs.newton.newton` as the constraint solver."""
        m, opt = self.mjx_model, self.mj_model.opt
        d = mjx_forward.fwd_position(m, d)
        d = mjx_forward.fwd_velocity(m, d)
        d = mjx_forward.fwd_actuation(m, d)
        # MJX's fwd_acceleration, with spd_solve for M's LAPACK Cholesky (see envs/newton.py:
        # two of those at once deadlock the CPU thread pool). Nothing reads the factor that
        # fwd_position still computes, so XLA drops it: the step has no LAPACK call left.
        qfrc_smooth = (d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
                       + mjx_support.xfrc_accumulate(m, d))
        d = d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=spd_solve(d._impl.M, qfrc_smooth))
        impl = d._impl
        qacc, qfrc_constraint = newton(impl.M, d.qfrc_smooth, d.qacc_smooth, impl.efc_J, impl.efc_D,
                                       impl.efc_aref, impl.ne, d.qacc_warmstart, opt.iterations,
                                       opt.ls_iterations)
        return d.replace(qacc=qacc, qfrc_constraint=qfrc_constraint)

    def _unrolled_step(self, d):
        """mjx.step with the RK4 integrator (MJX's `rungekutta4`, stage by stage), loop-free.

        Only slide and hinge joints, so positions integrate as qpos + h qvel."""
        h = self.mj_model.opt.timestep
        a, b = np.diag(mjx_forward._RK4_A), mjx_forward._RK4_B
        stage_time = np.tril(mjx_forward._RK4_A).sum(axis=0) * h
        d = d0 = self._forward(d)
        qvel, qacc, act_dot = (b[0] * x for x in (d0.qvel, d0.qacc, d0.act_dot))
        kqvel = d0.qvel
        for i in range(3):
            d = d.replace(qpos=d0.qpos + h * a[i] * kqvel, qvel=d0.qvel + h * a[i] * d.qacc,
                          act=d0.act + h * a[i] * d.act_dot, time=d0.time + stage_time[i])
            kqvel = d.qvel
            d = self._forward(d)
            qvel, qacc, act_dot = qvel + b[i + 1] * kqvel, qacc + b[i + 1] * d.qacc, act_dot + b[i + 1] * d.act_dot
        d = d.replace(qpos=d0.qpos, qvel=d0.qvel, act=d0.act, time=d0.time)
        # This env never reads MJX's factor of M (spd_solve replaces it); left in the state,
        # it would keep one LAPACK Cholesky per step alive (see envs/newton.py).
        d = d.tree_replace({"_impl.qLD": jnp.zeros_like(d._impl.qLD)})
        return mjx_forward._advance(self.mjx_model, d, act_dot, qacc, qvel)

    @staticmethod
    def _obs(data) -> jax.Array:
        return jnp.concatenate([data.qpos, data.qvel]).astype(jnp.float32)

    def equilibrium(self, obs: jax.Array) -> jax.Array:
        """The goal state g for `obs`: theta = theta_dot = 0, cart position/velocity kept."""
        return jnp.asarray(obs).at[..., jnp.array(self.equilibrium_columns)].set(0.0)

    def grid_observations(self, half_width: float = 2.0, points_per_axis: int = 71) -> jax.Array:
        """Regular (theta, theta_dot) grid, cart at rest at 0: the paper's ROA test points."""
        axis = jnp.linspace(-half_width, half_width, points_per_axis)
        theta, theta_dot = jnp.meshgrid(axis, axis, indexing="ij")
        zeros = jnp.zeros_like(theta)
        grid = jnp.stack([zeros, theta, zeros, theta_dot], axis=-1)
        return grid.reshape(-1, 4).astype(jnp.float32)
