"""MJX port of Gymnasium-Robotics' FetchReach (v4 installed; same dynamics as the paper's v2).

What the original does (gymnasium_robotics/envs/fetch/{fetch_env,reach}.py, robot_env.py,
utils/mujoco_utils.py), and what this port reproduces:

* Model: `envs/assets/fetch/reach.xml` (vendored unchanged with robot.xml, shared.xml, the
  meshes and LICENSE.md). timestep 0.002, Euler, 20 substeps per env step (dt = 0.04).
* Setup (`_env_setup`): set the base slides, zero the weld's anchors (`reset_mocap_welds`),
  put the mocap at grip + [-0.498, 0.005, -0.431 + 0.2] with quat [1, 0, 1, 0], run 10 x 20
  `mj_step`. The state after setup is deterministic, so we compute it once at construction
  with C MuJoCo on the *unmodified* model and store it; `reset` then only samples the goal.
* Step: clip the action to [-1, 1]; the mocap is moved to the gripper body's current pose
  plus `0.05 * a[:3]` and `[1, 0, 1, 0]` added to its quaternion (MuJoCo normalises it); the
  gripper is blocked (the model has no actuators, so a[3] has no effect); 20 substeps; then
  the finger qpos are set to 0 and the kinematics recomputed (`_step_callback`).
* Observation: [grip_pos, gripper_state (finger qpos), grip_velp * dt, finger qvel * dt];
  the agent's 16-d vector is [achieved_goal, desired_goal, observation].
* Goal: initial grip site position (as recorded by the original after setup, i.e. from the
  last substep's forward pass) + U(-0.15, 0.15)^3. Sparse reward -(d > 0.05); dense -d.
  Never terminates; truncated at 50 steps.

Changes to the model for MJX, all made in Python below (`mjx_model`), each with its reason.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx
from mujoco.mjx._src import support as mjx_support

ASSET_DIR = os.path.join(os.path.dirname(__file__), "assets", "fetch")
XML_PATH = os.path.join(ASSET_DIR, "reach.xml")

N_SUBSTEPS = 20
MAX_EPISODE_STEPS = 50
ACTION_SCALE = 0.05
TARGET_RANGE = 0.15
DISTANCE_THRESHOLD = 0.05
GRIPPER_EXTRA_HEIGHT = 0.2
INITIAL_QPOS = {"robot0:slide0": 0.4049, "robot0:slide1": 0.48, "robot0:slide2": 0.0}
MOCAP_QUAT = np.array([1.0, 0.0, 1.0, 0.0])
FINGER_JOINTS = ("robot0:r_gripper_finger_joint", "robot0:l_gripper_finger_joint")
FINGER_GEOMS = ("robot0:r_gripper_finger_link", "robot0:l_gripper_finger_link")
TABLE_TOP_Z = 0.4  # table0 body at z 0.2, box half-height 0.2


def load_spec() -> mujoco.MjSpec:
    """The original reach.xml. Only the asset paths are redirected (the XML says
    meshdir="../stls/fetch", texturedir="../textures"; we keep them beside the XML)."""
    spec = mujoco.MjSpec.from_file(XML_PATH)
    for mesh in spec.meshes:
        mesh.file = os.path.join(ASSET_DIR, "stls", os.path.basename(mesh.file))
    for tex in spec.textures:
        if tex.file:
            tex.file = os.path.join(ASSET_DIR, "textures", os.path.basename(tex.file))
    return spec


def original_model() -> mujoco.MjModel:
    """The unmodified model, as Gymnasium-Robotics compiles it."""
    return load_spec().compile()


def _reset_mocap_welds(m: mujoco.MjModel) -> None:
    # mujoco_utils.reset_mocap_welds: weld anchors and relpose reset, as the original does.
    for i in range(m.neq):
        if m.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            m.eq_data[i, :7] = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


def env_setup(m: mujoco.MjModel) -> dict:
    """The original's `_env_setup` with C MuJoCo, on model `m` (mutates its eq_data)."""
    d = mujoco.MjData(m)
    for name, value in INITIAL_QPOS.items():
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = value
    _reset_mocap_welds(m)
    mujoco.mj_forward(m, d)
    grip = d.site("robot0:grip").xpos.copy()
    d.mocap_pos[0] = np.array([-0.498, 0.005, -0.431 + GRIPPER_EXTRA_HEIGHT]) + grip
    d.mocap_quat[0] = MOCAP_QUAT
    for _ in range(10):
        mujoco.mj_step(m, d, nstep=N_SUBSTEPS)
    return {
        "initial_gripper_xpos": d.site("robot0:grip").xpos.copy(),
        "qpos": d.qpos.copy(),
        "qvel": d.qvel.copy(),
        "time": float(d.time),
    }


