"""MJX's forward kinematics (`smooth.kinematics`) unrolled body by body, for hinge and
slide joints only.

MJX walks the body tree one depth level at a time, gathering each level's parents and
scattering its results; Fetch is nearly a chain, so its levels hold one or two bodies each
and every level is a small gather and scatter. Here each body's frame is computed from its
parent's in straight-line code (the model is static), so XLA may fuse the whole chain. The
formulas are MJX's; on Fetch the frames agree with MJX's within 1e-7.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco.mjx._src import math, support
from mujoco.mjx._src.types import JointType


def make_kinematics(mj: mujoco.MjModel):
    """kinematics(m, d) -> d, as smooth.kinematics, for the MjModel `mj` that `m` was put from."""
    if not np.all(np.isin(mj.jnt_type, [JointType.HINGE, JointType.SLIDE])):
        raise ValueError("chain kinematics handles hinge and slide joints only; this model has "
                         f"joint types {sorted(set(mj.jnt_type.tolist()))} (free 0, ball 1)")
    parent = mj.body_parentid.copy()
    jnt_adr, jnt_num = mj.body_jntadr.copy(), mj.body_jntnum.copy()
    types, qadr = mj.jnt_type.copy(), mj.jnt_qposadr.copy()
    mocap = mj.body_mocapid.copy()

    def kinematics(m, d):
        qpos = d.qpos
        pos_all, quat_all, anchors, axes = [], [], [None] * mj.njnt, [None] * mj.njnt
        for b in range(mj.nbody):
            pos, quat = jnp.asarray(m.body_pos[b]), jnp.asarray(m.body_quat[b])
            if b > 0:
                pos = pos_all[parent[b]] + math.rotate(pos, quat_all[parent[b]])
                quat = math.quat_mul(quat_all[parent[b]], quat)
            for j in range(jnt_adr[b], jnt_adr[b] + jnt_num[b]):
                jnt_pos, jnt_axis = m.jnt_pos[j], m.jnt_axis[j]
                anchor = math.rotate(jnt_pos, quat) + pos
                axis = math.rotate(jnt_axis, quat)
                anchors[j], axes[j] = anchor, axis
                angle = qpos[qadr[j]] - m.qpos0[qadr[j]]
                if types[j] == JointType.HINGE:
                    quat = math.quat_mul(quat, math.axis_angle_to_quat(jnt_axis, angle))
                    pos = anchor - math.rotate(jnt_pos, quat)
                else:
                    pos = pos + axis * angle
            pos_all.append(pos)
            quat_all.append(quat)
        xpos, xquat = jnp.stack(pos_all), jnp.stack(quat_all)
        xmat = jax.vmap(math.quat_to_mat)(xquat)
        if mj.nmocap:
            xpos = xpos.at[mocap >= 0].set(d.mocap_pos)
            mocap_quat = jax.vmap(math.normalize)(d.mocap_quat)
            xquat = xquat.at[mocap >= 0].set(mocap_quat)
            xmat = xmat.at[mocap >= 0].set(jax.vmap(math.quat_to_mat)(mocap_quat))
        to_global = jax.vmap(support.local_to_global)
        xipos, ximat = to_global(xpos, xquat, m.body_ipos, m.body_iquat)
        empty = jnp.zeros((0, 3), xpos.dtype)
        d = d.replace(xanchor=jnp.stack(anchors) if anchors else empty,
                      xaxis=jnp.stack(axes) if axes else empty, xpos=xpos)
        d = d.replace(xquat=xquat, xmat=xmat, xipos=xipos, ximat=ximat)
        if mj.ngeom:
            geom_xpos, geom_xmat = to_global(xpos[m.geom_bodyid], xquat[m.geom_bodyid], m.geom_pos, m.geom_quat)
            d = d.replace(geom_xpos=geom_xpos, geom_xmat=geom_xmat)
        if mj.nsite:
            site_xpos, site_xmat = to_global(xpos[m.site_bodyid], xquat[m.site_bodyid], m.site_pos, m.site_quat)
            d = d.replace(site_xpos=site_xpos, site_xmat=site_xmat)
        return d

    return kinematics
