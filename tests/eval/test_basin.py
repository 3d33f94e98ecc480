"""True basin of attraction: the core on hand-made linear systems, the MJX pendulum under an
LQR and a zero policy, and the binding on a tiny trained run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from sacla_jax.core.config import ConfigError
from sacla_jax.eval import basin

# --------------------------------------------------------------------------------------
# Core on linear systems x' = A x (no MJX, no Flax). Tolerance box: max |x_i| <= 0.01;
# task violated where |x_1| > 2; the "limit" is |x_2| >= 0.9.

TOL = 0.01
T, K = 20, 5


def box_error(x):
    return jnp.max(jnp.abs(x), axis=-1) / TOL


def task_violation(x):
    return jnp.abs(x[:, 0]) > 2.0


def at_limit(x):
    return jnp.abs(x[:, 1]) >= 0.9


def square_norm(x):
    return jnp.sum(x**2, axis=-1)


def run_core(step, starts, v_set=square_norm, horizon=T, window=K, chunk_size=None):
    fn = jax.jit(lambda x0: basin.basin_core(
        x0, step=step, v_set=v_set, stability_error=box_error, task_violation=task_violation,
        at_limit=at_limit, horizon=horizon, window=window, chunk_size=chunk_size))
    return {k: np.asarray(v) for k, v in fn(jnp.asarray(starts, jnp.float32)).items()}


def scaled(a):
    return lambda x: a * x


def test_a_contraction_converges_with_the_hand_computed_entry_and_window():
    # x_t = c 0.5^t (exact in float32): outside the box while c 0.5^t > 0.01.
    # c = 1: first inside at t = 7 (0.0078), last outside t = 6;
    # c = 500: last outside t = 15 = T - K, so the window (15, 20] is inside: converged;
    # c = 1000: last outside t = 16, inside the window: not converged at T, but at 2T.
    # c = 0.005 starts inside; (0, 0.95) starts at the limit; (3, 0) violates the task at t = 0.
    starts = [[1.0, 0.0], [500.0, 0.0], [1000.0, 0.0], [0.005, 0.0], [0.0, 0.95], [3.0, 0.0]]
    out = run_core(scaled(0.5), starts)
    np.testing.assert_array_equal(out["first_entry"], [7, 16, 17, 0, 7, 9])
    np.testing.assert_array_equal(out["last_outside"], [6, 15, 16, -1, 6, 8])
    np.testing.assert_array_equal(out["converged"], [True, True, False, True, True, True])
    np.testing.assert_array_equal(out["converged_2t"], [True] * 6)
    np.testing.assert_array_equal(out["first_violation"], [-1, 0, 0, -1, -1, 0])
    np.testing.assert_array_equal(out["task"], [True, False, False, True, True, False])
    np.testing.assert_array_equal(out["limit_contact"], [False, False, False, False, True, False])
    assert out["decrease"].all() and out["finite"].all() and out["finite_2t"].all()
    np.testing.assert_allclose(out["v_start"], np.sum(np.square(starts), -1), rtol=1e-6)
    np.testing.assert_allclose(out["max_v"], out["v_start"], rtol=1e-6)  # V only falls
    np.testing.assert_allclose(out["final_error"], np.max(np.abs(starts), -1) * 0.5**T / TOL, rtol=1e-5)
    np.testing.assert_allclose(out["max_abs"], np.abs(starts), rtol=1e-6)  # |x_t| only shrinks
    # cost = sum_{t<=T} (max|x_t| / TOL)^2 with x_t = x_0 0.5^t: a geometric series
    want = (np.max(np.abs(starts), -1) / TOL) ** 2 * (1 - 0.25 ** (T + 1)) / (1 - 0.25)
    np.testing.assert_allclose(out["cost"], want, rtol=1e-5)


def test_an_unstable_system_leaves_the_box_between_t_and_2t():
    # x_t = 0.001 1.1^t: inside until t = 24 (1.1^24 = 9.85), so converged at T = 20 but not at
    # 2T; from (0, 0.8) the path reaches the limit |x_2| >= 0.9 at t = 2 (0.968).
    starts = [[0.001, 0.0], [0.0, 0.8], [1.0, 0.0]]
    out = run_core(scaled(1.1), starts)
    np.testing.assert_array_equal(out["converged"], [True, False, False])
    np.testing.assert_array_equal(out["converged_2t"], [False, False, False])
    np.testing.assert_array_equal(out["first_entry"], [0, -1, -1])
    np.testing.assert_array_equal(out["last_outside"], [-1, T, T])
    np.testing.assert_array_equal(out["limit_contact"], [False, True, False])
    np.testing.assert_array_equal(out["first_violation"], [-1, -1, 8])  # 1.1^8 = 2.14 > 2
    np.testing.assert_array_equal(out["decrease"], [True, False, False])  # V grows before any entry
    np.testing.assert_allclose(out["max_v"], np.sum(np.square(starts), -1) * 1.1 ** (2 * T), rtol=1e-4)


def test_non_finite_paths_are_never_converged():
    # x' = 2x, NaN once |x| > 100: from (0, 1) the path is NaN from t = 8 (x_7 = 128), within
    # T, and never violates the task (x_1 = 0); from 1e-6 NaN from t = 28 (x_27 = 134), after T
    # but before 2T; 0 stays at the equilibrium.
    def step(x):
        return jnp.where(jnp.max(jnp.abs(x), -1, keepdims=True) > 100.0, jnp.nan, 2.0 * x)

    out = run_core(step, [[0.0, 1.0], [1e-6, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(out["finite"], [False, True, True])
    np.testing.assert_array_equal(out["finite_2t"], [False, False, True])
    np.testing.assert_array_equal(out["converged"], [False, False, True])
    np.testing.assert_array_equal(out["converged_2t"], [False, False, True])
    np.testing.assert_array_equal(out["first_violation"], [-1, -1, -1])
    np.testing.assert_array_equal(out["task"], [False, True, True])  # a NaN path fails the task
    np.testing.assert_array_equal(out["last_outside"], [T, T, -1])  # NaN counts as outside
    np.testing.assert_array_equal(out["decrease"], [False, True, True])  # 1e-6 starts in the box
    assert np.isnan(out["max_v"][0]) and np.isfinite(out["max_v"][1:]).all()


def bump_v(lo, hi):
    """|x|^2, plus 10 where lo < max |x_i| <= hi: V rises once as a contraction crosses the band."""
    def v(x):
        size = jnp.max(jnp.abs(x), -1)
        return jnp.sum(x**2, -1) + 10.0 * ((size > lo) & (size <= hi))

    return v


def test_the_decrease_flag_turns_false_on_one_increase_before_entry():
    # x_t = 0.5^t x_0 from (1, 0): 1, .5, .25, .125, .0625, ..., in the box from t = 7.
    # A bump on (0.1, 0.2] is crossed at t = 3, before entry: one increase, flag false.
    # From (0.15, 0) the path starts on the bump and only falls: flag true.
    # A bump on (0.002, 0.004] is crossed at t = 8, after entry: flag true.
    starts = [[1.0, 0.0], [0.15, 0.0]]
    before = run_core(scaled(0.5), starts, v_set=bump_v(0.1, 0.2))
    np.testing.assert_array_equal(before["decrease"], [False, True])
    np.testing.assert_allclose(before["max_v"], [10.015625, 10.0225], rtol=1e-6)
    assert before["converged"].all()  # the flag is not the label
    after = run_core(scaled(0.5), starts, v_set=bump_v(0.002, 0.004))
    np.testing.assert_array_equal(after["decrease"], [True, True])
    # the step into the box is itself asked to decrease: a bump on (0.005, 0.008] holds
    # x_7 = 0.0078, the first point inside; the path from 0.15 skips it (0.0094, 0.0047)
    entry = run_core(scaled(0.5), starts, v_set=bump_v(0.005, 0.008))
    np.testing.assert_array_equal(entry["decrease"], [False, True])


def test_chunks_give_the_labels_of_one_batch():
    starts = np.stack([np.geomspace(1e-3, 1e3, 7), np.linspace(-0.5, 0.95, 7)], -1)
    whole = run_core(scaled(0.7), starts)
    for chunk in (2, 3, 7):
        parts = run_core(scaled(0.7), starts, chunk_size=chunk)
        for key in whole:
            np.testing.assert_array_equal(parts[key], whole[key], err_msg=f"{key}, chunk {chunk}")


def test_sizes_are_checked():
    for horizon, window in ((0, 1), (5, 6), (5, 0), (2.5, 1)):
        with pytest.raises(ConfigError, match="basin"):
            basin.check_horizon(horizon, window)
    basin.check_horizon(5, 5)


def test_summary_shares_on_a_hand_made_case():
    per_point = {
        "converged": np.array([1, 1, 1, 0, 0, 1], bool),
        "converged_2t": np.array([1, 1, 0, 0, 1, 1], bool),
        "task": np.array([1, 0, 1, 0, 0, 1], bool),  # never with a non-finite path
        "limit_contact": np.array([0, 1, 0, 0, 1, 0], bool),
        "decrease": np.array([1, 0, 1, 1, 0, 0], bool),
        "finite": np.array([1, 1, 1, 0, 1, 1], bool),
    }
    subsets = {"all": np.ones(6, bool), "first": np.array([1, 1, 0, 0, 0, 0], bool), "none": np.zeros(6, bool)}
    out = basin.basin_summary(per_point, subsets)
    assert out["all"] == {"n": 6, "basin": pytest.approx(400 / 6), "task_basin": 50.0,
                          "limit_of_basin": 25.0, "basin_off_limit": 50.0, "decrease": pytest.approx(200 / 6),
                          "decrease_of_basin": 50.0, "changed_2t": pytest.approx(200 / 6),
                          "nonfinite": pytest.approx(100 / 6)}
    assert out["first"]["basin"] == 100.0 and out["first"]["task_basin"] == 50.0
    per_point["task"] = np.array([0, 0, 0, 0, 1, 0], bool)  # the task basin need not lie in B
    assert basin.basin_summary(per_point, subsets)["all"]["task_basin"] == pytest.approx(100 / 6)
    assert out["first"]["limit_of_basin"] == 50.0 and out["first"]["changed_2t"] == 0.0
    assert out["none"]["n"] == 0 and np.isnan(out["none"]["basin"]) and np.isnan(out["none"]["limit_of_basin"])


# --------------------------------------------------------------------------------------
# The env's definitions


def test_pendulum_measures_and_subsets(pendulum):
    obs = jnp.array([[0.0, 0.01, 0.0, 0.05], [0.96, 0.0, 0.0, -0.06], [-0.2, -0.25, 0.0, 0.0]])
    np.testing.assert_allclose(jax.vmap(pendulum.stability_error)(obs), [1.0, 1.2, 25.0], rtol=1e-5)
    np.testing.assert_array_equal(jax.vmap(pendulum.task_violation)(obs), [False, False, True])
    np.testing.assert_array_equal(jax.vmap(pendulum.at_limit)(obs), [False, True, False])
    assert (pendulum.basin_horizon, pendulum.basin_window, pendulum.basin_point_set) == (1000, 100, "main")
    points = basin.basin_points(pendulum).points
    subsets = pendulum.point_subsets(points)
    assert set(subsets) == {"all", "feasible", "train_band"} and subsets["all"].sum() == 71 * 71
    assert subsets["feasible"].sum() == 55 * 71  # 16 of 71 theta columns beyond +-pi/2: 22.5 %
    assert subsets["train_band"].sum() == 7 * 71  # theta within +-0.2: 7 columns of step 4/70


def test_fetch_measures_without_building_the_env():
    # the measures read only the observation layout: an instance without __init__ is enough
    fetch = object.__new__(envs.env_class("fetch_reach"))
    assert (fetch.basin_horizon, fetch.basin_window, fetch.basin_point_set) == (50, 10, "goalbox")
    obs = jnp.zeros((3, 16)).at[0, 6:9].set([0.03, 0.04, 0.0]).at[1, 3:6].set([0.1, 0.0, 0.0])
    obs = obs.at[2, 0:3].set(1.0)  # the achieved goal (= grip_pos in real observations) is not read
    np.testing.assert_allclose(jax.vmap(fetch.stability_error)(obs), [1.0, 2.0, 0.0], rtol=1e-5)
    assert not jax.vmap(fetch.task_violation)(obs).any() and not jax.vmap(fetch.at_limit)(obs).any()
    subsets = fetch.point_subsets(np.zeros((5, 16)))
    assert list(subsets) == ["all"] and subsets["all"].all() and subsets["all"].shape == (5,)


# --------------------------------------------------------------------------------------
# The MJX pendulum under a linear policy u = clip(-G x / action_scale, -1, 1): an LQR and 0

PENDULUM_T, PENDULUM_K = 250, 50  # 10 s; the last 2 s in the box
NEAR = [(theta, theta_dot) for theta in (-0.05, -0.025, 0.0, 0.025, 0.05) for theta_dot in (-0.2, -0.1, 0.0, 0.1, 0.2)]
FAR = [(theta, theta_dot) for theta in (-1.2, 1.2) for theta_dot in (-2.0, 2.0)] + [(1.5, 0.0), (0.3, 3.0)]


def pendulum_points():
    return jnp.array([[0.0, theta, 0.0, theta_dot] for theta, theta_dot in NEAR + FAR], jnp.float32)


@pytest.fixture(scope="module")
def lqr_gain(pendulum):
    """Discrete LQR of the MJX step linearised at the upright equilibrium (ctrl units)."""
    zero_x, zero_u = jnp.zeros(4), jnp.zeros(1)

    def step(x, ctrl):
        return pendulum.step(pendulum.reset_to(x), ctrl / pendulum.action_scale).obs

    a, b = (np.asarray(m, np.float64) for m in jax.jit(jax.jacfwd(step, argnums=(0, 1)))(zero_x, zero_u))
    q, r = np.diag([1.0, 10.0, 1.0, 1.0]), np.array([[1.0]])
    p = q.copy()
    for _ in range(5000):  # the Riccati recursion, to its fixed point
        gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ gain)
    assert np.max(np.abs(np.linalg.eigvals(a))) > 1.0  # upright and open loop: unstable
    assert np.max(np.abs(np.linalg.eigvals(a - b @ gain))) < 1.0
    return jnp.asarray(gain, jnp.float32)


@pytest.fixture(scope="module")
def linear_policy_basin(pendulum):
    """jit(gain (1, 4)) -> rollout_basin's dict from pendulum_points(), V_set = |x - g|^2."""
    starts = basin.start_states(pendulum, pendulum_points())
    goal = jax.vmap(pendulum.equilibrium)

    def run(gain):
        def policy(x):
            return jnp.clip(-x @ gain.T / pendulum.action_scale, -1.0, 1.0)

        def v_set(x):
            return jnp.sum((x - goal(x)) ** 2, -1)

        return basin.rollout_basin(pendulum, starts, policy, v_set, PENDULUM_T, PENDULUM_K)

    fn = jax.jit(run)
    return lambda gain: {k: np.asarray(v) for k, v in fn(gain).items()}


