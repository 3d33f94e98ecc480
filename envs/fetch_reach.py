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
The substep (`make_step`) is MJX's pipeline with three replacements: the finger-table
contacts (`_TableContacts`: finger boxes against the finite table box, instead of MJX's
convex collision against an infinite plane), the weld's J-dot term (`_WeldJdot`), and a
dense unrolled Newton solver (`envs.newton.newton`) with the Euler step, instead of MJX's solver.
The loops carry only (qpos, qvel, warm start), and so does `State.pipeline_state`.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx
from mujoco.mjx._src import math as mjx_math

from envs.newton import newton, spd_solve
from envs.roa_points import PointSet

ASSET_DIR = os.path.join(os.path.dirname(__file__), "assets", "fetch")
XML_PATH = os.path.join(ASSET_DIR, "reach.xml")

N_SUBSTEPS = 20
GPU_UNROLL = 5  # substeps per loop iteration on a GPU: 1.08x at 20 runs on an H100 (docs/performance.md)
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


def patch_gymnasium_robotics() -> None:
    """Let gymnasium-robotics 1.4.2 run under mujoco >= 3.17 (for the parity tests and the
    C-loop benchmark only). Its mujoco_utils compare `model.jnt_type[i]` (an np.int32) with
    `mujoco.mjtJoint` members (`x in (enum, enum)` / `==`), which no longer compare equal
    to ints, so `set_joint_qpos` & co. assert. We give that module a `mujoco` whose
    `mjtJoint` members are plain ints; everything else is the real mujoco module."""
    import types

    from gymnasium_robotics.utils import mujoco_utils

    if getattr(mujoco_utils.mujoco, "_sacla_patched", False):
        return

    class _Mujoco:
        _sacla_patched = True
        mjtJoint = types.SimpleNamespace(**{
            k: int(getattr(mujoco.mjtJoint, k))
            for k in ("mjJNT_FREE", "mjJNT_BALL", "mjJNT_SLIDE", "mjJNT_HINGE")})

        def __getattr__(self, name):
            return getattr(mujoco, name)

    mujoco_utils.mujoco = _Mujoco()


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


FROZEN_JOINTS = ("robot0:slide0", "robot0:slide1", "robot0:slide2",
                 "robot0:head_pan_joint", "robot0:head_tilt_joint")


def _freeze_static_joints(spec, qpos, freeze):
    """Remove the joints in `freeze`, with the base placed where the setup puts it; returns
    the original model (for its inverse inertias)."""
    # Joints that never move, removed: the base slides have damping 1e11 (they move
    # < 4e-8 m in an episode); the head pan/tilt joints only carry the head, which
    # touches nothing once mesh contacts are off, and which couples to the arm only
    # through the torso slide (damping 1e7). Removing them also removes the 1e11
    # damping that costs float32 MJX ~3 mm of grip_pos accuracy. The torso lift is
    # kept: it rises ~6 mm per episode (it starts below its joint limit).
    # The base is placed at its setup position; static bodies (the base, the head,
    # the camera frames) are then fused into their parents: same masses and
    # kinematics, a shallower tree for MJX.
    base = spec.body("robot0:base_link")
    orig = original_model()
    adr = [orig.jnt_qposadr[orig.joint(f"robot0:slide{i}").id] for i in range(3)]
    q = orig.qpos0 if qpos is None else qpos
    base.pos = np.asarray(base.pos) + np.asarray(q)[adr]
    for name in freeze:
        spec.delete(spec.joint(name))
    spec.compiler.fusestatic = True
    return orig


def _add_table_plane(table) -> None:
    # The table top as a plane (normal +z at z = 0.4) for the finger boxes to collide
    # with: plane-box is MJX's cheapest contact for a box; the reachable workspace
    # (goal +-0.15 around x 1.34, y 0.75) lies well inside the table's 0.5 x 0.7 top,
    # so the box's edges and sides are never reached. Matches the box to < 1e-6 in C.
    top = table.add_geom()
    top.name = "table0:top"
    top.type = mujoco.mjtGeom.mjGEOM_PLANE
    top.size = [0.25, 0.35, 0.01]
    top.pos = [0.0, 0.0, 0.2]
    top.rgba = [0, 0, 0, 0]
    top.condim = 3  # as the table box (the MJCF default)


