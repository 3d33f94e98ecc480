"""The certificate binding on the real MJX pendulum: an LQR policy with a structural V, the abs form, and an
L_F factor too small for a case built to fool it.

The env is the pendulum with its slider stop removed (an unlimited rail; `RailFreePendulum`) and a
certificate description built here. The stop kicks the pole when the cart reaches it, so no V_set that
ignores the cart decreases there, and the LQR below leaves the cart free: with the stop, certified rollouts
would end on it. One policy family (`policy`, parameters as data) and one batch size, so the MJX step
compiles once for the whole file.

The LQR linearises one env step at the upright state with action 0 by central differences through that
compiled step (jax.jacfwd through MJX compiles for about 45 s on a 2-core CPU; the slow test checks the
two agree), then iterates the discrete Riccati equation.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from envs.pendulum import InvertedPendulum
from sacla_jax.core.networks import LyapunovNet
from sacla_jax.eval import certificate as CE

REGULATED = (1, 3)  # theta, theta_dot
BATCH = 1024
SETTINGS = CE.Settings(free_cells=3, max_depth=5, batch_size=BATCH, max_evaluations=200_000)
VELOCITY_BOUND = 1.5  # covers the rollouts' largest |x_dot| (checked by the audit)
HOLE = 0.1  # larger than the default: with 3 cart cells and depth 5 the shell around a smaller one fails
STEPS = 150  # rollout length: the LQR's slowest pole mode (0.86 per step) is at 1e-10 by then


class RailFreePendulum(InvertedPendulum):
    """The pendulum without the slider's stop, with the certificate description the binding reads."""

    certificate_box = ((-5.0, 5.0), (-1.0, 1.0), (-2.0, 2.0), (-2.0, 2.0))
    certificate_rollout_axes = (2,)
    basin_tolerance = ((1, 0.01), (3, 0.05))

    def __init__(self):
        super().__init__()
        self.mj_model.jnt_limited[0] = 0
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data0 = mjx.make_data(self.mjx_model)


def policy(p, x):
    """clip(-K x / 3 + bias + amp * bump(theta, theta_dot), -1, 1): the LQR, a constant, a narrow kick."""
    z = x[:, jnp.array(REGULATED)]
    bump = jnp.exp(-jnp.sum((z - p["centre"]) ** 2, -1) / (2.0 * p["width"] ** 2))
    return jnp.clip(-(x @ p["K"].T) / 3.0 + p["bias"] + p["amp"] * bump[:, None], -1.0, 1.0)


def policy_params(k=None, bias=0.0, amp=0.0, centre=(0.0, 0.0), width=1.0):
    k = np.zeros((1, 4)) if k is None else k
    return {name: jnp.asarray(value, jnp.float32)
            for name, value in {"K": k, "bias": bias, "amp": amp, "centre": centre, "width": width}.items()}


def quadratic_nlf(p_r):
    """A LyapunovNet (quadratic form, one tanh layer of 2) with V_set = |L^T z|^2 + eps |z|^2 up to the
    tanh's curvature (scale 100): z^T P_r z, P_r = L L^T, with the cart ignored."""
    scale = 100.0
    w = np.zeros((4, 2))
    w[list(REGULATED)] = np.linalg.cholesky(p_r) / scale
    params = {"params": {"MLP_0": {"Dense_0": {"kernel": jnp.asarray(w, jnp.float32), "bias": jnp.zeros(2)},
                                    "Dense_1": {"kernel": jnp.asarray(scale * np.eye(2), jnp.float32),
                                                "bias": jnp.zeros(2)}}}}
    return LyapunovNet((2,), "quadratic"), params


def abs_nlf():
    """A LyapunovNet of the paper's form with net(x) = theta (to the tanh's curvature): V = |theta| + eps is
    minimal on the whole surface theta = 0."""
    scale = 100.0
    w = np.zeros((4, 1))
    w[1, 0] = 1.0 / scale
    params = {"params": {"MLP_0": {"Dense_0": {"kernel": jnp.asarray(w, jnp.float32), "bias": jnp.zeros(1)},
                                    "Dense_1": {"kernel": jnp.full((1, 1), scale, jnp.float32),
                                                "bias": jnp.zeros(1)}}}}
    return LyapunovNet((1,), "abs"), params


@pytest.fixture(scope="module")
def env():
    return RailFreePendulum()


def step_fn(env, params):
    return CE.closed_loop(env, policy, params, BATCH)


@pytest.fixture(scope="module")
def linearisation(env):
    """(A (4, 4), B (4, 1) per ctrl unit) of one env step at the upright state, action 0."""
    a = CE.central_jacobians(step_fn(env, policy_params()), np.zeros((1, 4)), np.full(4, 1e-3))[0]
    delta = 1e-3
    plus = step_fn(env, policy_params(bias=delta))(np.zeros((1, 4)))[0]
    minus = step_fn(env, policy_params(bias=-delta))(np.zeros((1, 4)))[0]
    return a, ((plus - minus) / (2 * delta) / 3.0)[:, None]  # action = ctrl / 3


