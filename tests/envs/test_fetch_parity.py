"""Parity of the MJX FetchReach port (envs/fetch_reach.py) with Gymnasium-Robotics'
FetchReach-v4 (C MuJoCo), stepped side by side from the same state and goal.

gymnasium-robotics 1.4.2 cannot reset under mujoco 4.x: its mujoco_utils compare joint
types (np.int32) with `mujoco.mjtJoint` enum members, which no longer compare equal, and
`set_joint_qpos` asserts. `patch_gymnasium_robotics()` patches that one comparison (it
gives mujoco_utils a `mjtJoint` of plain ints); nothing else of the original is changed.
"""

import gymnasium as gym
import gymnasium_robotics
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import fetch_reach as fr

GRIP_TOL = 2e-2  # m, over a 50-step episode (issue 2)
REWARD_EDGE = 1e-3  # rewards may differ only where |d - 0.05| < this


@pytest.fixture(scope="module")
def env():
    return fr.FetchReach()


@pytest.fixture(scope="module")
def fns(env):
    return {"reset": jax.jit(env.reset), "step": jax.jit(env.step)}


@pytest.fixture(scope="module")
def genv():
    fr.patch_gymnasium_robotics()
    gym.register_envs(gymnasium_robotics)
    e = gym.make("FetchReach-v4")  # with its TimeLimit(50)
    yield e
    e.close()


def _sequences():
    rng = np.random.default_rng(0)
    return {
        "random": rng.uniform(-1, 1, (50, 4)),
        "bang_bang": np.sign(rng.uniform(-1, 1, (50, 4))),
        "zero": np.zeros((50, 4)),
        # drives the gripper down into the table (and sideways, so friction acts)
        "into_table": np.tile([0.3, 0.2, -1.0, 0.0], (50, 1)),
        # out-of-range actions: both sides must clip to [-1, 1]
        "unclipped": 3.0 * rng.uniform(-1, 1, (50, 4)),
    }


SEQS = _sequences()


def test_reset_matches_original(env, fns, genv):
    obs, _ = genv.reset(seed=0)
    s = fns["reset"](jax.random.PRNGKey(0))
    o = np.asarray(s.obs, np.float64)
    u = genv.unwrapped
    np.testing.assert_allclose(env.initial_gripper_xpos, u.initial_gripper_xpos, atol=1e-9)
    # layout: [achieved_goal, desired_goal, grip_pos, gripper_state, grip_velp, gripper_vel]
    np.testing.assert_allclose(o[0:3], obs["achieved_goal"], atol=1e-6)
    np.testing.assert_allclose(o[6:9], obs["observation"][0:3], atol=1e-6)
    np.testing.assert_allclose(o[9:11], obs["observation"][3:5], atol=1e-7)
    np.testing.assert_allclose(o[11:14], obs["observation"][5:8], atol=1e-7)
    np.testing.assert_allclose(o[14:16], obs["observation"][8:10], atol=1e-7)
    np.testing.assert_allclose(o[0:3], o[6:9])
    assert s.obs.shape == (env.observation_size,) and s.obs.dtype == jnp.float32
    assert int(s.info["steps"]) == 0 and float(s.done) == 0.0
    assert set(s.info) >= {"terminated", "truncated", "steps", "goal", "rng"}


# "unclipped" (|a| up to 3, clipped to saturated moves) takes the gripper past the table's
# edge (x > 1.55) and below its top; the fingers touch the table's side (modelled: the
# finger-table contact is box-box, error 9e-3 m by step 44), then at step 45 the
# original's gripper_link *mesh* hits the table's top edge, which our model does not
# collide (only the fingers do): 2.5e-2 m. Not reachable by goal-directed motion (goals lie
# within x <= 1.49), so a known gap; the clipping itself is tested in test_actions_clipped.
_KNOWN_GAP = pytest.mark.xfail(strict=True, reason="gripper_link mesh vs table edge, see above")
_DEFAULT = ("bang_bang", "into_table")  # the rest in `make test-slow`


