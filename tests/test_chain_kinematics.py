"""envs/chain_kinematics.py against MJX's own forward kinematics (smooth.kinematics): the
Fetch model at random joint positions, and a small branching tree with several joints per
body, mocap and sites; every frame it writes must match."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import smooth

import envs  # noqa: F401  (sets XLA_FLAGS before jax is imported)
from envs import fetch_reach as fr
from envs.chain_kinematics import make_kinematics

FIELDS = ("xanchor", "xaxis", "xpos", "xquat", "xmat", "xipos", "ximat", "geom_xpos", "geom_xmat",
          "site_xpos", "site_xmat")

TREE_XML = """
<mujoco>
  <worldbody>
    <body name="mocap" mocap="true" pos="0 0 1"><geom size="0.05"/></body>
    <body name="base" pos="0.1 0 0.2" quat="0.9 0.1 0.3 0.2">
      <joint type="slide" axis="1 0 0"/>
      <joint type="hinge" axis="0 1 1" pos="0.05 0 0"/>
      <geom size="0.1"/>
      <body name="left" pos="0.3 0.1 0" euler="10 20 30">
        <joint type="hinge" axis="0 0 1" pos="0 0.02 0"/>
        <geom type="box" size="0.1 0.05 0.02" pos="0.1 0 0" euler="0 30 0"/>
        <site name="tip" pos="0.2 0 0"/>
        <body name="leaf" pos="0.2 0 0"><joint type="slide" axis="0 1 0"/><geom size="0.03"/></body>
      </body>
      <body name="right" pos="-0.3 0 0.1" euler="-20 0 45">
        <joint type="hinge" axis="1 0 0"/>
        <joint type="hinge" axis="0 1 0" pos="0 0 0.1"/>
        <geom type="capsule" size="0.02 0.1" pos="0 0 0.1"/>
      </body>
    </body>
    <body name="loose" pos="0 1 0"><joint type="hinge" axis="0 0 1" pos="0.1 0 0"/><geom size="0.05"/></body>
  </worldbody>
</mujoco>
"""


def assert_same_frames(mj: mujoco.MjModel, qpos: np.ndarray, mocap_quat=None):
    m = mjx.put_model(mj)
    d0 = mjx.put_data(mj, mujoco.MjData(mj))
    if mocap_quat is not None:
        d0 = d0.replace(mocap_quat=mocap_quat)
    chain = make_kinematics(mj)

    def frames(kinematics):
        fn = jax.jit(jax.vmap(lambda q: kinematics(m, d0.replace(qpos=q))))
        return fn(qpos)

    want, got = frames(smooth.kinematics), frames(chain)
    for field in FIELDS:
        a, b = np.asarray(getattr(want, field)), np.asarray(getattr(got, field))
        assert a.shape == b.shape, field
        np.testing.assert_allclose(b, a, atol=1e-6, rtol=0, err_msg=field)


def test_fetch_frames_match_mjx():
    mj = fr.mjx_model(fr.env_setup(fr.original_model())["qpos"])
    rng = np.random.default_rng(0)
    qpos = mj.qpos0[None] + rng.uniform(-1.0, 1.0, (8, mj.nq)).astype(np.float32)
    assert_same_frames(mj, qpos)


def test_branching_tree_with_several_joints_per_body_matches_mjx():
    mj = mujoco.MjModel.from_xml_string(TREE_XML)
    rng = np.random.default_rng(1)
    qpos = rng.uniform(-1.5, 1.5, (6, mj.nq)).astype(np.float32)
    # an unnormalised mocap quaternion: both normalise it
    assert_same_frames(mj, qpos, mocap_quat=np.array([[2.0, 0.3, -0.4, 0.1]], np.float32))


def test_free_or_ball_joint_is_refused_by_name():
    mj = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='0.1'/></body></worldbody></mujoco>")
    with pytest.raises(ValueError, match="hinge and slide joints only"):
        make_kinematics(mj)