@pytest.fixture(scope="module")
def lqr(linearisation):
    """Discrete LQR by Riccati iteration. Q weighs theta and theta_dot only (K on the cart position is 0),
    so V_set = z^T P_r z barely feels the cart: a cart-regulating gain tilts the pole wherever the cart is
    off centre, and V_set then rises near the equilibrium set."""
    a, b = linearisation
    q, r = np.diag([0.0, 1.0, 0.0, 0.1]), np.eye(1)
    p = q.copy()
    for _ in range(3000):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
    closed = a - b @ k
    assert np.abs(np.linalg.eigvals(closed[np.ix_(REGULATED, REGULATED)])).max() < 0.9
    return k, p[np.ix_(REGULATED, REGULATED)]


def grid_points(theta_half, theta_dot_half, n=7):
    theta, theta_dot = np.meshgrid(np.linspace(-theta_half, theta_half, n),
                                   np.linspace(-theta_dot_half, theta_dot_half, n), indexing="ij")
    zeros = np.zeros(theta.size)
    return np.stack([zeros, theta.ravel(), zeros, theta_dot.ravel()], -1)


def rollout(env, params, x0, steps=STEPS):
    step = step_fn(env, params)
    paths = [np.asarray(x0, float)]
    for _ in range(steps):
        paths.append(step(paths[-1]))
    return np.stack(paths, 1)  # (n, T + 1, 4)


def converged(paths, last=20):
    """Finite, and over the last steps inside the basin's tolerance box |theta| <= 0.01, |theta_dot| <= 0.05."""
    tail = paths[:, -last:]
    return np.all(np.isfinite(paths), axis=(1, 2)) & np.all(
        (np.abs(tail[..., 1]) <= 0.01) & (np.abs(tail[..., 3]) <= 0.05), 1)


def audit(env, result, nlf, nlf_params, paths):
    kept = tuple(bool(k) for k in CE.describe(env).kept)
    v_paths = CE.v_set_values(nlf, nlf_params, kept, paths.reshape(-1, 4)).reshape(paths.shape[:2])
    return CE.audit_run(result, v_paths, converged(paths), paths), v_paths


# ----------------------------------------------------------------------------- the description and V_set


class _Bare:
    observation_size = 4
    equilibrium_columns = (1, 3)


def test_describe_names_what_is_missing_and_checks_the_projection(env):
    with pytest.raises(ValueError, match="certificate_box.*certificate_rollout_axes.*basin_tolerance"):
        CE.describe(_Bare())
    bad_box = RailFreePendulum.__new__(RailFreePendulum)
    bad_box.certificate_box = ((1.0, -1.0),) * 4
    with pytest.raises(ValueError, match="certificate_box"):
        CE.describe(bad_box)
    desc = CE.describe(env)
    np.testing.assert_array_equal(desc.regulated, [False, True, False, True])
    np.testing.assert_array_equal(desc.tolerance[[1, 3]], [0.01, 0.05])
    lo, hi = CE.domain(desc, VELOCITY_BOUND)
    np.testing.assert_array_equal(lo, [-5.0, -1.0, -1.5, -2.0])
    CE.check_projection(env, desc)

    class ThetaOnly(RailFreePendulum):
        def equilibrium(self, obs):  # zeroes theta alone: not the projection the bounds assume
            return jnp.asarray(obs).at[..., 1].set(0.0)

    wrong = ThetaOnly.__new__(ThetaOnly)
    with pytest.raises(ValueError, match="projection"):
        CE.check_projection(wrong, desc)


def test_v_set_matches_the_network_and_the_quadratic(lqr):
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (256, 4)) * np.array([1.0, 0.3, 1.0, 1.0])
    kept = (True, False, True, False)
    nlf = LyapunovNet((8, 8), "quadratic")
    params = nlf.init(jax.random.PRNGKey(1), jnp.zeros((1, 4)), jnp.zeros((1, 4)))
    flax32 = np.asarray(nlf.apply(params, jnp.asarray(x, jnp.float32), jnp.asarray(np.where(kept, x, 0.0),
                                                                                   jnp.float32)))
    v64 = CE.v_set_values(nlf, params, kept, x)
    assert v64.dtype == np.float64
    np.testing.assert_allclose(v64, flax32, rtol=1e-4, atol=1e-7)
    _, p_r = lqr
    fitted, fitted_params = quadratic_nlf(p_r)
    z = x[:, list(REGULATED)]
    np.testing.assert_allclose(CE.v_set_values(fitted, fitted_params, kept, x),
                               np.einsum("ni,ij,nj->n", z, p_r, z) + 1e-3 * np.sum(z**2, 1), rtol=2e-3)