def mjx_model(contacts: str = "table_plane", iterations: int = 4,
              ls_iterations: int = 8) -> mujoco.MjModel:
    """The original model, changed so that MJX loads it and runs it fast."""
    spec = load_spec()
    if contacts == "table_plane":
        table = spec.body("table0")
        # The table top as a plane (normal +z at z = 0.4) for the finger boxes to collide
        # with: plane-box is MJX's cheapest contact for a box; the reachable workspace
        # (goal +-0.15 around x 1.34, y 0.75) lies well inside the table's 0.5 x 0.7 top,
        # so the box's edges and sides are never reached.
        top = table.add_geom()
        top.name = "table0:top"
        top.type = mujoco.mjtGeom.mjGEOM_PLANE
        top.size = [0.25, 0.35, 0.01]
        top.pos = [0.0, 0.0, 0.2]
        top.rgba = [0, 0, 0, 0]
        top.condim = 3  # as the table box (the MJCF default)
    m = spec.compile()
    _reset_mocap_welds(m)
    # Contacts. The original collides every mesh. MJX cannot load plane-mesh pairs with a
    # margin, and mesh-mesh (convex) collisions are very slow in MJX. In reach, only the
    # fingers can touch anything that matters (the table top, for goals below z ~0.42);
    # the base rests on the floor but its slides have damping 1e11, so it never moves.
    # So: every geom off except the finger boxes and the table top.
    m.geom_contype[:] = 0
    m.geom_conaffinity[:] = 0
    keep = list(FINGER_GEOMS)
    keep.append("table0:top" if contacts == "table_plane" else None)
    for name in keep:
        if name is None:
            continue
        gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        if gid < 0:
            continue
        m.geom_contype[gid] = 1
        m.geom_conaffinity[gid] = 1
    if contacts == "table_box":
        tid = int(np.nonzero(m.geom_bodyid == m.body("table0").id)[0][0])
        m.geom_contype[tid] = 1
        m.geom_conaffinity[tid] = 1
    # Solver: the original uses Newton with 100 iterations and tolerance 1e-8 (MuJoCo
    # defaults). Newton converges in one or two iterations on this problem (a soft weld
    # plus a few contacts), so a small fixed budget keeps the result and bounds the cost.
    m.opt.iterations = iterations
    m.opt.ls_iterations = ls_iterations
    return m


