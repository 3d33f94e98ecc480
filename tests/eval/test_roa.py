"""ROA evaluation: analytic cases for the core, the grids, and the CLI on a tiny real run."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from sacla_jax.core.config import ConfigError
from sacla_jax.eval import roa

# --------------------------------------------------------------------------------------
# Core on hand-made systems (no MJX, no Flax)


def box_grid(n, half=1.0):
    ax = jnp.linspace(-half, half, n)
    a, b = jnp.meshgrid(ax, ax, indexing="ij")
    return jnp.stack([a.ravel(), b.ravel()], -1)


def quadratic_v(x, g):
    return jnp.sum((x - g) ** 2, -1)


def zero_goal(x):
    return jnp.zeros_like(x)


# x' = x + u, u = K x with K = diag(-0.5, 1): x' = diag(0.5, 2) x. With V = |x|^2,
# LV = -0.75 x1^2 + 3 x2^2 < 0  <=>  |x2| < 0.5 |x1|: a quarter of the square's area.
K_GAIN = jnp.array([-0.5, 1.0])


def linear_policy(x):
    return x * K_GAIN


def linear_step(x, u):
    return x + u


def exact_wm(x, u):
    return linear_step(x, u), jnp.full_like(x, -20.0)


def run_core(points, estimators=roa.ESTIMATORS, wm=exact_wm, step=linear_step, policy=linear_policy, **kw):
    return roa.roa_core(
        points,
        jax.random.PRNGKey(0),
        policy=policy,
        v_fn=quadratic_v,
        goal_fn=zero_goal,
        wm=wm,
        true_step=step,
        estimators=estimators,
        **kw,
    )


def test_linear_system_gives_the_analytic_share():
    points = box_grid(200)  # even: no point on the boundary |x2| = 0.5 |x1|
    out = run_core(points, estimators=("true",))
    x = np.asarray(points)
    exact = 100.0 * np.mean(-0.75 * x[:, 0] ** 2 + 3 * x[:, 1] ** 2 < 0)
    assert float(out["roa_true"]) == pytest.approx(exact, abs=1e-4)
    assert float(out["roa_true"]) == pytest.approx(25.0, abs=1.0)  # area fraction k/2, k = 0.5
    np.testing.assert_allclose(out["lie_true"], -0.75 * x[:, 0] ** 2 + 3 * x[:, 1] ** 2, atol=1e-5)


def test_three_estimators_agree_when_the_wm_is_exact():
    out = run_core(box_grid(60), num_samples=8)
    for name in ("wm_sample", "wm_mean"):
        np.testing.assert_allclose(out[f"lie_{name}"], out["lie_true"], atol=1e-5)
        assert float(out[f"roa_{name}"]) == float(out["roa_true"])
    assert out["v"].shape == (3600,) and out["action"].shape == (3600, 2)


def test_a_biased_or_noisy_wm_disagrees_with_the_truth():
    biased = lambda x, u: (linear_step(x, u) * 0.1, jnp.full_like(x, -20.0))  # everything contracts
    out = run_core(box_grid(60), wm=biased)
    assert float(out["roa_wm_mean"]) > 99.0 and float(out["roa_true"]) < 30.0
    noisy = lambda x, u: (linear_step(x, u), jnp.full_like(x, 1.0))  # std e: E V(x~') = V(mu) + 2 e^2
    out = run_core(box_grid(60), wm=noisy, num_samples=64)
    assert float(out["roa_wm_sample"]) < float(out["roa_wm_mean"]) - 10.0


def test_sublevel_share_on_a_hand_made_case():
    v = jnp.array([1.0, 2.0, 3.0, 4.0, 5.0])
    share, level = roa.sublevel_share(v, jnp.array([-1.0, -1.0, 0.5, -1.0, -1.0]))
    assert float(level) == 3.0 and float(share) == pytest.approx(40.0)
    share, level = roa.sublevel_share(v, jnp.array([-1.0, jnp.nan, -1.0, -1.0, -1.0]))  # NaN: bad
    assert float(level) == 2.0 and float(share) == pytest.approx(20.0)
    share, level = roa.sublevel_share(v, -jnp.ones(5))
    assert math.isinf(float(level)) and float(share) == pytest.approx(100.0)
    share, _ = roa.sublevel_share(v, jnp.array([0.0, -1, 1, -1, -1]), jnp.array([True, 0, 0, 0, 0]))
    assert float(share) == pytest.approx(40.0)  # the equilibrium (V=1, LV=0) is left out


def test_sublevel_on_a_system_whose_roa_is_the_unit_disc():
    # x' = |x|^2 x: V = |x|^2 decreases exactly inside the unit disc; in [-2, 2]^2 that is
    # pi / 16 of the box. The grid (odd) holds the origin, where LV = 0: it must be left out.
    points = box_grid(201, 2.0)
    policy = lambda x: jnp.zeros_like(x)
    step = lambda x, u: jnp.sum(x**2, -1, keepdims=True) * x
    out = run_core(points, estimators=("true",), step=step, policy=policy)
    disc = 100.0 * np.mean(np.sum(np.asarray(points) ** 2, -1) < 1.0)
    assert float(out["sublevel_true"]) == pytest.approx(disc, abs=1e-4)
    assert float(out["sublevel_true"]) == pytest.approx(100 * math.pi / 16, abs=0.5)
    assert float(out["level_true"]) == pytest.approx(1.0, abs=0.03)
    kept = run_core(points, estimators=("true",), step=step, policy=policy, eq_tol=-1.0)
    assert float(kept["sublevel_true"]) == 0.0  # with the origin counted, nothing is certified


def test_true_sublevel_leaves_out_the_point_that_starts_at_the_equilibrium():
    # The simulator cannot be set exactly (Fetch): here every point starts 0.02 short in x1,
    # so grid point (0.02, 0) starts at the origin, where LV = 0. That start, not the grid
    # point (0, 0), is the equilibrium to leave out; then the disc is certified again.
    points = box_grid(201, 2.0)
    offset = points[101 * 201 + 100]  # the grid's own (0.02, 0): that point starts at exactly 0
    np.testing.assert_allclose(offset, [0.02, 0.0], atol=1e-6)
    disc_step = lambda x: jnp.sum(x**2, -1, keepdims=True) * x

    def transition(x):
        return x - offset, disc_step(x - offset)

    out = roa.roa_core(points, jax.random.PRNGKey(0), policy=lambda x: jnp.zeros_like(x), v_fn=quadratic_v,
                       goal_fn=zero_goal, true_transition=transition, estimators=("true",))
    starts = np.asarray(points) - np.asarray(offset)
    disc = 100.0 * np.mean(np.sum(starts**2, -1) < 1.0)
    assert float(out["sublevel_true"]) == pytest.approx(disc, abs=1e-4)
    assert float(out["sublevel_true"]) == pytest.approx(100 * math.pi / 16, abs=0.5)


def test_core_is_vmappable_over_parameters():
    def evaluate(gain, key):
        return roa.roa_core(box_grid(20), key, policy=lambda x: x * gain, v_fn=quadratic_v,
                            goal_fn=zero_goal, wm=exact_wm, true_step=linear_step)

    gains = jnp.array([[-0.5, 1.0], [-0.5, -0.5]])  # the second contracts everywhere
    out = jax.vmap(evaluate)(gains, jax.random.split(jax.random.PRNGKey(1), 2))
    assert out["roa_true"].shape == (2,)
    assert float(out["roa_true"][1]) == 100.0 and float(out["roa_true"][0]) < 40.0


def test_unknown_estimator_is_rejected():
    with pytest.raises(ConfigError, match="estimators"):
        roa.check_estimators("wm_sample,magic")
    assert roa.check_estimators(" true, wm_mean ") == ("true", "wm_mean")


# --------------------------------------------------------------------------------------
# Grids


def test_pendulum_grid_shape_and_bounds(pendulum):
    sets = roa.point_sets(pendulum)
    assert list(sets) == ["main"] and sets["main"].box == 2.0 and sets["main"].suffix == ""
    pts = np.asarray(sets["main"].points)
    assert pts.shape == (71 * 71, 4)
    for col in (1, 3):
        assert pts[:, col].min() == pytest.approx(-2.0) and pts[:, col].max() == pytest.approx(2.0)
        assert len(np.unique(pts[:, col])) == 71
    assert np.all(pts[:, [0, 2]] == 0.0)
    small = np.asarray(roa.point_sets(pendulum, box=0.5, points_per_axis=5)["main"].points)
    assert small.shape == (25, 4) and np.abs(small).max() == pytest.approx(0.5)


@pytest.mark.parametrize(
    "box, n, flag", [(0.0, 5, "box"), (-1.0, 5, "box"), (float("nan"), 5, "box"), (1.0, 1, "points"),
                     (1.0, 0, "points"), (1.0, 2.5, "points")]
)
def test_grid_rejects_nonsense(pendulum, box, n, flag):
    with pytest.raises(ConfigError, match=flag):
        roa.point_sets(pendulum, box=box, points_per_axis=n)


@pytest.mark.slow
def test_fetch_grids():
    env = envs.make("fetch_reach")
    sets = roa.point_sets(env)
    goal = np.asarray(env.initial_gripper_xpos)
    assert list(sets) == ["main", "goalbox"] and sets["goalbox"].suffix == "_goalbox"
    for name, half in (("main", 2.0), ("goalbox", 0.15)):
        box, pts = sets[name].box, np.asarray(sets[name].points)
        np.testing.assert_allclose(sets[name].goal, goal, atol=1e-6)
        assert box == half and pts.shape == (17**3, 16)
        np.testing.assert_allclose(pts[:, 3:6], np.broadcast_to(goal, (17**3, 3)), atol=1e-6)
        off = pts[:, 6:9] - goal
        assert np.abs(off).max() == pytest.approx(half, rel=1e-5)
        np.testing.assert_array_equal(pts[:, 0:3], pts[:, 6:9])
        assert np.all(pts[:, 11:] == 0.0)


# --------------------------------------------------------------------------------------
# On a tiny real run: CLI evaluate, the in-training evaluation, and the true estimator


@pytest.fixture(scope="module")
def evaluated(tiny_run, tmp_path_factory):
    """A copy of tiny_run, evaluated (tiny_run itself stays as trained for other files)."""
    import shutil

    from sacla_jax.cli import main

    run = tmp_path_factory.mktemp("evaluated") / "tiny"
    shutil.copytree(tiny_run, run)
    rc = main(["evaluate", str(run), "--surface-steps", "6", "--surface-samples", "8"])
    assert rc == 0
    return run


def test_cli_evaluate_writes_roa_json(evaluated, capsys):
    result = json.loads((evaluated / "roa.json").read_text())
    assert result["env"] == "pendulum" and result["step"] == 300
    assert result["wm_draws"] == "key folded with the run's seed (roa.run_eval_keys)"
    assert result["point_sets"]["main"] == {"box": 2.0, "points_per_axis": 71, "n": 5041}
    assert result["eq_radius"] == roa.EQ_TOL
    keys = ["roa_wm_sample", "roa_wm_mean", "roa_true", "sublevel_true"]
    assert [r["method"] for r in result["runs"]] == ["sac", "sac", "sacla:0.5", "sacla:0.5"]
    for row in result["runs"]:
        for key in keys:
            assert 0.0 <= row[key] <= 100.0
    for method in ("sac", "sacla:0.5"):
        entry = result["methods"][method]
        assert entry["seeds"] == [0, 1]
        vals = [r["roa_true"] for r in result["runs"] if r["method"] == method]
        assert entry["roa_true"]["mean"] == pytest.approx(np.mean(vals))
        assert entry["roa_true"]["std"] == pytest.approx(np.std(vals, ddof=1))
        for key in keys:
            assert set(entry[key]) == {"mean", "std"}
    data = np.load(evaluated / "roa_points.npz")
    assert data["points"].shape == (5041, 4)
    for name in ("lie_wm_sample", "lie_wm_mean", "lie_true", "v"):
        assert data[name].shape == (4, 5041)
    lie = data["lie_true"]
    for r, row in enumerate(result["runs"]):
        assert row["roa_true"] == pytest.approx(100 * np.mean(lie[r] < 0), abs=1e-3)
        v = data["v"][r].astype(np.float64)
        assert row["v_spread"] == pytest.approx((v.max() - v.min()) / np.median(v), rel=1e-5)
        assert row["undecided_true"] == pytest.approx(100 * np.mean(~np.isfinite(lie[r]) | (lie[r] == 0)))
        finite = lie[r][np.isfinite(lie[r])]
        tiny = 100 * np.mean(np.abs(finite) < roa.TINY_LV * np.median(data["v"][r][np.isfinite(data["v"][r])]))
        assert row["tiny_lv_true"] == pytest.approx(tiny, abs=1e-6)
    assert data["surface_v_samples"].shape == (2, 6, 8)
    assert list(data["surface_method"]) == ["sac", "sacla:0.5"]


def test_training_eval_matches_the_cli(evaluated):
    # WM estimators only: the true one costs another ~30 s MJX compile on this CPU; its
    # code path is the CLI's, checked against C MuJoCo below.
    from sacla_jax.rundir.export import load_run_state

    config, trainer, state, _ = load_run_state(evaluated)
    params = state.runs.learner.params
    f = roa.make_training_eval(config, trainer.env, trainer.nets, estimators=("wm_sample", "wm_mean"))
    out = jax.device_get(f(params, jax.random.PRNGKey(0)))
    assert set(out) == {"roa_wm_sample", "roa_wm_mean", "sublevel_wm_sample", "sublevel_wm_mean"}
    result = json.loads((evaluated / "roa.json").read_text())
    assert out["roa_wm_mean"].shape == (4,)
    for r, row in enumerate(result["runs"]):
        # deterministic estimator: the same numbers as the CLI on the same grid
        assert float(out["roa_wm_mean"][r]) == pytest.approx(row["roa_wm_mean"], abs=1e-3)
        assert float(out["sublevel_wm_mean"][r]) == pytest.approx(row["sublevel_wm_mean"], abs=1e-3)
        # and the WM-sample draws are keyed the same way (by the key and the run's seed)
        assert float(out["roa_wm_sample"][r]) == pytest.approx(row["roa_wm_sample"], abs=1e-3)


def test_a_runs_wm_draws_depend_on_its_seed_not_on_the_runs_beside_it(evaluated):
    # Run 3 (sacla:0.5, seed 1) evaluated alone, as a program of seed 1 only would (e.g. a
    # part of a merged grid), gets the per-point WM-sample Lie derivatives of the 4-run
    # evaluation; another seed's key gives other draws.
    from sacla_jax.rundir.export import load_run_state

    _, trainer, state, _ = load_run_state(evaluated)
    data = np.load(evaluated / "roa_points.npz")
    alone = jax.tree_util.tree_map(lambda x: x[3:4], state.runs.learner.params)
    fn = roa.make_batched_evaluator(trainer.env, trainer.nets, data["points"], estimators=("wm_sample",))
    key = jax.random.fold_in(jax.random.PRNGKey(0), 0)  # the CLI's key of the main point set
    lie = np.asarray(fn(alone, roa.run_eval_keys(key, [1], 1))["lie_wm_sample"][0])
    np.testing.assert_allclose(lie, data["lie_wm_sample"][3], rtol=1e-5, atol=1e-7)
    other = np.asarray(fn(alone, roa.run_eval_keys(key, [0], 1))["lie_wm_sample"][0])
    assert np.abs(other - lie).max() > 1e-4
    assert roa.run_eval_keys(key, [0, 1], 4).shape == (4, 2)  # padding runs repeat the last seed


def test_true_estimator_against_c_mujoco(evaluated, pendulum):
    """The true LV of run 2 at a few grid points, by hand: set the state in C MuJoCo, apply
    the deterministic action tanh(mean) (x3), two RK4 steps, V(x') - V(x)."""
    import mujoco

    from sacla_jax.core.networks import deterministic_action
    from sacla_jax.rundir.export import load_run_state

    _, trainer, state, _ = load_run_state(evaluated)
    run = jax.tree_util.tree_map(lambda x: x[2], state.runs.learner.params)
    nets = trainer.nets
    data = np.load(evaluated / "roa_points.npz")
    m = pendulum.mj_model
    d = mujoco.MjData(m)
    for i in (0, 1234, 2520, 3333, 5040):
        x = data["points"][i]
        d.qpos[:], d.qvel[:] = x[:2], x[2:]
        u = np.asarray(deterministic_action(nets.actor.apply(run.actor, jnp.asarray(x))))
        d.ctrl[:] = 3.0 * u
        mujoco.mj_step(m, d, nstep=2)
        x1 = np.concatenate([d.qpos, d.qvel]).astype(np.float32)
        g = pendulum.equilibrium(jnp.asarray(x))
        lie = nets.nlf.apply(run.nlf, jnp.asarray(x1), g) - nets.nlf.apply(run.nlf, jnp.asarray(x), g)
        assert float(lie) == pytest.approx(float(data["lie_true"][2, i]), rel=1e-3, abs=1e-5)


def test_evaluate_a_run_brought_back_as_an_export(evaluated, tmp_path, capsys):
    # A run trained on another machine comes back as its small files and export/ (no
    # checkpoints, which hold the buffers): evaluate gives the numbers of the checkpoint.
    import shutil

    from sacla_jax.cli import main
    from sacla_jax.rundir.export import export_run

    run = tmp_path / "brought_back"
    run.mkdir()
    for name in ("config.json", "runs.json", "metrics.jsonl"):
        shutil.copy(evaluated / name, run / name)
    export_run(evaluated, run / "export")
    args = ["--estimators", "wm_sample,wm_mean", "--surface-steps", "6", "--surface-samples", "8"]
    assert main(["evaluate", str(run), "--checkpoint", "150"] + args) == 2
    assert "have: 300" in capsys.readouterr().err
    assert main(["evaluate", str(run), *args]) == 0
    ours, theirs = (json.loads((d / "roa.json").read_text()) for d in (run, evaluated))
    assert ours["step"] == theirs["step"] == 300
    for a, b in zip(ours["runs"], theirs["runs"], strict=True):
        for key in ("roa_wm_sample", "roa_wm_mean", "sublevel_wm_mean", "v_spread"):
            assert a[key] == pytest.approx(b[key], abs=1e-6), key
    other = json.loads((run / "config.json").read_text())
    other["seeds"] = 3
    (run / "config.json").write_text(json.dumps(other))
    assert main(["evaluate", str(run), *args]) == 2
    assert "another run's export" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--points", "0"], "--points"),
        (["--points", "-3"], "--points"),
        (["--points", "1"], "--points"),
        (["--box", "0"], "--box"),
        (["--box", "-2"], "--box"),
        (["--box", "nan"], "--box"),
        (["--estimators", "wm_sample,oracle"], "--estimators"),
        (["--estimators", ","], "--estimators"),
        (["--checkpoint", "999"], "--checkpoint"),
        (["--samples", "0"], "--samples"),
        (["--eq-radius", "-1"], "--eq-radius"),
        (["--eq-radius", "nan"], "--eq-radius"),
    ],
)
def test_cli_rejects_nonsense(tiny_run, capsys, argv, flag):
    from sacla_jax.cli import main

    assert main(["evaluate", str(tiny_run), *argv]) == 2
    err = capsys.readouterr().err
    assert flag in err and "error" in err