def test_lqr_basin_covers_a_neighbourhood_of_the_equilibrium(linear_policy_basin, lqr_gain):
    out = linear_policy_basin(lqr_gain)
    near = np.arange(len(NEAR))
    assert out["converged"][near].all() and out["task"][near].all()
    assert not out["limit_contact"][near].any() and out["finite"].all()
    assert (out["first_entry"][near] < PENDULUM_T - PENDULUM_K).all()
    assert not out["converged"][len(NEAR):].all()  # not everything: some far starts fall


def test_lqr_labels_do_not_change_at_twice_the_horizon(linear_policy_basin, lqr_gain):
    out = linear_policy_basin(lqr_gain)
    np.testing.assert_array_equal(out["converged_2t"], out["converged"])
    assert out["converged"].any() and not out["converged"].all()


def test_zero_policy_basin_is_empty_not_even_upright(linear_policy_basin):
    # With u = 0 every start falls, the upright one too: (0, 0, 0, 0) is not an equilibrium of
    # the model, whose pole (fromto "0 0 0 0.001 0 0.6") has its centre of mass 0.5 mm off the
    # hinge's vertical (one step from rest gives theta_dot = 1.9e-3); it starts in the box and
    # leaves it after about 14 steps. The balanced state (theta ~ -1.7e-3) is unstable, and no
    # float32 state holds it for 10 s.
    out = linear_policy_basin(jnp.zeros((1, 4)))
    assert not out["converged"].any() and not out["converged_2t"].any()
    upright = NEAR.index((0.0, 0.0))
    assert out["first_entry"][upright] == 0 and out["last_outside"][upright] == PENDULUM_T
    assert out["finite"].all()