def test_default_hole_is_the_largest_v_set_on_the_tolerance_box(env, lqr):
    _, p_r = lqr
    nlf, params = quadratic_nlf(p_r)
    desc = CE.describe(env)
    lo, hi = CE.domain(desc, VELOCITY_BOUND)
    v = functools.partial(CE.v_set_values, nlf, params, tuple(bool(k) for k in desc.kept))
    hole = CE.default_hole_level(v, desc, lo, hi)
    corners = np.array([[a, b] for a in (-0.01, 0.01) for b in (-0.05, 0.05)])
    assert hole == pytest.approx(np.einsum("ni,ij,nj->n", corners, p_r, corners).max(), rel=1e-2)
    extent = CE.hole_extent(v, desc, lo, hi, hole)
    assert 1.0 < extent < 3.0  # the ellipse through the box's corners pokes out of the box
    assert CE.hole_extent(v, desc, lo, hi, 0.1 * hole) < 1.0


# ----------------------------------------------------------------------------- the LQR case


@pytest.fixture(scope="module")
def lqr_case(env, lqr):
    k, p_r = lqr
    nlf, nlf_params = quadratic_nlf(p_r)
    params = policy_params(k)
    points = grid_points(0.2, 0.8)
    band = np.abs(points[:, 1]) <= 0.1
    result = CE.certify_closed_loop(env, policy, params, nlf, nlf_params, points=points, masks={"band": band},
                                    velocity_bound=VELOCITY_BOUND, hole_level=HOLE, settings=SETTINGS)
    return {"result": result, "nlf": nlf, "nlf_params": nlf_params, "params": params, "points": points,
            "paths": rollout(env, params, points)}


def test_lqr_certificate_is_positive_and_its_audit_clean(env, lqr_case):
    result, paths = lqr_case["result"], lqr_case["paths"]
    assert result.c_cert > 10 * result.hole_level and result.zero_reason == ""
    assert result.forward_invariant and result.hole_image_level < result.c_cert
    report, v_paths = audit(env, result, lqr_case["nlf"], lqr_case["nlf_params"], paths)
    beyond_hole = report.certified & (v_paths[:, 0] > result.hole_level)
    assert beyond_hole.sum() >= 20  # the audit has something to check
    assert report.ok, (report.violations, report.exit_step)
    assert np.abs(paths[..., 2]).max() < VELOCITY_BOUND  # the cart stayed in D: the assumption held
    assert result.shares["all"] == pytest.approx(report.certified.mean())
    assert result.shares["band"] >= result.shares["all"]
    counts = result.counts
    assert counts["leaves"] == counts["passed"] + counts["exempt"] + counts["failed"]
    assert counts["evaluated"] == sum(counts["by_depth"]) and counts["by_depth"][-1] > 0
    assert result.failures["limiting"]["lower"] == pytest.approx(result.level)
    assert any("Jacobian" in a for a in result.assumptions) and any("cart" in a for a in result.assumptions)
    assert {"total", "certify", "certify_step", "lip_f", "step_compile"} <= set(result.timings)


def test_the_certificate_holds_on_random_points_of_its_set(env, lqr_case):
    """The claim itself, off the grid: points of D with c_hole < V_set < c_cert decrease in one true step,
    and the step stays in D on the regulated axes."""
    result = lqr_case["result"]
    kept = (True, False, True, False)
    x = np.random.default_rng(2).uniform(result.lo, result.hi, (400_000, 4))
    v = CE.v_set_values(lqr_case["nlf"], lqr_case["nlf_params"], kept, x)
    inside = (v < result.c_cert) & (v > result.hole_level)
    x, v = x[inside][:BATCH], v[inside][:BATCH]
    assert len(x) == BATCH
    x_next = step_fn(env, lqr_case["params"])(x)
    v_next = CE.v_set_values(lqr_case["nlf"], lqr_case["nlf_params"], kept, x_next)
    assert np.all(v_next < v)
    assert np.all((x_next[:, 1::2] >= result.lo[1::2]) & (x_next[:, 1::2] <= result.hi[1::2]))


# ----------------------------------------------------------------------------- the abs form


def test_abs_form_level_is_zero_and_reported(env, lqr):
    k, _ = lqr
    nlf, nlf_params = abs_nlf()
    points = grid_points(0.2, 0.8)
    result = CE.certify_closed_loop(env, policy, policy_params(k), nlf, nlf_params, points=points,
                                    velocity_bound=VELOCITY_BOUND,
                                    settings=SETTINGS._replace(max_depth=3, search_abs=True))
    assert result.counts["evaluated"] > 0
    assert result.level <= nlf.eps  # every cell on the surface theta = 0 fails: V cannot decrease there
    assert result.c_cert == 0.0 and result.hole_level == 0.0 and not result.forward_invariant
    assert "abs form" in result.zero_reason and "changes sign" in result.zero_reason
    assert result.shares["all"] == 0.0
    limiting = result.failures["limiting"]
    assert "decrease" in limiting["reasons"]