def _set_contacts(m: mujoco.MjModel, contacts: str) -> None:
    # Contacts. The original collides every mesh. MJX cannot load plane-mesh pairs with a
    # margin, and mesh-mesh (convex) collisions are very slow in MJX. In reach, only the
    # fingers touch anything that matters: the table top, for goals below z ~0.42. (The
    # base rests on the floor, but its slides never move; the upper arm sometimes brushes
    # the head, which changes grip_pos by < 1e-3.) So: every geom off except the finger
    # boxes and the table top.
    m.geom_contype[:] = 0
    m.geom_conaffinity[:] = 0
    keep = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in FINGER_GEOMS]
    if contacts == "table_plane":
        keep.append(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table0:top"))
    elif contacts == "table_box":
        keep.append(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table0:box"))
    elif contacts != "none":
        raise ValueError(f"contacts must be 'table_plane', 'table_box' or 'none': {contacts!r}")
    if contacts != "none":
        m.geom_contype[keep] = 1
        m.geom_conaffinity[keep] = 1


def mjx_model(qpos: np.ndarray | None = None, contacts: str = "table_plane",
              iterations: int = 3, ls_iterations: int = 4,
              freeze=FROZEN_JOINTS) -> mujoco.MjModel:
    """The original model, changed (here, in Python) so that MJX loads it and runs it fast.

    `qpos`: the original model's qpos after setup (`env_setup`), used to place the bodies
    of the frozen joints where the original has them.
    """
    spec = load_spec()
    orig = _freeze_static_joints(spec, qpos, freeze) if freeze else None
    table = spec.body("table0")
    table.geoms[0].name = "table0:box"  # unnamed in the XML; named to find it after fusing
    if contacts == "table_plane":
        _add_table_plane(table)
    m = spec.compile()
    _reset_mocap_welds(m)
    if freeze:
        # The constraint softness uses the inverse inertias at qpos0 (body_invweight0,
        # dof_invweight0), which the compiler derives from the mass matrix; without the
        # base slides the whole robot can no longer yield, and the weld would get ~10%
        # stiffer (5e-3 m of grip_pos over a bang-bang episode). Keep the original's.
        _copy_invweight(orig, m)
    _set_contacts(m, contacts)
    # Solver: the original uses Newton with 100 iterations, 50 line-search iterations and
    # tolerance 1e-8 (MuJoCo defaults). Newton converges in two or three iterations here
    # (a soft weld, a joint limit, a few contacts): in C MuJoCo 3 iterations match 100
    # to < 1e-6 m of grip_pos over our test episodes, 2 do not (2.5e-2 m when pushing into
    # the table), 1 is far off (0.4 m). Under vmap MJX runs every lane to the iteration
    # cap, so the cap is the cost: 3 iterations. (These options are for mjx.step; the env
    # itself runs its own unrolled Newton solver, `envs.newton.newton`, with the same 3 iterations
    # and `ls_iterations` exact line-search steps: 3/1 and 3/3 give the same parity
    # errors, 2 iterations 1.2e-2 m pushing into the table, 1 lets it pass through.)
    m.opt.iterations = iterations
    m.opt.ls_iterations = ls_iterations
    return m


def _copy_invweight(src: mujoco.MjModel, dst: mujoco.MjModel) -> None:
    for b in range(dst.nbody):
        k = mujoco.mj_name2id(src, mujoco.mjtObj.mjOBJ_BODY,
                              mujoco.mj_id2name(dst, mujoco.mjtObj.mjOBJ_BODY, b))
        dst.body_invweight0[b] = src.body_invweight0[k]
    for j in range(dst.njnt):
        k = mujoco.mj_name2id(src, mujoco.mjtObj.mjOBJ_JOINT,
                              mujoco.mj_id2name(dst, mujoco.mjtObj.mjOBJ_JOINT, j))
        dst.dof_invweight0[dst.jnt_dofadr[j]] = src.dof_invweight0[src.jnt_dofadr[k]]


def map_state(m_from: mujoco.MjModel, m_to: mujoco.MjModel, qpos, qvel):
    """qpos/qvel of `m_from` expressed for `m_to`, joint by joint (by name); joints that
    `m_to` lacks are dropped, joints `m_from` lacks keep `m_to`'s qpos0 and zero velocity."""
    q, v = m_to.qpos0.copy(), np.zeros(m_to.nv)
    for j in range(m_to.njnt):
        name = mujoco.mj_id2name(m_to, mujoco.mjtObj.mjOBJ_JOINT, j)
        k = mujoco.mj_name2id(m_from, mujoco.mjtObj.mjOBJ_JOINT, name)
        if k >= 0:  # hinge / slide joints only
            q[m_to.jnt_qposadr[j]] = qpos[m_from.jnt_qposadr[k]]
            v[m_to.jnt_dofadr[j]] = qvel[m_from.jnt_dofadr[k]]
    return q, v


def _chain_mask(m: mujoco.MjModel, body_id: int) -> np.ndarray:
    """(nv,) bool: the dofs that move `body_id` (static version of mjx support.jac's mask)."""
    mask = np.zeros(m.nv, bool)
    b = body_id
    while b > 0:
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            mask[m.jnt_dofadr[j]] = True  # hinge / slide joints only in this model
        b = m.body_parentid[b]
    return mask


def _point_jac(d, mask, root, point):
    """Translational and rotational (nv, 3) Jacobians of a point on a body."""
    offset = point - d.subtree_com[root]
    jacp = d.cdof[:, 3:] + jnp.cross(d.cdof[:, :3], offset)
    return jacp * mask[:, None], d.cdof[:, :3] * mask[:, None]


def _point_jac_dot(d, mask, root, body, point):
    """Time derivatives of `_point_jac` (as mjx support.jac_dot, hinge/slide dofs only)."""
    offset = point - d.subtree_com[root]
    pvel_lin = d.cvel[body][3:] - jnp.cross(offset, d.cvel[body][:3])
    jacp = (d.cdof_dot[:, 3:] + jnp.cross(d.cdof_dot[:, :3], offset)
            + jnp.cross(d.cdof[:, :3], pvel_lin))
    return jacp * mask[:, None], d.cdof_dot[:, :3] * mask[:, None]


class _WeldJdot:
    """C MuJoCo (4.x) builds the weld's reference acceleration as
    aref = -B J v - K I r - Jdot v, i.e. it adds the Jacobian's time derivative times the
    velocity; MJX omits the `- Jdot v` term. Without it MJX drifts ~1-2 cm from C over an
    episode. We add it here for the (single) weld row block, which MJX puts first in efc.
    Verified row by row against C MuJoCo's efc_aref (position and rotation parts)."""

    def __init__(self, m: mujoco.MjModel):
        (eq,) = np.nonzero(m.eq_type == mujoco.mjtEq.mjEQ_WELD)
        assert len(eq) == 1 and m.eq_objtype[eq[0]] == mujoco.mjtObj.mjOBJ_BODY
        i = int(eq[0])
        self.b1, self.b2 = int(m.eq_obj1id[i]), int(m.eq_obj2id[i])
        self.mask1, self.mask2 = _chain_mask(m, self.b1), _chain_mask(m, self.b2)
        self.root1, self.root2 = int(m.body_rootid[self.b1]), int(m.body_rootid[self.b2])
        self.eq = i

    def __call__(self, m, d):
        data = m.eq_data[self.eq]
        anchor1, anchor2, relpose, ts = data[0:3], data[3:6], data[6:10], data[10]
        pos1 = d.xmat[self.b1] @ anchor2 + d.xpos[self.b1]
        pos2 = d.xmat[self.b2] @ anchor1 + d.xpos[self.b2]
        jp1, jr1 = _point_jac(d, self.mask1, self.root1, pos1)
        jp2, jr2 = _point_jac(d, self.mask2, self.root2, pos2)
        dp1, dr1 = _point_jac_dot(d, self.mask1, self.root1, self.b1, pos1)
        dp2, dr2 = _point_jac_dot(d, self.mask2, self.root2, self.b2, pos2)
        v = d.qvel
        acc_p = (dp1 - dp2).T @ v
        w1, w2 = jr1.T @ v, jr2.T @ v
        a12 = (dr1 - dr2).T @ v
        quat = mjx_math.quat_mul(d.xquat[self.b1], relpose)
        quat1 = mjx_math.quat_inv(d.xquat[self.b2])
        qm = mjx_math.quat_mul
        pure = lambda x: jnp.concatenate([jnp.zeros(1, x.dtype), x])  # noqa: E731
        # d/dt [0.5 im(quat1 (w1 - w2) quat)], with dquat1/dt = -0.5 quat1 w2 and
        # dquat/dt = 0.5 w1 quat (world-frame angular velocities).
        dw = pure(w1 - w2)
        rot = 0.5 * (qm(qm(-0.5 * qm(quat1, pure(w2)), dw), quat)
                     + qm(qm(quat1, pure(a12)), quat)
                     + qm(qm(quat1, dw), 0.5 * qm(pure(w1), quat)))[1:]
        jdot_v = jnp.concatenate([acc_p, rot * ts])
        aref = d._impl.efc_aref.at[:6].add(-jdot_v)
        return d.tree_replace({"_impl.efc_aref": aref})


TABLE_CENTER = np.array([1.3, 0.75, 0.2])  # table0 body position
TABLE_HALF = np.array([0.25, 0.35, 0.2])  # table0 box half-sizes
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
_FACE_N = np.concatenate([np.eye(3), -np.eye(3)])  # outward normals of the table's faces


class _TableContacts:
    """Finger box - table box contacts, computed directly (replaces MJX's collision).

    MJX collides boxes as convex meshes (slow), and a plane for the table top is infinite
    (wrong beyond the table's edge). Here each corner of a finger box is tested against
    the table box: its distance is the box's signed distance along the face whose plane
    it is farthest out of (exact inside the box and above the top), with that face's
    normal; the 4 closest corners of each finger are its contacts, as MJX's plane-box
    gives the 4 lowest corners (the bottom face) when the finger is flat on the top.
    Everything else of the contacts (geoms, friction, solref, solimp, margin, condim 4)
    is MJX's own for these pairs, taken from one collision call at construction."""

    def __init__(self, m: mujoco.MjModel, mx, d0, per_finger: int = 4):
        from mujoco.mjx._src import collision_driver, smooth

        c = collision_driver.collision(mx, smooth.kinematics(mx, d0))._impl.contact
        self.geoms = np.asarray(c.geom2).reshape(-1, 4)[:, 0]  # per finger, 4 contacts each
        keep = np.concatenate([np.arange(per_finger) + 4 * i for i in range(len(self.geoms))])
        self.contact0 = jax.tree.map(lambda x: x[keep], c)
        self.k = per_finger
        assert len(self.geoms) == 2 and set(np.asarray(c.geom1)) == {m.geom("table0:top").id}
        self.half = np.asarray(m.geom_size[self.geoms])  # (2, 3)

    def __call__(self, d):
        dt = d.geom_xpos.dtype
        pos = d.geom_xpos[self.geoms]  # (2, 3)
        mat = d.geom_xmat[self.geoms]  # (2, 3, 3)
        corners = pos[:, None] + jnp.einsum("fij,fkj->fki", mat,
                                            jnp.asarray(_CORNERS * self.half[:, None], dt))
        rel = corners - jnp.asarray(TABLE_CENTER, dt)
        sd = jnp.concatenate([rel - TABLE_HALF, -rel - TABLE_HALF], axis=-1)  # (2, 8, 6)
        face = jnp.argmax(sd, axis=-1)
        dist = jnp.max(sd, axis=-1)
        _, idx = jax.lax.top_k(-dist, self.k)  # (2, k)
        dist = jnp.take_along_axis(dist, idx, axis=1).reshape(-1)
        corner = jnp.take_along_axis(corners, idx[..., None], axis=1).reshape(-1, 3)
        n = jnp.asarray(_FACE_N, dt)[jnp.take_along_axis(face, idx, axis=1).reshape(-1)]
        frame = jax.vmap(mjx_math.make_frame)(n)
        c = self.contact0.replace(dist=dist, pos=corner - 0.5 * dist[:, None] * n, frame=frame)
        return d.tree_replace({"_impl.contact": c})


def make_step(m: mujoco.MjModel, weld_jdot: bool = True, iterations: int = 3, ls_steps: int = 3,
              table=None):
    """One physics substep (mj_step with the Euler integrator) as (qpos, qvel, qacc_warmstart)
    -> the same, for a Data `d_base` holding the mocap target. MJX's pipeline for the
    position and velocity stages (minus the stages this model does not use: tendons,
    cameras, actuators), C MuJoCo's weld reference term (see _WeldJdot), then a dense
    unrolled Newton solver (`envs.newton.newton`) and the Euler step with implicit joint damping.
    Only hinge and slide joints, so qpos integrates as qpos + h qvel."""
    from mujoco.mjx._src import collision_driver, constraint, passive, smooth

    assert np.all(np.isin(m.jnt_type, [mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE]))
    assert m.nu == 0 and m.ntendon == 0 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and not np.any(m.dof_frictionloss)
    fix = _WeldJdot(m) if weld_jdot else None
    h = m.opt.timestep
    damp = np.diag(h * m.dof_damping)

    # Each stage under its own name, so that a GPU profile (experiments/gpu/profile.py,
    # "by stage") can sum its kernels; names change the program's metadata only.
    kinematics = jax.named_call(smooth.kinematics, name="kinematics")
    com_pos = jax.named_call(smooth.com_pos, name="com_pos")
    crb = jax.named_call(smooth.crb, name="crb")
    contacts = jax.named_call(collision_driver.collision if table is None else (lambda mx, d: table(d)),
                              name="contacts")
    constraints = jax.named_call(constraint.make_constraint, name="constraints")
    com_vel = jax.named_call(smooth.com_vel, name="com_vel")
    passive_forces = jax.named_call(passive.passive, name="passive")
    rne = jax.named_call(smooth.rne, name="rne")
    weld_jdot = jax.named_call(fix, name="weld_jdot") if fix is not None else (lambda mx, d: d)

    @functools.partial(jax.named_call, name="solve")
    def solve(d, q, v, w):
        M = d._impl.M
        qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_applied
        # spd_solve, not jax.scipy's LAPACK Cholesky: see envs/newton.py (a CPU deadlock).
        qacc_smooth = spd_solve(M, qfrc_smooth)
        qacc, qfrc_c = newton(M, qfrc_smooth, qacc_smooth, d._impl.efc_J, d._impl.efc_D,
                               d._impl.efc_aref, d._impl.ne, w, iterations, ls_steps)
        qacc_e = spd_solve(M + damp, qfrc_smooth + qfrc_c)
        v = v + h * qacc_e
        return q + h * v, v, qacc

    def substep(mx, d_base, q, v, w):
        d = d_base.replace(qpos=q, qvel=v)
        for stage in (kinematics, com_pos, crb, contacts, constraints, com_vel, passive_forces, rne, weld_jdot):
            d = stage(mx, d)
        return solve(d, q, v, w)

    return substep


class FetchReach(Env):
    """FetchReach as a brax Env on MJX. obs = [achieved_goal, desired_goal, observation]."""

    name = "fetch_reach"
    max_episode_steps = MAX_EPISODE_STEPS
    # The ROA test points (docs/method.md, "Evaluation"): gripper positions on a 17^3 grid within +-2 m
    # of the goal (the paper's box, mostly out of the arm's reach), and the +-0.15 m box
    # the goals are drawn from, where the arm can go. Figures draw the 3-D action arrows
    # on an 8^3 grid of the main box (the paper's Fig. 1).
    roa_box = 2.0
    roa_points_per_axis = 17
    goal_box = TARGET_RANGE
    arrow_points_per_axis = 8
    roa_figure = "arrows"
    # The stability evaluation's rollouts (sacla_jax/eval/basin.py): a start succeeds when the
    # grip stays within DISTANCE_THRESHOLD of the goal over the last `basin_window` of
    # `basin_horizon` steps.
    basin_horizon = MAX_EPISODE_STEPS  # steps rolled out per start: the episode length
    basin_window = 10  # last steps that must all lie within the threshold
    basin_point_set = "goalbox"  # the roa_point_sets entry the rollouts start from (the arm can reach it)

    def __init__(self, reward_type: str = "sparse", contacts: str = "table",
                 iterations: int = 3, ls_iterations: int = 1, weld_jdot: bool = True,
                 freeze=FROZEN_JOINTS, unroll_substeps: int | None = None, **kwargs):
        if reward_type not in ("sparse", "dense"):
            raise ValueError(f"reward_type must be 'sparse' or 'dense', got {reward_type!r}")
        self.reward_type = reward_type
        # Substeps per iteration of the substep loop (a divisor of N_SUBSTEPS; N_SUBSTEPS:
        # one straight-line program). None: 1 on the CPU, GPU_UNROLL elsewhere. On a GPU
        # each loop iteration waits for its trip test on the host; on the CPU a loop costs
        # nothing, and 20 copies of the substep compile for minutes instead of seconds.
        if unroll_substeps is not None and (unroll_substeps < 1 or N_SUBSTEPS % unroll_substeps != 0):
            raise ValueError(f"unroll_substeps must divide {N_SUBSTEPS}, got {unroll_substeps}")
        self.unroll_substeps = unroll_substeps
        m0 = original_model()
        setup = env_setup(m0)  # on the unmodified model: Gymnasium's exact initial state
        self.initial_gripper_xpos = setup["initial_gripper_xpos"]
        m = mjx_model(setup["qpos"],
                      contacts="table_plane" if contacts == "table" else contacts, iterations=iterations,
                      ls_iterations=ls_iterations, freeze=freeze)
        self.mj_model = m
        self.dt = m.opt.timestep * N_SUBSTEPS
        self._m = mjx.put_model(m)
        self._grip_mask = _chain_mask(m, m.body("robot0:gripper_link").id)
        self._grip_root = int(m.body_rootid[m.body("robot0:gripper_link").id])
        self._grip_site = m.site("robot0:grip").id
        self._gripper_body = m.body("robot0:gripper_link").id
        self._finger_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in FINGER_JOINTS])
        self._finger_vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in FINGER_JOINTS])
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = map_state(m0, m, setup["qpos"], setup["qvel"])
        d.time = setup["time"]
        mujoco.mj_forward(m, d)
        self._d0 = mjx.put_data(m, d)
        table = _TableContacts(m, self._m, self._d0) if contacts == "table" else None
        self._substep = make_step(m, weld_jdot, iterations, ls_iterations, table)
        self.initial_qpos, self.initial_qvel = d.qpos.copy(), d.qvel.copy()
        self._obs0 = self._observation(self._d0)  # (10,) at reset
        # grip site offset from the gripper body (world frame; the weld holds the rotation)
        self._site_offset = np.asarray(d.site_xpos[self._grip_site] - d.xpos[self._gripper_body])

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
        grip_pos = d.site_xpos[self._grip_site]
        jacp, _ = _point_jac(d, self._grip_mask, self._grip_root, grip_pos)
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
        return State(pipeline_state=self._pipeline(d), obs=obs, reward=zero, done=zero,
                     metrics={}, info=info)

    def _pipeline(self, d) -> dict:
        """The physics state carried between env steps: qpos, qvel, the solver's warm start,
        and the gripper body's pose (the next action moves the mocap relative to it). A
        small pytree on purpose: carrying a whole mjx.Data (84 arrays) through loops costs
        ~25 us per iteration on this CPU."""
        g = self._gripper_body
        return {"qpos": d.qpos, "qvel": d.qvel, "qacc_warmstart": d.qacc_warmstart,
                "gripper_xpos": d.xpos[g], "gripper_xquat": d.xquat[g]}

    def _simulate(self, mocap_pos, mocap_quat, q, v, w, n):
        """n substeps with the mocap at (mocap_pos, mocap_quat); returns (q, v, w)."""
        m = self._m
        d_base = self._d0.replace(mocap_pos=mocap_pos[None].astype(self._d0.mocap_pos.dtype),
                                  mocap_quat=mocap_quat[None].astype(self._d0.mocap_quat.dtype))
        k = self.unroll_substeps or (1 if jax.default_backend() == "cpu" else GPU_UNROLL)
        k = k if n % k == 0 else 1  # n: one env step, or reset_to's settling of 10
        return jax.lax.fori_loop(0, n, lambda _, c: self._substep(m, d_base, *c), (q, v, w), unroll=k)

    def _settled_data(self, q, v, w):
        """_step_callback: block the gripper (finger qpos -> 0), then forward kinematics."""
        m = self._m
        d = self._d0.replace(qpos=q.at[self._finger_qadr].set(0.0), qvel=v, qacc_warmstart=w)
        return mjx.com_pos(m, mjx.kinematics(m, d))

    # -- brax Env API ------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> State:
        rng, key = jax.random.split(rng)
        goal = jnp.asarray(self.initial_gripper_xpos) + jax.random.uniform(
            key, (3,), minval=-TARGET_RANGE, maxval=TARGET_RANGE)
        return self._state(self._d0, goal, rng, self._obs0)

    def step(self, state: State, action: jax.Array) -> State:
        ps = state.pipeline_state
        a = jnp.clip(action, -1.0, 1.0)
        # mocap_set_action: mocap = gripper body pose (from the last forward) + delta.
        mocap_pos = ps["gripper_xpos"] + ACTION_SCALE * a[:3]
        mocap_quat = ps["gripper_xquat"] + jnp.asarray(MOCAP_QUAT)
        q, v, w = self._simulate(mocap_pos, mocap_quat, ps["qpos"], ps["qvel"],
                                 ps["qacc_warmstart"], N_SUBSTEPS)
        d = self._settled_data(q, v, w)
        goal = state.info["goal"]
        obs10 = self._observation(d)
        obs = jnp.concatenate([obs10[:3], goal, obs10]).astype(jnp.float32)
        steps = state.info["steps"] + 1
        truncated = (steps >= MAX_EPISODE_STEPS).astype(jnp.float32)
        terminated = jnp.zeros((), jnp.float32)
        info = dict(state.info, steps=steps, truncated=truncated, terminated=terminated)
        return state.replace(pipeline_state=self._pipeline(d), obs=obs, reward=self._reward(obs10[:3], goal),
                             done=jnp.maximum(terminated, truncated), info=info)

    # -- starting from a given observation (for the Lyapunov terms and the true ROA) ------
    n_settle = 10  # env steps of settling in reset_to, as the original's setup (10 x 20)

    def reset_to(self, obs: jax.Array) -> State:
        """Start from a 16-d observation: goal = obs[3:6]; the mocap is put where the
        gripper's grip site is at obs[6:9] (rotation [1, 0, 1, 0]) and the arm settles for
        10 x 20 substeps from the reset state, as the original's setup brings the gripper
        to its start. Velocities end near zero (the obs' velocities are not imposed) and
        the finger qpos are zeroed as after every step. The returned obs is the true state."""
        obs = jnp.asarray(obs, jnp.float32)
        goal = obs[3:6]
        d0 = self._d0
        target = obs[6:9] - jnp.asarray(self._site_offset, jnp.float32)
        quat = jnp.asarray(MOCAP_QUAT / np.linalg.norm(MOCAP_QUAT), jnp.float32)
        q, v, w = self._simulate(target, quat, d0.qpos, d0.qvel, d0.qacc_warmstart,
                                 self.n_settle * N_SUBSTEPS)
        d = self._settled_data(q, v, w)
        rng = jax.random.PRNGKey(0)
        return self._state(d, goal, rng)

    def equilibrium(self, obs: jax.Array) -> jax.Array:
        """Goal state g for `obs`: achieved goal and grip_pos set to the desired goal,
        velocities zero (gripper state kept)."""
        obs = jnp.asarray(obs)
        goal = obs[..., 3:6]
        return (obs.at[..., 0:3].set(goal).at[..., 6:9].set(goal)
                .at[..., 11:16].set(0.0))

    def stability_error(self, obs: jax.Array) -> jax.Array:
        """||grip_pos - desired_goal|| / DISTANCE_THRESHOLD: <= 1 within the success distance."""
        obs = jnp.asarray(obs)
        return jnp.linalg.norm(obs[..., 6:9] - obs[..., 3:6], axis=-1) / DISTANCE_THRESHOLD

    def task_violation(self, obs: jax.Array) -> jax.Array:
        """Always False: a Fetch episode never terminates."""
        return jnp.zeros(jnp.shape(obs)[:-1], bool)

    def at_limit(self, obs: jax.Array) -> jax.Array:
        """Always False: no limit stop is singled out for Fetch."""
        return jnp.zeros(jnp.shape(obs)[:-1], bool)

    def point_subsets(self, points) -> dict:
        """{"all"}: an (n,) numpy bool mask of test points (n, 16); no subset is singled out."""
        return {"all": np.ones(np.shape(points)[0], bool)}

    def roa_goal(self) -> np.ndarray:
        """The fixed goal of the ROA grids: the centre of the goal distribution, i.e. the
        initial gripper position (goals are drawn as that + U(-0.15, 0.15)^3)."""
        return np.asarray(self.initial_gripper_xpos, np.float32)

    def roa_point_sets(self, box: float | None = None, points_per_axis: int | None = None) -> dict:
        """{name: PointSet}: "main" (+-box, default 2 m) and, unless a box is given, the
        +-0.15 m "goalbox"."""
        n = self.roa_points_per_axis if points_per_axis is None else points_per_axis
        goal = tuple(float(c) for c in self.roa_goal())
        main = self.roa_box if box is None else box
        sets = {"main": PointSet("main", float(main), n, self.grid_observations(goal, main, n), goal)}
        if box is None:
            points = self.grid_observations(goal, self.goal_box, n)
            sets["goalbox"] = PointSet("goalbox", self.goal_box, n, points, goal)
        return sets

    def figure_point_sets(self, box: float | None = None) -> dict:
        """{name: PointSet} evaluated for the figures only: the arrows of the paper's Fig. 1."""
        main = self.roa_box if box is None else box
        n, goal = self.arrow_points_per_axis, tuple(float(c) for c in self.roa_goal())
        return {"arrows": PointSet("arrows", float(main), n, self.grid_observations(goal, main, n), goal)}

    def grid_observations(self, goal, half_width: float, points_per_axis: int) -> jax.Array:
        """(n^3, 16) observations: grip positions on a regular grid of +-half_width around
        `goal` along each axis (x slowest), goal fixed, velocities zero, gripper state as at
        reset."""
        goal = jnp.asarray(goal, jnp.float32)
        ax = jnp.linspace(-half_width, half_width, points_per_axis, dtype=jnp.float32)
        gx, gy, gz = jnp.meshgrid(ax, ax, ax, indexing="ij")
        grip = goal + jnp.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=-1)
        n = grip.shape[0]
        gs = jnp.broadcast_to(jnp.asarray(self._obs0[3:5], jnp.float32), (n, 2))
        return jnp.concatenate([grip, jnp.broadcast_to(goal, (n, 3)), grip, gs,
                                jnp.zeros((n, 5), jnp.float32)], axis=-1)