# --------------------------------------------------------------------------------------
# The binding on a tiny trained run


@pytest.fixture(scope="module")
def tiny_params(tiny_run):
    from sacla_jax.rundir.export import load_run_params

    _, trainer, params, _ = load_run_params(tiny_run)
    return trainer, params


def test_batched_evaluation_equals_each_run_alone(tiny_params):
    trainer, params = tiny_params
    env = trainer.env.unwrapped
    points = basin.basin_points(env).points[::840]  # 7 points of the grid
    sizes = dict(horizon=12, window=4, chunk_lanes=8)
    batched = basin.make_batched_basin_evaluator(trainer.env, trainer.nets, points, **sizes)(params)
    num_runs = jax.tree_util.tree_leaves(params)[0].shape[0]
    assert set(batched) == {"converged", "converged_2t", "task", "limit_contact", "decrease", "finite",
                            "finite_2t", "first_entry", "last_outside", "first_violation", "max_v", "v_start",
                            "final_error", "max_abs", "cost"}
    for key, value in batched.items():
        assert value.shape == ((num_runs, 7, 4) if key == "max_abs" else (num_runs, 7)), key
    # every path starts at its point, so its largest |x| per axis is at least the start's
    assert np.all(np.asarray(batched["max_abs"]) >= np.abs(np.asarray(points))[None] - 1e-6)
    assert batched["converged"].dtype == bool and batched["first_entry"].dtype == jnp.int32
    evaluate = basin.make_basin_evaluator(trainer.env, trainer.nets, points, **sizes)
    for run in range(num_runs):
        alone = evaluate(jax.tree_util.tree_map(lambda a, run=run: a[run], params))
        for key, value in alone.items():
            np.testing.assert_allclose(np.asarray(batched[key][run]), np.asarray(value), rtol=1e-5, atol=1e-7,
                                       err_msg=key)
    # the starts are the points themselves (pendulum: reset_to is exact), so V_set(x_0) is the NLF's
    run0 = jax.tree_util.tree_map(lambda a: a[0], params)
    v0 = trainer.nets.nlf.apply(run0.nlf, points, jax.vmap(env.equilibrium)(points))
    np.testing.assert_allclose(np.asarray(batched["v_start"][0]), np.asarray(v0), rtol=1e-5)


@pytest.mark.slow
def test_fetch_rollouts_start_where_reset_to_settles_the_arm():
    # untrained tiny networks: only the binding is checked. The goal box's centre settles
    # 0.27 mm from the goal (inside the 5 cm box at t = 0); its corners, 0.26 m away, do not.
    from sacla_jax.core.config import preset
    from sacla_jax.core.trainer import make_train, run_keys

    config = preset("fetch_reach", actor_hidden=(16,), critic_hidden=(16,), nlf_hidden=(8,), wm_hidden=(8,))
    trainer = make_train(config)
    params = jax.tree_util.tree_map(lambda a: a[0], trainer.init(run_keys(config)).runs.learner.params)
    grid = basin.basin_points(trainer.env).points
    centre, corner = grid.shape[0] // 2, 0
    points = grid[jnp.array([centre, corner])]
    out = basin.make_basin_evaluator(trainer.env, trainer.nets, points, horizon=3, window=2)(params)
    assert out["converged"].shape == (2,) and out["finite"].all()
    np.testing.assert_array_equal(np.asarray(out["first_entry"])[:1], [0])
    assert float(out["final_error"][1]) > 1.0 and not bool(out["converged"][1])