def _param(name):
    marks = [] if name in _DEFAULT else [pytest.mark.slow]
    if name == "unclipped":
        marks.append(_KNOWN_GAP)
    return pytest.param(name, marks=marks)


@pytest.mark.parametrize("name", [_param(n) for n in SEQS])
def test_episode_parity(name, fns, genv):
    actions = SEQS[name]
    genv.reset(seed=1)
    s = fns["reset"](jax.random.PRNGKey(1))
    goal = np.asarray(s.info["goal"], np.float64)
    genv.unwrapped.goal = goal.copy()  # same goal on both sides
    errs, zs = [], []
    for t, a in enumerate(actions):
        obs, r, term, trunc, _ = genv.step(a.astype(np.float32))
        s = fns["step"](s, jnp.asarray(a, jnp.float32))
        ours, ref = np.asarray(s.obs[6:9], np.float64), obs["observation"][0:3]
        errs.append(np.abs(ours - ref).max())
        zs.append((ref[2], ours[2]))
        d_ref = np.linalg.norm(obs["achieved_goal"] - goal)
        if abs(d_ref - fr.DISTANCE_THRESHOLD) > REWARD_EDGE:
            assert float(s.reward) == r, (name, t, d_ref)
        assert not term and float(s.info["terminated"]) == 0.0
        assert bool(trunc) == (t == 49) == bool(s.info["truncated"]) == bool(s.done)
        assert int(s.info["steps"]) == t + 1
    print(f"{name}: max |grip_pos err| {max(errs):.2e} m, final {errs[-1]:.2e} m")
    assert max(errs) < GRIP_TOL, (name, max(errs))
    if name == "into_table":
        z_ref, z_ours = np.array(zs).T
        # fingertips rest on the table: grip site ~0.4185 (fingers 0.0385 below the body,
        # the site 0.02); without table contact the gripper would sink far lower
        assert z_ref.min() < 0.43 and z_ours.min() > 0.41


@pytest.mark.slow  # compiles a step of 5 unrolled substeps: about a minute here
def test_unrolled_substeps_keep_parity(fns, genv):
    """On a GPU the substeps run unrolled (FetchReach.unroll_substeps): the same physics, so
    the same parity with the original, and the looped env's states to float rounding."""
    step = jax.jit(fr.FetchReach(unroll_substeps=5).step)
    genv.reset(seed=1)
    looped = unrolled = fns["reset"](jax.random.PRNGKey(1))
    genv.unwrapped.goal = np.asarray(looped.info["goal"], np.float64).copy()
    for a in SEQS["into_table"]:
        obs, *_ = genv.step(a.astype(np.float32))
        looped = fns["step"](looped, jnp.asarray(a, jnp.float32))
        unrolled = step(unrolled, jnp.asarray(a, jnp.float32))
        assert np.abs(np.asarray(unrolled.obs[6:9]) - obs["observation"][0:3]).max() < GRIP_TOL
        np.testing.assert_allclose(np.asarray(unrolled.obs), np.asarray(looped.obs), atol=1e-4)


@pytest.mark.parametrize("unroll", [0, 3, 40])
def test_unroll_must_divide_the_substeps(unroll):
    with pytest.raises(ValueError, match="unroll_substeps must divide 20"):
        fr.FetchReach(unroll_substeps=unroll)


def test_actions_clipped(env, fns):
    """Out-of-range actions act as their clipped values (the original clips to [-1, 1])."""
    s = fns["reset"](jax.random.PRNGKey(1))
    a = jnp.asarray(SEQS["unclipped"][0], jnp.float32)
    assert np.abs(np.asarray(a)).max() > 1.5  # the action is out of range, so clipping acts
    np.testing.assert_array_equal(np.asarray(fns["step"](s, a).obs),
                                  np.asarray(fns["step"](s, jnp.clip(a, -1, 1)).obs))


