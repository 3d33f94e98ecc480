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
from envs.roa_points import PointSet

XML_PATH = Path(__file__).parent / "assets" / "pendulum" / "inverted_pendulum.xml"


def _drop_factor(d):
    """d without MJX's factor of M: this env never reads it (spd_solve replaces it), and
    left in a state or a loop's carry it would keep one LAPACK Cholesky per forward alive
    (see envs/newton.py)."""
    return d.tree_replace({"_impl.qLD": jnp.zeros_like(d._impl.qLD)})


class InvertedPendulum(Env):
    """InvertedPendulum-v4 on MJX. Equilibrium g: theta = theta_dot = 0, cart kept as is."""

    name = "pendulum"
    max_episode_steps = 1000
    frame_skip = 2
    theta_limit = 0.2
    reset_noise = 0.01
    action_scale = 3.0
    # Observation columns that define the equilibrium (theta, theta_dot); the cart position
    # and velocity are not part of the task, so g keeps them from the state itself.
    equilibrium_columns = (1, 3)
    # The paper's ROA test points: a 71 x 71 grid over (theta, theta_dot) in [-2, 2]^2, cart
    # at rest at 0; figures draw them as a phase plot.
    roa_box = 2.0
    roa_points_per_axis = 71
    roa_figure = "phase"
    # The stability evaluation's rollouts (sacla_jax/eval/basin.py): a start converges when,
    # over the last `basin_window` of `basin_horizon` steps, |theta| <= theta_tolerance and
    # |theta_dot| <= theta_dot_tolerance; |x| >= rail_limit counts as leaning on the rail stop.
    theta_tolerance = 0.01  # rad
    theta_dot_tolerance = 0.05  # rad/s
    rail_limit = 0.95  # m, of the slider's +-1 m range
    basin_horizon = max_episode_steps  # steps rolled out per start: the episode length
    basin_window = 100  # last steps that must all lie in the tolerance box
    basin_point_set = "main"  # the roa_point_sets entry the rollouts start from
    # The cert methods' domain (sacla_jax/core/certificate_loss.py): states on the rail with
    # cart speeds up to cert_speed, theta within the hinge's range, |theta_dot| <= cert_spin.
    cert_speed = 2.0  # m/s
    cert_spin = 2.0  # rad/s, as the paper's test grid
    # The stability certificate's domain D (sacla_jax/eval/certificate.py), one (lo, hi) per
    # observation axis: theta and theta_dot over the ROA test box; the cart within 0.9 m of
    # the rail's centre (a cart that reaches the stop within a step is kicked back and kicks
    # the pole, which caps any level there); x_dot replaced by the rollouts' largest |x_dot|.
    certificate_box = ((-0.9, 0.9), (-2.0, 2.0), (-2.0, 2.0), (-2.0, 2.0))
    certificate_rollout_axes = (2,)
    basin_tolerance = ((1, theta_tolerance), (3, theta_dot_tolerance))
    reset_to_is_exact = True  # reset_to(obs) starts at obs itself, so the env can step from any state

    def __init__(self, solver_iterations: int = 2, ls_iterations: int = 4, solver: str = "unrolled",
                 loops: bool | None = None):
        if solver not in ("unrolled", "mjx"):
            raise ValueError(f"solver must be 'unrolled' or 'mjx', got {solver!r}")
        if loops not in (None, True, False):
            raise ValueError(f"loops must be None, True or False, got {loops!r}")
        # The 2 substeps x 4 RK4 stages as XLA loops (True: 2 forward passes in the program)
        # or straight-line (False: 8, the whole state bit for bit as before loops existed).
        # None: loops on the CPU, where XLA's compile time grows with the copies (the
        # vmapped step: 20.2 s against 7.9 s on a 2-core CPU), straight-line elsewhere, as
        # a GPU's loop iteration waits on the host for its trip test.
        self.loops = loops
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
        if self._use_loops():
            data = jax.lax.fori_loop(0, self.frame_skip, lambda _, d: self._physics_step(d), data)
        else:
            for _ in range(self.frame_skip):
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
        """mjx.step with the RK4 integrator (MJX's `rungekutta4`, stage by stage), with no
        while loop but, with `loops`, the one over the last 3 stages.

        Only slide and hinge joints, so positions integrate as qpos + h qvel."""
        h = self.mj_model.opt.timestep
        a, b = np.diag(mjx_forward._RK4_A), mjx_forward._RK4_B
        stage_time = np.tril(mjx_forward._RK4_A).sum(axis=0) * h
        d = d0 = self._forward(d)
        qvel, qacc, act_dot = (b[0] * x for x in (d0.qvel, d0.qacc, d0.act_dot))

        def stage(ha, t, bi, carry):
            """One of RK4's last 3 stages, i: coefficients h a[i], stage_time[i], b[i+1]."""
            d, qvel, qacc, act_dot = carry
            d = d.replace(qpos=d0.qpos + ha * d.qvel, qvel=d0.qvel + ha * d.qacc,
                          act=d0.act + ha * d.act_dot, time=d0.time + t)
            kqvel = d.qvel
            d = _drop_factor(self._forward(d))
            return d, qvel + bi * kqvel, qacc + bi * d.qacc, act_dot + bi * d.act_dot

        # (A loop carries d: with the factor left in, the loop would keep it alive.)
        carry = (_drop_factor(d), qvel, qacc, act_dot)
        if self._use_loops():
            # The float32 coefficients the straight-line form gets (jax rounds its numpy
            # float64 scalars to float32 with x64 off).
            ha, t, bi = (jnp.asarray(c, jnp.float32) for c in (h * a, stage_time, b[1:]))
            carry = jax.lax.fori_loop(0, 3, lambda i, c: stage(ha[i], t[i], bi[i], c), carry)
        else:
            for i in range(3):
                carry = stage(h * a[i], stage_time[i], b[i + 1], carry)
        d, qvel, qacc, act_dot = carry
        d = d.replace(qpos=d0.qpos, qvel=d0.qvel, act=d0.act, time=d0.time)
        return mjx_forward._advance(self.mjx_model, d, act_dot, qacc, qvel)

    def _use_loops(self) -> bool:
        return jax.default_backend() == "cpu" if self.loops is None else self.loops

    @staticmethod
    def _obs(data) -> jax.Array:
        return jnp.concatenate([data.qpos, data.qvel]).astype(jnp.float32)

    def equilibrium(self, obs: jax.Array) -> jax.Array:
        """The goal state g for `obs`: theta = theta_dot = 0, cart position/velocity kept."""
        return jnp.asarray(obs).at[..., jnp.array(self.equilibrium_columns)].set(0.0)

    def stability_error(self, obs: jax.Array) -> jax.Array:
        """max(|theta| / theta_tolerance, |theta_dot| / theta_dot_tolerance): <= 1 inside the
        tolerance box around g (NaN for a non-finite obs)."""
        obs = jnp.asarray(obs)
        return jnp.maximum(jnp.abs(obs[..., 1]) / self.theta_tolerance,
                           jnp.abs(obs[..., 3]) / self.theta_dot_tolerance)

    def task_violation(self, obs: jax.Array) -> jax.Array:
        """|theta| > theta_limit: where an episode terminates (the task fails)."""
        return jnp.abs(jnp.asarray(obs)[..., 1]) > self.theta_limit

    def at_limit(self, obs: jax.Array) -> jax.Array:
        """|x| >= rail_limit: the cart at (or against) the end of its rail."""
        return jnp.abs(jnp.asarray(obs)[..., 0]) >= self.rail_limit

    def certificate_domain(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the observation [x, theta, x_dot, theta_dot] over the cert domain."""
        rail = float(self.mj_model.jnt_range[self.mj_model.joint("slider").id, 1])
        hinge = float(self.mj_model.jnt_range[self.mj_model.joint("hinge").id, 1])
        hi = np.array([rail, hinge, self.cert_speed, self.cert_spin], np.float32)
        return -hi, hi

    def sample_certificate_states(self, key: jax.Array, n: int) -> jax.Array:
        """(n, 4) states drawn uniformly from the cert domain."""
        lo, hi = self.certificate_domain()
        return jax.random.uniform(key, (n, 4), minval=lo, maxval=hi)

    def point_subsets(self, points) -> dict:
        """{"all", "feasible", "train_band"}: (n,) numpy bool masks of test points (n, 4);
        feasible: |theta| within the hinge's joint range (+-pi/2); train_band: |theta| <=
        theta_limit, where training episodes live (they terminate beyond it)."""
        theta = np.abs(np.asarray(points)[:, 1])
        hinge_range = float(self.mj_model.jnt_range[self.mj_model.joint("hinge").id, 1])
        return {"all": np.ones(theta.shape, bool), "feasible": theta <= hinge_range,
                "train_band": theta <= self.theta_limit}

    def roa_point_sets(self, box: float | None = None, points_per_axis: int | None = None) -> dict:
        """{"main": PointSet} of the (theta, theta_dot) grid (default the paper's)."""
        box = self.roa_box if box is None else box
        n = self.roa_points_per_axis if points_per_axis is None else points_per_axis
        return {"main": PointSet("main", float(box), n, self.grid_observations(box, n))}

    def figure_point_sets(self, box: float | None = None) -> dict:
        return {}

    def grid_observations(self, half_width: float = 2.0, points_per_axis: int = 71) -> jax.Array:
        """Regular (theta, theta_dot) grid, cart at rest at 0: the paper's ROA test points."""
        axis = jnp.linspace(-half_width, half_width, points_per_axis)
        theta, theta_dot = jnp.meshgrid(axis, axis, indexing="ij")
        zeros = jnp.zeros_like(theta)
        grid = jnp.stack([zeros, theta, zeros, theta_dot], axis=-1)
        return grid.reshape(-1, 4).astype(jnp.float32)