def test_abs_form_search_is_skipped_by_default(env, lqr):
    """The default settings step no cell for the abs form (its level is 0 by construction) and say so."""
    k, _ = lqr
    nlf, nlf_params = abs_nlf()
    result = CE.certify_closed_loop(env, policy, policy_params(k), nlf, nlf_params, points=grid_points(0.2, 0.8),
                                    velocity_bound=VELOCITY_BOUND, settings=SETTINGS._replace(max_depth=3))
    assert result.counts["evaluated"] == 0 and result.counts["passed"] == 0
    assert result.c_cert == 0.0 and result.level <= nlf.eps and result.shares["all"] == 0.0
    assert "not searched" in result.stop_reason and "changes sign" in result.zero_reason


# ----------------------------------------------------------------------------- a wrong L_F factor


def test_too_small_lip_f_factor_is_caught_by_the_audit(env, lqr):
    """The LQR plus a narrow full-force kick at (theta, theta_dot) = (0, 0.5 + w), w = a quarter of the
    finest half width: the coarse grid vertex (0, 0.5) sees its slope (a stencil point), no cell centre at
    any depth sees the kick itself. With the stated factor the huge Jacobian bound near the vertex keeps the
    level below the kick's V_set; with a factor 100 times too small the kick lies inside the certified set,
    and the rollouts from it leave the level: the audit reports them."""
    k, p_r = lqr
    nlf, nlf_params = quadratic_nlf(p_r)
    desc = CE.describe(env)
    lo, hi = CE.domain(desc, VELOCITY_BOUND)
    vertex = np.array([0.0, 0.5])
    assert np.allclose(np.mod(vertex - lo[[1, 3]], SETTINGS.regulated_spacing), 0.0)  # a coarse vertex
    width = SETTINGS.regulated_spacing / 2 ** (SETTINGS.max_depth + 1) / 4
    centre = vertex + np.array([0.0, width])
    params = policy_params(k, amp=2.0, centre=centre, width=width)
    offsets = np.random.default_rng(3).uniform(-0.3, 0.3, (12, 2)) * width
    bump_points = np.zeros((12, 4))
    bump_points[:, [1, 3]] = centre + offsets
    points = np.concatenate([grid_points(0.2, 0.8), bump_points])
    paths = rollout(env, params, points)
    kept = (True, False, True, False)
    v_bump = CE.v_set_values(nlf, nlf_params, kept, bump_points).max()

    results = {}
    for name, factor in [("stated", SETTINGS.lip_f_factor), ("too_small", SETTINGS.lip_f_factor / 100)]:
        result = CE.certify_closed_loop(env, policy, params, nlf, nlf_params, velocity_bound=VELOCITY_BOUND,
                                        hole_level=HOLE, settings=SETTINGS._replace(lip_f_factor=factor))
        results[name] = (result, audit(env, result, nlf, nlf_params, paths)[0])
    stated, stated_audit = results["stated"]
    fooled, fooled_audit = results["too_small"]
    assert stated.lip_f["largest_norm"] > 50  # the stencil saw the kick's slope
    assert stated.c_cert < v_bump and stated_audit.ok
    assert fooled.c_cert > v_bump  # fooled: the kick lies inside its set
    assert not fooled_audit.ok
    kicked = np.flatnonzero(fooled_audit.certified[-12:]) + len(points) - 12
    assert len(kicked) and np.isin(kicked, fooled_audit.left).all()
    assert np.all(fooled_audit.exit_step[np.isin(fooled_audit.violations, kicked)] >= 1)


# ----------------------------------------------------------------------------- the estimator of dF/dx


@pytest.mark.slow
def test_central_differences_match_jacfwd(env, lqr):
    """The L_F stencil's central differences against jax.jacfwd through the MJX step, on states in D."""
    k, _ = lqr
    params = policy_params(k)
    x = np.random.default_rng(4).uniform([-1, -0.5, -1, -1.5], [1, 0.5, 1, 1.5], (8, 4)).astype(np.float32)

    def closed_loop_one(xi):
        return env.step(env.reset_to(xi), policy(params, xi[None])[0]).obs

    exact = np.asarray(jax.jit(jax.vmap(jax.jacfwd(closed_loop_one)))(jnp.asarray(x)))
    estimate = CE.central_jacobians(step_fn(env, params), x.astype(float), np.full(4, 2.5e-3))
    scale = np.abs(exact).max(axis=(1, 2), keepdims=True)
    assert np.abs(estimate - exact).max() < 1e-2 * scale.max()
    assert math.isfinite(float(np.abs(estimate).max()))