@pytest.mark.slow
@pytest.mark.parametrize("setting,value", [("ACTION_SCALE", 0.1), ("N_SUBSTEPS", 10)])
def test_wrong_setting_is_caught(env, genv, setting, value):
    """With the action scale doubled (0.1 instead of 0.05) or half the substeps, the
    bang-bang episode breaks the parity bound, i.e. the parity test can fail."""
    a = SEQS["bang_bang"]
    step2 = jax.jit(lambda st, act: _patched_step(env, st, act, setting, value))
    genv.reset(seed=1)
    s = env.reset(jax.random.PRNGKey(1))
    err = 0.0
    for t in range(50):
        obs, *_ = genv.step(a[t].astype(np.float32))
        s = step2(s, jnp.asarray(a[t], jnp.float32))
        err = max(err, np.abs(np.asarray(s.obs[6:9]) - obs["observation"][0:3]).max())
    print(f"{setting} = {value}: max |grip_pos err| {err:.2e} m")
    assert err > GRIP_TOL, err


def _patched_step(env, state, action, setting, value):
    old = getattr(fr, setting)
    setattr(fr, setting, value)  # read at trace time
    try:
        return env.step(state, action)
    finally:
        setattr(fr, setting, old)


def test_goal_sampling(env, genv):
    keys = jax.random.split(jax.random.PRNGKey(3), 512)
    goals = np.asarray(jax.jit(jax.vmap(lambda k: env.reset(k).info["goal"]))(keys))
    init = genv.unwrapped.initial_gripper_xpos
    assert fr.TARGET_RANGE == genv.unwrapped.target_range == 0.15  # Gymnasium-Robotics' FetchReach
    off = goals - init
    assert np.all(np.abs(off) <= fr.TARGET_RANGE + 1e-6)
    assert np.all(off.min(0) < -0.13) and np.all(off.max(0) > 0.13)  # spread across it
    assert np.all(np.abs(off.mean(0)) < 0.02)
    # the original's goals come from the same box
    g = []
    for seed in range(64):
        genv.reset(seed=seed)
        g.append(genv.unwrapped.goal - init)
    assert np.all(np.abs(np.array(g)) <= fr.TARGET_RANGE + 1e-9)


def test_reset_to_equilibrium_grid(env, fns):
    goal = np.asarray(env.initial_gripper_xpos, np.float32) + np.array([0.05, -0.1, 0.08],
                                                                      np.float32)
    grid = env.grid_observations(goal, 0.15, 5)
    assert grid.shape == (125, 16)
    # a point of the grid: gripper 0.15 off in x, -0.075 in y, 0 in z
    obs = grid[4 * 25 + 1 * 5 + 2]
    reset_to = jax.jit(env.reset_to)
    s = reset_to(obs)
    err = np.abs(np.asarray(s.obs[6:9]) - np.asarray(obs[6:9])).max()
    print(f"reset_to grip_pos error {err:.2e} m")
    assert err < 5e-3
    # 2 m below the goal (through the table and the floor): the arm cannot get there, and
    # the ROA evaluation's reach summary counts the point as unreached.
    far = np.asarray(obs).copy()
    far[6:9] = goal + np.array([0.0, 0.0, -2.0], np.float32)
    far[0:3] = far[6:9]
    far_err = float(np.linalg.norm(np.asarray(reset_to(jnp.asarray(far)).obs) - far))
    assert not far_err < 1.0, far_err  # > 1 m off, or not finite at all
    from sacla_jax.eval.roa import reach_summary

    assert reach_summary([err, far_err])["unreached"] == 50.0
    np.testing.assert_allclose(np.asarray(s.info["goal"]), goal, atol=1e-6)
    assert np.abs(np.asarray(s.obs[11:16])).max() < 1e-3  # settled (velocities * dt)
    s2 = fns["step"](s, jnp.zeros(4))  # steps on from there
    assert np.all(np.isfinite(np.asarray(s2.obs)))

    g = np.asarray(env.equilibrium(s.obs))
    np.testing.assert_allclose(g[0:3], goal, atol=1e-6)
    np.testing.assert_allclose(g[6:9], goal, atol=1e-6)
    np.testing.assert_allclose(g[3:6], goal, atol=1e-6)
    assert np.all(g[11:16] == 0.0)
    np.testing.assert_allclose(g[9:11], np.asarray(s.obs[9:11]))

    big = np.asarray(env.grid_observations(goal, 2.0, 17))
    assert big.shape == (17 ** 3, 16)
    np.testing.assert_allclose(big[:, 0:3], big[:, 6:9])
    np.testing.assert_allclose(big[:, 3:6], np.broadcast_to(goal, (17 ** 3, 3)))
    np.testing.assert_allclose(big[:, 6:9].min(0), goal - 2.0, atol=1e-5)
    np.testing.assert_allclose(big[:, 6:9].max(0), goal + 2.0, atol=1e-5)
    assert len(np.unique(big[:, 6])) == 17
    assert np.all(big[:, 11:16] == 0.0)
    gs0 = np.asarray(env.reset(jax.random.PRNGKey(0)).obs[9:11])
    np.testing.assert_allclose(big[:, 9:11], np.broadcast_to(gs0, (17 ** 3, 2)))


