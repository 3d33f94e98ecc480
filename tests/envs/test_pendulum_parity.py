"""Step-by-step parity of envs.make("pendulum") with Gymnasium's InvertedPendulum-v4.

Both start from the same qpos/qvel and get the same actions (ours in [-1, 1], Gymnasium's
times 3). A wrong action scale, frame skip or termination angle breaks these tests.
"""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

STEPS = 100
# Float32 MJX against float64 C MuJoCo: 1e-4 while no joint limit is active. Once the
# pole lies on its 90 degree stop or the cart on its rail end (long after the episode
# terminated) the limit-constraint solve in float32 adds up to ~4e-4 on velocities.
TOL_FREE = 1e-4
TOL_ON_LIMIT = 1e-3


def _action_sequence(kind: str, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(STEPS)
    if kind == "random":
        return rng.uniform(-1, 1, (STEPS, 1))
    if kind == "bang_bang":
        return np.where((t // 5) % 2 == 0, 1.0, -1.0)[:, None]
    if kind == "zero":
        return np.zeros((STEPS, 1))
    if kind == "small":
        return 0.05 * np.sin(0.3 * t)[:, None]
    raise ValueError(kind)


def _gym_rollout(seed: int, actions: np.ndarray):
    env = gym.make("InvertedPendulum-v4").unwrapped  # unwrapped: keep stepping after termination
    obs0, _ = env.reset(seed=seed)
    observations, terminated = [], []
    for a in actions:
        obs, _, term, _, _ = env.step(3.0 * a)
        observations.append(obs)
        terminated.append(term)
    return obs0, np.array(observations), np.array(terminated)


@pytest.mark.parametrize("kind", ["random", "bang_bang", "zero", "small"])
@pytest.mark.parametrize("seed", [0, 1])
def test_observations_match_gymnasium(pendulum, pendulum_rollout, kind, seed):
    actions = _action_sequence(kind, np.random.default_rng(seed))
    obs0, gym_obs, gym_term = _gym_rollout(seed, actions)
    state = pendulum.reset_to(jnp.asarray(obs0, jnp.float32))
    rollout = pendulum_rollout(state, jnp.asarray(actions, jnp.float32))
    our_obs, our_term, _ = jax.device_get(rollout)

    err = np.abs(our_obs - gym_obs).max(axis=1)
    limit_active = (np.abs(gym_obs[:, 0]) > 0.99) | (np.abs(gym_obs[:, 1]) > 1.55)
    on_limit = np.maximum.accumulate(limit_active)
    assert err[~on_limit].max(initial=0.0) < TOL_FREE, f"max free error {err[~on_limit].max()}"
    assert err.max() < TOL_ON_LIMIT, f"max error {err.max()}"
    # Termination on the same step (the first one; both keep flagging afterwards).
    assert gym_term.any(), "sequence should terminate within 100 steps"
    assert np.argmax(our_term > 0) == np.argmax(gym_term)
    np.testing.assert_array_equal(our_term > 0, gym_term)


def test_truncation_at_1000_steps(pendulum):
    assert gym.make("InvertedPendulum-v4").spec.max_episode_steps == 1000

    def stabilise(state, _):
        # A hand-tuned linear controller keeps the pole up for the whole episode.
        x, theta, x_dot, theta_dot = state.obs
        action = jnp.clip(jnp.array([x + 10 * theta + x_dot + theta_dot]), -1.0, 1.0)
        state = pendulum.step(state, action)
        return state, (state.info["terminated"], state.info["truncated"], state.done)

    state = pendulum.reset(jax.random.PRNGKey(3))
    _, (term, trunc, done) = jax.jit(lambda s: jax.lax.scan(stabilise, s, None, 1000))(state)
    assert not term.any()
    assert trunc[:-1].sum() == 0 and trunc[-1] == 1.0
    assert done[-1] == 1.0 and done[:-1].sum() == 0


def test_reset_distribution(pendulum):
    states = jax.vmap(pendulum.reset)(jax.random.split(jax.random.PRNGKey(0), 4000))
    obs = np.asarray(states.obs)
    assert obs.shape == (4000, 4)
    assert np.all(np.abs(obs) <= 0.01)
    # U(-0.01, 0.01) per coordinate: mean 0, std 0.01/sqrt(3), independent coordinates.
    np.testing.assert_allclose(obs.mean(0), 0.0, atol=1e-3)
    np.testing.assert_allclose(obs.std(0), 0.01 / np.sqrt(3), rtol=0.05)
    assert np.abs(np.corrcoef(obs.T) - np.eye(4)).max() < 0.1
    gym_env = gym.make("InvertedPendulum-v4")
    gym_obs = np.array([gym_env.reset(seed=s)[0] for s in range(300)])
    assert np.all(np.abs(gym_obs) <= 0.01) and gym_obs.std() > 0.004  # same law on their side


def test_nested_vmap_matches_single(pendulum):
    keys = jax.random.split(jax.random.PRNGKey(1), 6).reshape(2, 3, 2)
    actions = jnp.linspace(-1, 1, 6).reshape(2, 3, 1)
    one = lambda k, a: pendulum.step(pendulum.reset(k), a)
    # jitted: the loop-free physics step is thousands of small ops, slow to dispatch eagerly.
    nested = jax.jit(jax.vmap(jax.vmap(one)))(keys, actions)
    single = jax.jit(one)(keys[1, 2], actions[1, 2])
    assert nested.obs.shape == (2, 3, 4)
    np.testing.assert_allclose(nested.obs[1, 2], single.obs, atol=1e-6)


def test_equilibrium_and_grid(pendulum):
    obs = jnp.array([0.3, 0.1, -0.2, 0.5])
    np.testing.assert_allclose(pendulum.equilibrium(obs), [0.3, 0.0, -0.2, 0.0])
    grid = np.asarray(pendulum.grid_observations())
    assert grid.shape == (71 * 71, 4)
    assert grid[:, 1].min() == -2.0 and grid[:, 1].max() == 2.0
    assert grid[:, 3].min() == -2.0 and grid[:, 3].max() == 2.0
    assert np.all(grid[:, [0, 2]] == 0.0)
    assert len(np.unique(grid[:, 1])) == 71 and len(np.unique(grid[:, 3])) == 71


def test_one_step_from_every_roa_grid_point_matches_c_mujoco(pendulum):
    """The true ROA estimator's step, from each of the 71 x 71 test points, against C
    MuJoCo (float64, its default 100 solver iterations). The paper's grid reaches
    |theta| = 2 rad, past the hinge's 90 degree stop: 1,136 of its points start inside the
    limit, where the step is the limit's push back and 2 solver iterations must still do."""
    import mujoco

    from envs.pendulum import XML_PATH

    grid = np.asarray(pendulum.grid_observations())
    action = np.random.default_rng(0).uniform(-1, 1, (len(grid), 1)).astype(np.float32)
    step = jax.jit(jax.vmap(lambda o, a: pendulum.step(pendulum.reset_to(o), a).obs))
    ours = np.asarray(step(jnp.asarray(grid), jnp.asarray(action)))
    model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    data = mujoco.MjData(model)
    theirs = np.empty_like(ours, dtype=np.float64)
    for i, (obs, a) in enumerate(zip(grid, action, strict=True)):
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = obs[:2], obs[2:], pendulum.action_scale * a
        for _ in range(pendulum.frame_skip):
            mujoco.mj_step(model, data)
        theirs[i] = np.concatenate([data.qpos, data.qvel])
    past_stop = np.abs(grid[:, 1]) > np.pi / 2
    assert past_stop.sum() == 16 * 71
    # Measured: 1.7e-5 past the stop (the pole pushed back by up to 3.9 rad/s), 1e-6 elsewhere.
    np.testing.assert_allclose(ours[past_stop], theirs[past_stop], atol=1e-4)
    np.testing.assert_allclose(ours[~past_stop], theirs[~past_stop], atol=1e-5)
    assert np.abs(theirs[past_stop, 3]).max() > 1.0  # the limit did act on these points


def test_unknown_env_name_lists_valid_names():
    import envs

    with pytest.raises(ValueError, match="pendulum.*fetch_reach"):
        envs.make("cartpole")


def test_unrolled_solver_matches_mjx_step(pendulum):
    """Our loop-free solver + RK4 against mjx.step's own (while-loop) solver, one env step
    from states on and past both joint limits (cart |x| up to 1.05, pole up to 1.7 rad)."""
    from envs.pendulum import InvertedPendulum

    reference = InvertedPendulum(solver="mjx")
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.uniform([-1.05, -1.7, -3, -5], [1.05, 1.7, 3, 5], (256, 4)), jnp.float32)
    action = jnp.asarray(rng.uniform(-1, 1, (256, 1)), jnp.float32)
    # Both forms of ours: with XLA loops (the CPU's default) and straight-line (a GPU's).
    straight = InvertedPendulum(loops=False)
    assert pendulum._use_loops() and not straight._use_loops()

    def one_step(env):
        return jax.jit(jax.vmap(lambda o, a: env.step(env.reset_to(o), a).obs))(obs, action)

    theirs = one_step(reference)
    on_limit = (np.abs(obs[:, 0]) > 0.95) | (np.abs(obs[:, 1]) > 1.5)
    assert on_limit.sum() > 30  # the sample does exercise the limit constraints
    for ours in (one_step(pendulum), one_step(straight)):
        # Measured: 1.0e-4 (a velocity, on a limit: float32 solves of an active limit differ
        # in the last bits, as against C MuJoCo, see TOL_ON_LIMIT), 2.4e-7 off the limits.
        np.testing.assert_allclose(ours, theirs, atol=3e-4)
        np.testing.assert_allclose(ours[~on_limit], theirs[~on_limit], atol=2e-6)
    with pytest.raises(ValueError, match="solver"):
        InvertedPendulum(solver="cg")
    with pytest.raises(ValueError, match="loops"):
        InvertedPendulum(loops="yes")


@pytest.mark.parametrize("n", [1, 2, 5, 10])
def test_spd_solve_matches_numpy(n):
    """The envs' unrolled SPD solve against numpy's LU solve, batched as the envs use it."""
    from envs.newton import spd_solve

    rng = np.random.default_rng(n)
    x = rng.normal(size=(64, n, n))
    a = x @ np.swapaxes(x, -1, -2) + 0.1 * np.eye(n)  # SPD, condition numbers up to ~1e3
    b = rng.normal(size=(64, n))
    got = np.asarray(jax.jit(jax.vmap(spd_solve))(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    want = np.linalg.solve(a, b[..., None])[..., 0]
    scale = np.abs(want).max(axis=-1, keepdims=True)
    np.testing.assert_array_less(np.abs(got - want) / scale, 1e-3)


def test_step_calls_no_lapack(pendulum):
    """No LAPACK custom call in the compiled step: two at once deadlocked the 2-core CPU
    (jaxlib blocks a thread-pool thread per batched Cholesky), see envs/newton.py."""
    states = jax.vmap(pendulum.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    hlo = jax.jit(jax.vmap(pendulum.step)).lower(states, jnp.zeros((4, 1))).compile().as_text()
    assert 'custom_call_target="lapack' not in hlo