class FetchReach(Env):
    """FetchReach as a brax Env on MJX. obs = [achieved_goal, desired_goal, observation]."""

    max_episode_steps = MAX_EPISODE_STEPS

    def __init__(self, reward_type: str = "sparse", contacts: str = "table_plane",
                 iterations: int = 4, ls_iterations: int = 8, **kwargs):
        if reward_type not in ("sparse", "dense"):
            raise ValueError(f"reward_type must be 'sparse' or 'dense', got {reward_type!r}")
        self.reward_type = reward_type
        m0 = original_model()
        setup = env_setup(m0)  # on the unmodified model: Gymnasium's exact initial state
        self.initial_gripper_xpos = setup["initial_gripper_xpos"]
        m = mjx_model(contacts=contacts, iterations=iterations, ls_iterations=ls_iterations)
        self.mj_model = m
        self.dt = m.opt.timestep * N_SUBSTEPS
        self._m = mjx.put_model(m)
        self._grip_site = m.site("robot0:grip").id
        self._gripper_body = m.body("robot0:gripper_link").id
        self._finger_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in FINGER_JOINTS])
        self._finger_vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in FINGER_JOINTS])
        d = mujoco.MjData(m)
        d.qpos[:] = setup["qpos"]
        d.qvel[:] = setup["qvel"]
        d.time = setup["time"]
        mujoco.mj_forward(m, d)
        self._d0 = mjx.put_data(m, d)
        self.initial_qpos = setup["qpos"]
        self.initial_qvel = setup["qvel"]
        self._obs0 = self._observation(self._d0)  # (10,) at reset

    # -- sizes -------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return 16

    @property
    def action_size(self) -> int:
        return 4

    @property
    def backend(self) -> str:
        return "mjx"

    # -- internals ---------------------------------------------------------------------
    def _observation(self, d) -> jnp.ndarray:
        """The original's observation (10,) from a Data whose kinematics are current."""
        m = self._m
        grip_pos = d.site_xpos[self._grip_site]
        jacp, _ = mjx_support.jac(m, d, grip_pos, self._gripper_body)
        grip_velp = (jacp.T @ d.qvel) * self.dt
        gripper_state = d.qpos[self._finger_qadr]
        gripper_vel = d.qvel[self._finger_vadr] * self.dt
        return jnp.concatenate([grip_pos, gripper_state, grip_velp, gripper_vel])

    def _reward(self, achieved, goal):
        dist = jnp.linalg.norm(achieved - goal, axis=-1)
        if self.reward_type == "sparse":
            return -(dist > DISTANCE_THRESHOLD).astype(jnp.float32)
        return -dist.astype(jnp.float32)

    def _state(self, d, goal, rng, obs10=None) -> State:
        obs10 = self._observation(d) if obs10 is None else obs10
        obs = jnp.concatenate([obs10[:3], goal, obs10]).astype(jnp.float32)
        zero = jnp.zeros((), jnp.float32)
        info = {"terminated": zero, "truncated": zero, "steps": jnp.zeros((), jnp.int32),
                "goal": goal, "rng": rng}
        return State(pipeline_state=d, obs=obs, reward=zero, done=zero, metrics={}, info=info)

    # -- brax Env API ------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        rng, key = jax.random.split(rng)
        goal = jnp.asarray(self.initial_gripper_xpos) + jax.random.uniform(
            key, (3,), minval=-TARGET_RANGE, maxval=TARGET_RANGE)
        return self._state(self._d0, goal, rng, self._obs0)

    def step(self, state: State, action: jax.Array) -> State:
        m = self._m
        d = state.pipeline_state
        a = jnp.clip(action, -1.0, 1.0)
        # mocap_set_action: mocap = gripper body pose (from the last forward) + delta.
        mocap_pos = d.xpos[self._gripper_body] + ACTION_SCALE * a[:3]
        mocap_quat = d.xquat[self._gripper_body] + jnp.asarray(MOCAP_QUAT)
        d = d.replace(mocap_pos=mocap_pos[None].astype(d.mocap_pos.dtype),
                      mocap_quat=mocap_quat[None].astype(d.mocap_quat.dtype))
        d = jax.lax.fori_loop(0, N_SUBSTEPS, lambda _, x: mjx.step(m, x), d)
        # _step_callback: block the gripper (finger qpos -> 0), then forward kinematics.
        d = d.replace(qpos=d.qpos.at[self._finger_qadr].set(0.0))
        d = mjx.kinematics(m, d)
        d = mjx.com_pos(m, d)
        goal = state.info["goal"]
        obs10 = self._observation(d)
        obs = jnp.concatenate([obs10[:3], goal, obs10]).astype(jnp.float32)
        steps = state.info["steps"] + 1
        truncated = (steps >= MAX_EPISODE_STEPS).astype(jnp.float32)
        terminated = jnp.zeros((), jnp.float32)
        info = dict(state.info, steps=steps, truncated=truncated, terminated=terminated)
        return state.replace(pipeline_state=d, obs=obs, reward=self._reward(obs10[:3], goal),
                             done=jnp.maximum(terminated, truncated), info=info)