@pytest.mark.slow  # compiling the nested-vmap step takes ~30 s here
def test_nested_vmap(env, fns):
    keys = jax.random.split(jax.random.PRNGKey(5), 6).reshape(2, 3, -1)
    reset = jax.jit(jax.vmap(jax.vmap(env.reset)))
    step = jax.jit(jax.vmap(jax.vmap(env.step)))
    s = reset(keys)
    a = jax.random.uniform(jax.random.PRNGKey(6), (2, 3, 4), minval=-1, maxval=1)
    s = step(s, a)
    assert s.obs.shape == (2, 3, 16) and s.reward.shape == (2, 3)
    # the batched result equals the single-env one
    one = fns["step"](fns["reset"](keys[1, 2]), a[1, 2])
    np.testing.assert_allclose(np.asarray(s.obs[1, 2]), np.asarray(one.obs), atol=1e-5)


BIG_BATCH_SCRIPT = """
import jax, jax.numpy as jnp
from envs import fetch_reach as fr
env = fr.FetchReach()
states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 4096))
nxt = jax.jit(jax.vmap(env.step))(states, jnp.zeros((4096, env.action_size)))
print("finite", bool(jnp.isfinite(nxt.obs).all()))
"""


def test_step_calls_no_lapack(env, fns):
    """No LAPACK custom call in the compiled step (see envs/newton.py: two at once
    deadlocked the 2-core CPU). The fast guard, on the step the parity tests compiled;
    the slow test below runs the big batch."""
    state = fns["reset"](jax.random.PRNGKey(0))
    hlo = fns["step"].lower(state, jnp.zeros(env.action_size)).compile().as_text()
    assert 'custom_call_target="lapack' not in hlo


def test_step_names_its_physics_stages_for_the_gpu_profile(env, fns):
    """experiments/gpu/profile.py sums a Fetch step's kernels by physics stage: each stage
    of make_step must carry its name into the program."""
    from experiments.profile import PHYSICS_STAGES, stages_named

    state = fns["reset"](jax.random.PRNGKey(0))
    assert set(PHYSICS_STAGES) <= stages_named(fns["step"].lower(state, jnp.zeros(env.action_size)))


@pytest.mark.slow  # about 50 s: compiles and steps 4,096 states in a subprocess
def test_large_batch_step_does_not_deadlock():
    """4096 Fetch steps in one call (as the ROA true estimator does for 8 runs x 512 points).
    Two independent batched Cholesky calls per substep deadlocked jaxlib's CPU thread pool
    on this 2-core machine from about 1,800 states: it hung with every thread idle. A
    subprocess with a timeout, so a regression fails instead of hanging the suite."""
    import subprocess
    import sys
    from pathlib import Path

    try:
        done = subprocess.run([sys.executable, "-c", BIG_BATCH_SCRIPT], cwd=Path(__file__).resolve().parents[1],
                              capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("4096 Fetch steps did not finish in 240 s (the LAPACK thread-pool deadlock?)")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "finite True" in done.stdout