def test_cli_rejects_a_folder_that_is_not_a_run(tmp_path, capsys):
    from sacla_jax.cli import main

    assert main(["evaluate", str(tmp_path)]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_cli_plot_on_the_evaluated_run(evaluated, tmp_path, capsys):
    from sacla_jax.cli import main
    from sacla_jax.rundir.files import file_sha256

    # evaluate named its npz in roa.json, so plot knows the pair is one evaluation's
    roa = json.loads((evaluated / "roa.json").read_text())
    assert roa["points_sha256"] == file_sha256(evaluated / "roa_points.npz")
    assert main(["plot", str(evaluated), "--out", str(tmp_path / "figs")]) == 0
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert "fig2_pendulum_phase.png" in names
    assert "fig5_lie_wm_sample_vs_true.png" in names
    assert "fig4_value_surface_sacla_0.5.png" in names
    for p in (tmp_path / "figs").iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 2000


def test_flatness_flags_a_constant_v_and_counts_undecided_points():
    from sacla_jax.eval.roa import FLAT_V_SPREAD, flatness

    x = np.linspace(-2, 2, 101)
    quadratic = x**2 + 1e-3
    lie_quadratic = -0.1 * quadratic  # decreasing everywhere
    out = flatness(quadratic, {"true": lie_quadratic})
    assert out["v_spread"] == pytest.approx((4 + 1e-3 - 1e-3) / np.median(quadratic))
    assert out["v_spread"] > FLAT_V_SPREAD and out["undecided_true"] == 0.0

    constant = np.full(101, 1e-3, np.float32) + np.float32(1e-9) * np.arange(101, dtype=np.float32)
    lie = np.zeros(101, np.float32)
    lie[:10] = -1e-9
    lie[10] = np.nan
    out = flatness(constant, {"true": lie, "wm_mean": -np.ones(101)})
    assert out["v_spread"] < FLAT_V_SPREAD
    assert out["undecided_true"] == pytest.approx(100 * 91 / 101)  # 90 zeros and one NaN
    assert out["undecided_wm_mean"] == 0.0


def test_tiny_lv_share_counts_rounding_level_signs_against_the_median_v():
    from sacla_jax.eval.roa import TINY_LV, flatness

    v = np.linspace(1.0, 3.0, 101)  # median 2
    lie = np.full(101, -1.0)
    lie[:30] = -0.99 * TINY_LV * 2.0  # just below the tolerance: tiny
    lie[30:40] = 1.01 * TINY_LV * 2.0  # just above: not tiny
    lie[40] = np.inf  # not finite: left out of the share
    out = flatness(v, {"true": lie, "wm_mean": np.zeros(101)})
    assert out["tiny_lv_true"] == pytest.approx(100 * 30 / 100)
    assert out["tiny_lv_wm_mean"] == 100.0 and out["undecided_wm_mean"] == 100.0


def test_reach_summary_counts_unreached_and_failed_setups():
    from sacla_jax.eval.roa import REACH_TOL, reach_summary

    err = np.array([0.0, 0.01, REACH_TOL * 0.99, 0.5, 2.0, np.nan, np.inf, np.nan])
    out = reach_summary(err)
    assert out["setup_failed"] == pytest.approx(100 * 3 / 8)
    assert out["unreached"] == pytest.approx(100 * 5 / 8)  # 0.5, 2.0 and the 3 failed setups
    assert out["reach_error_max"] == 2.0
    assert out["reach_error_median"] == pytest.approx(np.median([0.0, 0.01, REACH_TOL * 0.99, 0.5, 2.0]))
    assert reach_summary(np.zeros(4)) == {"reach_error_median": 0.0, "reach_error_max": 0.0, "unreached": 0.0,
                                          "setup_failed": 0.0}


def test_cli_eq_radius_reaches_the_sublevel_estimate_written_beside_runs_own(tiny_run, tmp_path, capsys):
    # A radius wider than the box leaves every point out of the condition: nothing can
    # bound {V < c}, so the whole grid is inside it, whatever the trained V and policy.
    # Written with --out, it leaves RUN's own evaluation (the default radius) as it was.
    import shutil

    from sacla_jax.cli import main

    run = tmp_path / "tiny"
    shutil.copytree(tiny_run, run)
    args = ["--points", "5", "--estimators", "wm_mean", "--no-surface"]
    assert main(["evaluate", str(run), *args]) == 0  # the default: the equilibrium alone
    own = {name: (run / name).read_bytes() for name in ("roa.json", "roa_points.npz")}
    assert any(row["sublevel_wm_mean"] < 100.0 for row in json.loads(own["roa.json"])["runs"])
    wide = run / "evaluations" / "eq100"
    assert main(["evaluate", str(run), *args, "--eq-radius", "100", "--out", str(wide)]) == 0
    assert f"wrote {wide / 'roa.json'}" in capsys.readouterr().out
    assert {name: (run / name).read_bytes() for name in own} == own
    result = json.loads((wide / "roa.json").read_text())
    assert result["eq_radius"] == 100.0 and result["run_dir"] == str(run)
    assert all(row["sublevel_wm_mean"] == 100.0 for row in result["runs"])

    # plot draws the --out evaluation into its own figures/, the curves from RUN's metrics
    assert main(["plot", str(run), "--evaluation", str(wide)]) == 0
    names = {p.name for p in (wide / "figures").iterdir()}
    assert "fig2_pendulum_phase.png" in names and any(n.startswith("fig3_") for n in names)
    assert not (run / "figures").exists()
    # an npz that is not the one this roa.json was written with (an interrupted evaluation)
    arrays = dict(np.load(wide / "roa_points.npz"))
    np.savez(wide / "roa_points.npz", **{k: v for k, v in arrays.items() if k != "run_seed"})
    assert main(["plot", str(run), "--evaluation", str(wide)]) == 2
    assert f"sacla-jax evaluate {run} --out {wide}` again" in capsys.readouterr().err


def test_evaluation_folders_that_would_mislabel_a_run_are_refused(tiny_run, tmp_path, capsys):
    import shutil

    from sacla_jax.cli import main

    other = tmp_path / "other"
    shutil.copytree(tiny_run, other, ignore=shutil.ignore_patterns("checkpoints"))
    assert main(["evaluate", str(tiny_run), "--out", str(other)]) == 2
    assert "--out" in (err := capsys.readouterr().err) and "another run directory" in err
    (tmp_path / "a_file").write_text("")
    assert main(["evaluate", str(tiny_run), "--out", str(tmp_path / "a_file")]) == 2
    assert "is a file" in capsys.readouterr().err
    assert not (other / "roa.json").exists()

    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["plot", str(tiny_run), "--evaluation", str(empty)]) == 2
    assert "has no roa.json" in capsys.readouterr().err
    # an evaluation of a grid whose runs are not RUN's (here: seeds renumbered)
    runs = json.loads((tiny_run / "runs.json").read_text())
    rows = [{**row, "seed": row["seed"] + 7} for row in runs]
    (empty / "roa.json").write_text(json.dumps({"runs": rows}))
    assert main(["plot", str(tiny_run), "--evaluation", str(empty)]) == 2
    assert "evaluated other runs" in capsys.readouterr().err
    (empty / "roa.json").write_text(json.dumps({"runs": rows[:1]}))
    assert main(["plot", str(tiny_run), "--evaluation", str(empty)]) == 2
    assert "names 1 run(s)" in capsys.readouterr().err
    assert not (empty / "figures").exists()
