"""Tests of the grid certificate (certify.py) and the interval bounds (ibp.py); no MJX, no Flax.

Constants are float64 numpy arrays: inside the certificate (x64 on) they stay float64."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from sacla_jax.eval import certify as C
from sacla_jax.eval import ibp

# ----------------------------------------------------------------------------- the linear system

A = np.array([[0.7, 0.35], [-0.25, 0.6]])  # a damped, non-normal rotation, spectral radius 0.71
P = C.solve_discrete_lyapunov(A, np.eye(2))
LO, HI = np.array([-1.0, -1.5]), np.array([1.0, 1.5])
C_STAR = float(np.min(HI**2 / np.diag(np.linalg.inv(P))))  # largest {x^T P x < c} inside the box
L_A = float(np.linalg.norm(A, 2))
CORNER_SIGNS = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
HOLE = C.ellipsoid_level_in_box(P, np.zeros(2), LO / 10, HI / 10)  # 1 % of C_STAR


def linear_step(x):
    return x @ A.T


def quadratic_v(x):
    return jnp.einsum("ni,ij,nj->n", x, P, x)


def quadratic_lip_v(centres, half):
    """Exact max of ||grad V|| = ||2 P x|| over the box: a convex function peaks at a corner."""
    corners = centres[:, None, :] + CORNER_SIGNS[None] * half[:, None, :]
    return jnp.max(jnp.linalg.norm(2.0 * corners @ P, axis=-1), axis=1)


def linear_lip_f(centres, half):
    return jnp.full(centres.shape[0], L_A)


def certify_linear(spacing, refine=0, **kwargs):
    return C.certify(linear_step, quadratic_v, LO, HI, spacing, lip_v=quadratic_lip_v, lip_f=linear_lip_f,
                     hole_level=HOLE, refine=refine, batch_size=2048, **kwargs)


@pytest.fixture(scope="module")
def linear_results():
    return {
        "uniform_0.2": certify_linear(0.2),
        "uniform_0.025": certify_linear(0.025),
        "uniform_0.0125": certify_linear(0.0125),
        "adaptive_0.2_d4": certify_linear(0.2, refine=4),
        "adaptive_0.2_d5": certify_linear(0.2, refine=5),
    }


def test_linear_level_below_and_near_analytic(linear_results):
    for name, r in linear_results.items():
        assert r.level <= C_STAR, name
    assert linear_results["uniform_0.025"].level < linear_results["uniform_0.0125"].level
    assert linear_results["uniform_0.0125"].level >= 0.95 * C_STAR
    assert linear_results["adaptive_0.2_d5"].level >= 0.98 * C_STAR
    fine = linear_results["uniform_0.0125"]
    assert fine.forward_invariant and fine.hole_image_level < fine.level
    # the level is set where the ellipsoid touches the face x_0 = +-1 of the box
    assert fine.limiting.reasons[0] & C.REASON_BOUNDARY
    assert abs(abs(fine.limiting.centres[0, 0]) - 1.0) < 0.01


def test_linear_certified_points_really_decrease(linear_results):
    """The claim itself, checked on points: V(x) < c in D implies V(Ax) <= V(x) - margin, Ax in D."""
    level = linear_results["adaptive_0.2_d5"].level
    x = np.random.default_rng(0).uniform(LO, HI, (20000, 2))
    v = np.einsum("ni,ij,nj->n", x, P, x)
    x_next = x @ A.T
    inside = (v < level) & (v > HOLE)
    assert inside.mean() > 0.4
    assert np.all(np.einsum("ni,ij,nj->n", x_next, P, x_next)[inside] < v[inside])
    assert np.all((x_next[inside] >= LO) & (x_next[inside] <= HI))


def test_refinement_beats_coarse_and_is_cheap(linear_results):
    coarse, fine = linear_results["uniform_0.2"], linear_results["uniform_0.0125"]
    adaptive = linear_results["adaptive_0.2_d4"]  # same finest spacing as `fine`
    np.testing.assert_allclose(adaptive.finest_half, fine.coarse_half)
    assert coarse.level < adaptive.level <= C_STAR
    assert adaptive.level >= fine.level - 1e-9
    assert adaptive.n_evaluated < 0.2 * fine.n_evaluated
    assert fine.n_evaluated == math.prod(fine.grid_shape) == 160 * 240


def test_refinement_budget_keeps_level_sound(linear_results):
    r = certify_linear(0.2, refine=C.Refine(max_depth=5, max_evaluations=1500))
    assert r.budget_exhausted and r.n_evaluated <= 1500
    assert r.level <= linear_results["adaptive_0.2_d5"].level


def test_split_axes_only_halves_those_axes():
    r = certify_linear(0.2, refine=C.Refine(max_depth=3, split_axes=(1,)))
    assert r.level <= C_STAR
    deep = r.failures.depth == 3
    assert deep.any()
    np.testing.assert_allclose(r.failures.half[deep, 0], r.coarse_half[0])
    np.testing.assert_allclose(r.failures.half[deep, 1], r.coarse_half[1] / 8)


# ----------------------------------------------------------------------------- fooled by a wrong L_F

BUMP_AT, BUMP_DIR, BUMP_GAIN, BUMP_WIDTH = np.array([0.8, 0.0]), np.array([1.0, 0.0]), 0.8, 0.015


def bump_step(x):
    """The linear step plus a narrow outward kick centred on a grid vertex, which no cell centre sees."""
    phi = jnp.exp(-jnp.sum((x - BUMP_AT) ** 2, -1) / (2 * BUMP_WIDTH**2))
    return x @ A.T + BUMP_GAIN * phi[:, None] * BUMP_DIR


def bump_lip_f_true(centres, half):
    """||A|| + k sup_cell ||grad phi||, with ||grad phi|| = (r / s^2) exp(-r^2 / 2 s^2) peaking at r = s."""
    offset = jnp.abs(centres - BUMP_AT)
    r_min = jnp.linalg.norm(jnp.maximum(offset - half, 0.0), axis=-1)
    r_max = jnp.linalg.norm(offset + half, axis=-1)
    r = jnp.clip(BUMP_WIDTH, r_min, r_max)
    return L_A + BUMP_GAIN * r / BUMP_WIDTH**2 * jnp.exp(-(r**2) / (2 * BUMP_WIDTH**2))


def bump_lip_f_wrong(centres, half):
    return jnp.full(centres.shape[0], L_A)  # ignores the kick: too small near BUMP_AT


def test_wrong_lip_f_is_caught_by_audit():
    rng = np.random.default_rng(1)
    points = np.concatenate([rng.uniform(LO, HI, (300, 2)), BUMP_AT + rng.uniform(-0.03, 0.03, (100, 2))])
    paths = C.rollout(bump_step, points, 60)
    v_paths = C.path_values(quadratic_v, paths)
    converged = np.linalg.norm(paths[:, -1], axis=1) < 1e-6

    results = {}
    for name, lip_f in [("wrong", bump_lip_f_wrong), ("true", bump_lip_f_true)]:
        cert = C.certify(bump_step, quadratic_v, LO, HI, 0.1, lip_v=quadratic_lip_v, lip_f=lip_f, hole_level=HOLE,
                         refine=4, batch_size=1024)
        results[name] = (cert, C.audit(v_paths, cert.level, converged, HOLE))
    wrong_cert, wrong_audit = results["wrong"]
    true_cert, true_audit = results["true"]
    v_bump = float(BUMP_AT @ P @ BUMP_AT)
    assert wrong_cert.level > v_bump  # fooled: the kick lies inside its set
    assert not wrong_audit.ok and len(wrong_audit.left) > 0
    assert np.all(wrong_audit.exit_step[np.isin(wrong_audit.violations, wrong_audit.left)] >= 1)
    assert np.all(np.linalg.norm(points[wrong_audit.left] - BUMP_AT, axis=1) < 0.1)
    assert true_cert.level < v_bump and true_cert.failures.reason_counts()["decrease"] > 0
    assert true_audit.ok and true_audit.certified.sum() > 50


# ----------------------------------------------------------------------------- edge cases

DIP_AT, DIP_DEPTH, DIP_WIDTH = np.array([0.0, 0.7]), 0.8, 0.02


def dip_v(x):
    """x^T P x with a narrow dip centred on a grid vertex: V rises along trajectories leaving the dip,
    but no coarse cell centre sees it, so only the Lipschitz margin can fail those cells."""
    return quadratic_v(x) - DIP_DEPTH * jnp.exp(-jnp.sum((x - DIP_AT) ** 2, -1) / (2 * DIP_WIDTH**2))


def dip_lip_v(centres, half):
    offset = jnp.abs(centres - DIP_AT)
    r_min = jnp.linalg.norm(jnp.maximum(offset - half, 0.0), axis=-1)
    r_max = jnp.linalg.norm(offset + half, axis=-1)
    r = jnp.clip(DIP_WIDTH, r_min, r_max)
    return quadratic_lip_v(centres, half) + DIP_DEPTH * r / DIP_WIDTH**2 * jnp.exp(-(r**2) / (2 * DIP_WIDTH**2))


def test_v_increasing_somewhere_caps_the_level():
    r = C.certify(linear_step, dip_v, LO, HI, 0.1, lip_v=dip_lip_v, lip_f=linear_lip_f, hole_level=HOLE, refine=4,
                  batch_size=1024)
    grid = np.stack(np.meshgrid(np.linspace(LO[0], HI[0], 401), np.linspace(LO[1], HI[1], 601)), -1)
    x = jnp.asarray(grid.reshape(-1, 2))
    with C.x64():
        v = np.asarray(dip_v(x))
        dv = np.asarray(dip_v(linear_step(x))) - v
    assert (dv > 0).any()
    assert r.level <= v[dv > 0].min()  # sound: never above V on the region where V rises
    assert r.level > HOLE
    certified = (v < r.level) & (v > r.hole_level)  # the hole is exempt: dV = 0 at the origin
    assert certified.any() and np.all(dv[certified] < 0)


def rotation_step(x, angle=0.5, gain=0.8):
    rot = gain * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return x @ rot.T


def norm_v(x):
    return jnp.sum(x**2, -1)


def norm_lip_v(centres, half):
    return 2.0 * jnp.linalg.norm(jnp.abs(centres) + half, axis=-1)


def rotation_lip_f(centres, half):
    return jnp.full(centres.shape[0], 0.8)


def test_lipschitz_bounds_cover_the_cell():
    """The default bounds hold on sampled points; the image box must hold a rotated cell (a per-axis
    F(x_i) +- L_F h box would not: the 45 degree rotation turns the cell's diagonal onto an axis)."""
    rot = np.array([[1.0, -1.0], [1.0, 1.0]]) / np.sqrt(2.0)

    def step(x):
        return x @ rot.T

    rng = np.random.default_rng(7)
    centres, half = rng.uniform(-1, 1, (6, 2)), rng.uniform(0.01, 0.2, (6, 2))
    points = centres[:, None] + half[:, None] * np.concatenate([CORNER_SIGNS[None].repeat(6, 0),
                                                                rng.uniform(-1, 1, (6, 500, 2))], 1)
    with C.x64():
        bounds = C.LipschitzBounds(norm_lip_v, lambda c, h: jnp.ones(c.shape[0]))(
            jnp.asarray(centres), jnp.asarray(half), step(centres))
        v, v_c = norm_v(points), norm_v(centres)[:, None]
        dv, dv_c = norm_v(step(points)) - v, (norm_v(step(centres)) - norm_v(centres))[:, None]
    image = np.asarray(step(points))
    centre_image = np.asarray(step(centres))[:, None]
    assert np.all(np.abs(image - centre_image) <= np.asarray(bounds.image_half)[:, None] + 1e-12)
    assert np.all(np.abs(v - v_c) <= np.asarray(bounds.v_gap)[:, None] + 1e-12)
    assert np.all(np.abs(dv - dv_c) <= np.asarray(bounds.dv_gap)[:, None] + 1e-12)
    assert np.all(np.abs(norm_v(image) - norm_v(centre_image)) <= np.asarray(bounds.image_v_gap)[:, None] + 1e-12)


def test_image_leaving_domain_is_caught():
    """V = |x|^2 decreases everywhere, but the rotation carries points out of a flat box."""
    lo, hi = np.array([-1.0, -0.3]), np.array([1.0, 0.3])
    kwargs = {"lip_v": norm_lip_v, "lip_f": rotation_lip_f, "hole_level": 0.005, "refine": 4, "batch_size": 1024}
    clipped = C.certify(rotation_step, norm_v, lo, hi, 0.1, boundary_fails=False, **kwargs)
    assert clipped.failures.reason_counts()["image"] > 0 and clipped.failures.reason_counts()["boundary"] == 0
    x = np.stack(np.meshgrid(np.linspace(-1, 1, 801), np.linspace(-0.3, 0.3, 241)), -1).reshape(-1, 2)
    x_next = np.asarray(rotation_step(x))
    leaves = np.any((x_next < lo) | (x_next > hi), axis=1)
    v = np.sum(x**2, 1)
    assert leaves.any() and math.isfinite(clipped.level)
    assert clipped.level <= v[leaves].min()
    assert not leaves[v < clipped.level].any()
    bounded = C.certify(rotation_step, norm_v, lo, hi, 0.1, **kwargs)  # default: the boundary caps it too
    assert bounded.level <= 0.3**2


def test_nonfinite_step_fails_its_cells():
    def nan_step(x):
        return jnp.where(x[:, :1] > 0.5, jnp.nan, x @ A.T)

    r = C.certify(nan_step, quadratic_v, LO, HI, 0.1, lip_v=quadratic_lip_v, lip_f=linear_lip_f, hole_level=HOLE,
                  refine=2, batch_size=1024)
    nonfinite = (r.failures.reasons & C.REASON_NONFINITE) != 0
    assert nonfinite.any()
    assert np.all(r.failures.centres[nonfinite, 0] + r.failures.half[nonfinite, 0] > 0.5)
    x = np.random.default_rng(2).uniform([0.5, -1.5], HI, (20000, 2))
    assert r.level <= np.einsum("ni,ij,nj->n", x, P, x).min()

    def nan_v(x):
        return jnp.where(x[:, 0] > 0.5, jnp.nan, quadratic_v(x))

    r = C.certify(linear_step, nan_v, LO, HI, 0.25, lip_v=quadratic_lip_v, lip_f=linear_lip_f, batch_size=256)
    assert r.level == -math.inf


def exact_per_axis_bounds(centres, half, next_centres):
    """Per-axis bounds for the linear system: dV = -|x|^2 exactly, so Lambda_j = 2 (|c_j| + h_j), and
    A C = A c +- |A| h exactly; tighter than the scalar L_V (1 + L_F) ||h|| rule."""
    dv_gap = jnp.sum(2.0 * (jnp.abs(centres) + half) * half, -1)
    image_half = half @ np.abs(A).T
    v_gap = quadratic_lip_v(centres, half) * jnp.linalg.norm(half, axis=-1)
    image_v_gap = quadratic_lip_v(next_centres, image_half) * jnp.linalg.norm(image_half, axis=-1)
    return C.CellBounds(v_gap, dv_gap, image_half, image_v_gap)


def test_per_axis_bounds_fn_is_honoured():
    """Near the hole the decrease test is the bottleneck: the tighter per-axis margin passes far more."""
    hole = C.ellipsoid_level_in_box(P, np.zeros(2), LO / 4, HI / 4)
    kwargs = {"hole_level": hole, "batch_size": 2048}
    per_axis = C.certify(linear_step, quadratic_v, LO, HI, 0.05, bounds_fn=exact_per_axis_bounds, **kwargs)
    scalar = C.certify(linear_step, quadratic_v, LO, HI, 0.05, lip_v=quadratic_lip_v, lip_f=linear_lip_f, **kwargs)
    assert scalar.level < per_axis.level <= C_STAR
    assert per_axis.level >= 0.85 * C_STAR
    assert per_axis.failures.reason_counts()["decrease"] < scalar.failures.reason_counts()["decrease"]


# ----------------------------------------------------------------------------- local certificate


def test_local_certificate_matches_scipy_and_contracts():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 4))
    a *= 0.9 / np.abs(np.linalg.eigvals(a)).max()
    q = np.diag([1.0, 2.0, 0.5, 3.0])
    loc = C.local_certificate(a, q)
    np.testing.assert_allclose(loc.P, scipy.linalg.solve_discrete_lyapunov(a.T, q), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a.T @ loc.P @ a - loc.P, -q, atol=1e-9)
    assert loc.stable and abs(loc.spectral_radius - 0.9) < 1e-12 and loc.contraction < 1
    x = rng.normal(size=(1000, 4))
    v, v_next = (np.einsum("ni,ij,nj->n", y, loc.P, y) for y in (x, x @ a.T))
    assert np.all(v_next <= loc.contraction * v * (1 + 1e-12))
    assert not C.local_certificate(1.1 * a / 0.9).stable


def test_local_certificate_regulated_block():
    a = np.array([[1.0, 0.1, 0.0], [0.0, 0.8, 0.2], [0.0, -0.1, 0.7]])  # x_0 (a position) is not regulated
    loc = C.local_certificate(a, regulated=[1, 2])
    assert loc.stable and loc.P.shape == (2, 2) and loc.spectral_radius < 1
    assert not C.local_certificate(a).stable
    with pytest.raises(ValueError):
        C.local_certificate(a.T, regulated=[1, 2])


def test_ellipsoid_levels():
    p = np.array([[2.0, 0.6], [0.6, 1.0]])
    centre, lo, hi = np.array([0.1, -0.2]), np.array([-1.0, -1.0]), np.array([1.5, 0.5])
    c = C.ellipsoid_level_in_box(p, centre, lo, hi)
    theta = np.linspace(0, 2 * np.pi, 20001)
    circle = np.stack([np.cos(theta), np.sin(theta)], -1)
    boundary = centre + np.sqrt(c) * circle @ np.linalg.cholesky(np.linalg.inv(p)).T
    assert np.all((boundary >= lo - 1e-9) & (boundary <= hi + 1e-9))
    gap = np.minimum(boundary - lo, hi - boundary).min()
    assert gap < 1e-6  # it touches the box: the largest such level
    m = np.array([[1.0, -0.3], [-0.3, 0.5]])
    c_in = C.ellipsoid_level_in_ellipsoid(m, p, 2.0)
    inner = np.sqrt(c_in) * np.stack([np.cos(theta), np.sin(theta)], -1) @ np.linalg.cholesky(np.linalg.inv(m)).T
    outer_v = np.einsum("ni,ij,nj->n", inner, p, inner)
    assert outer_v.max() <= 2.0 * (1 + 1e-9) and outer_v.max() > 2.0 * (1 - 1e-6)


# ----------------------------------------------------------------------------- share and audit


def test_certified_share():
    v = np.array([0.1, 0.5, 2.0, 3.0, np.nan])
    masks = {"near": np.array([1, 1, 0, 0, 0], bool), "far": np.array([0, 0, 1, 1, 1], bool),
             "none": np.zeros(5, bool)}
    share = C.certified_share(v, 1.0, masks)
    assert share["all"] == pytest.approx(0.4) and share["near"] == 1.0 and share["far"] == 0.0
    assert math.isnan(share["none"])
    share = C.certified_share(v, 1.0, in_domain=np.array([1, 0, 1, 1, 1], bool))
    assert share["all"] == pytest.approx(0.2)


def test_audit_reports_every_violation():
    level = 1.0
    v_paths = np.array([
        [0.9, 0.5, 0.1, 0.0],  # fine
        [0.9, 0.95, 1.2, 0.0],  # leaves at step 2
        [0.5, 0.4, np.nan, 0.0],  # NaN at step 2
        [0.8, 0.7, 0.6, 0.5],  # stays but does not converge
        [1.5, 2.0, 3.0, 4.0],  # not certified: ignored
    ])
    converged = np.array([True, True, True, False, False])
    report = C.audit(v_paths, level, converged)
    assert not report.ok
    np.testing.assert_array_equal(report.violations, [1, 2, 3])
    np.testing.assert_array_equal(report.exit_step, [2, 2, -1])
    np.testing.assert_array_equal(report.left, [1, 2])
    np.testing.assert_array_equal(report.not_converged, [3])
    assert C.audit(v_paths[[0]], level, converged[[0]]).ok


# ----------------------------------------------------------------------------- interval bounds of MLPs


def random_mlp(rng, sizes):
    return [(rng.normal(size=(m, n)) / np.sqrt(m) * 1.5, rng.normal(size=n) * 0.3)
            for m, n in itertools.pairwise(sizes)]


def mlp_apply(layers, activation, x):
    act = {"tanh": jnp.tanh, "relu": jax.nn.relu}[activation]
    for w, b in layers[:-1]:
        x = act(x @ w + b)
    w, b = layers[-1]
    return x @ w + b


def sample_boxes(rng, n_boxes, n_points, d, half_width):
    centres = rng.uniform(-1, 1, (n_boxes, d))
    lo, hi = centres - half_width, centres + half_width
    unit = rng.uniform(-1, 1, (n_boxes, n_points, d))
    unit[:, : 2**d] = np.stack(np.meshgrid(*[[-1.0, 1.0]] * d), -1).reshape(-1, d)  # the corners too
    return lo, hi, centres[:, None] + half_width * unit


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_mlp_grad_bound_against_autodiff(activation):
    rng = np.random.default_rng(4)
    d = 3
    layers = random_mlp(rng, [d, 16, 16, 1])
    with C.x64():
        grad = jax.vmap(jax.grad(lambda x: mlp_apply(layers, activation, x)[0]))
        for half_width, max_ratio in [(0.01, 10.0), (0.3, None)]:
            lo, hi, points = sample_boxes(rng, 16, 300, d, half_width)
            bound = np.asarray(ibp.mlp_grad_bound(layers, activation, jnp.asarray(lo), jnp.asarray(hi)))
            per_axis = np.asarray(ibp.mlp_grad_bound(layers, activation, lo, hi, per_axis=True))
            g = np.asarray(grad(jnp.asarray(points.reshape(-1, d)))).reshape(16, 300, d)
            sampled = np.linalg.norm(g, axis=-1).max(1)
            assert np.all(bound >= sampled)
            assert np.all(per_axis >= np.abs(g).max(1))
            np.testing.assert_allclose(np.linalg.norm(per_axis, axis=-1), bound, rtol=1e-12)
            if max_ratio is not None:
                assert np.all(bound <= max_ratio * sampled), (bound / sampled).max()
            out_lo, out_hi = ibp.mlp_output_interval(layers, activation, lo, hi)
            f = np.asarray(mlp_apply(layers, activation, points))[..., 0]
            assert np.all((np.asarray(out_lo) <= f.min(1, keepdims=True)) & (f.max(1, keepdims=True) <= out_hi))


def test_vector_mlp_bounds_against_autodiff():
    rng = np.random.default_rng(5)
    d, k = 3, 4
    layers = random_mlp(rng, [d, 12, k])
    weights, goal = rng.normal(size=k), rng.uniform(-1, 1, d)
    eps = 1e-2
    with C.x64():
        target = mlp_apply(layers, "tanh", jnp.asarray(goal))

        def sq_v(x):
            return jnp.sum((mlp_apply(layers, "tanh", x) - target) ** 2) + eps * jnp.sum((x - goal) ** 2)

        lo, hi, points = sample_boxes(rng, 12, 200, d, 0.05)
        x = jnp.asarray(points.reshape(-1, d))
        g_w = np.asarray(jax.vmap(jax.grad(lambda z: mlp_apply(layers, "tanh", z) @ weights))(x)).reshape(12, 200, d)
        bound_w = np.asarray(ibp.mlp_grad_bound(layers, "tanh", lo, hi, out_weights=weights))
        assert np.all(bound_w >= np.linalg.norm(g_w, axis=-1).max(1))
        jac = np.asarray(jax.vmap(jax.jacfwd(lambda z: mlp_apply(layers, "tanh", z)))(x)).reshape(12, 200, k, d)
        bound_j = np.asarray(ibp.jacobian_norm_bound(*ibp.mlp_jacobian_interval(layers, "tanh", lo, hi)))
        assert np.all(bound_j >= np.linalg.norm(jac, ord=2, axis=(-2, -1)).max(1))
        g_sq = np.asarray(jax.vmap(jax.grad(sq_v))(x)).reshape(12, 200, d)
        bound_sq = np.asarray(ibp.squared_distance_grad_bound(layers, "tanh", lo, hi, target, eps, goal))
        sampled_sq = np.linalg.norm(g_sq, axis=-1).max(1)
        assert np.all(bound_sq >= sampled_sq) and np.all(bound_sq <= 10 * sampled_sq)
    with pytest.raises(ValueError):
        ibp.mlp_grad_bound(layers, "tanh", lo, hi)


def test_mlp_bound_certifies_a_network_v():
    """End to end: lip_v from mlp_grad_bound of V = |net(x)| + eps; the level is sound on points."""
    rng = np.random.default_rng(6)
    net = random_mlp(rng, [2, 8, 1])
    # V = x^T P x + 0.05 tanh-net: a network perturbation of the quadratic, still a Lyapunov candidate
    def net_v(x):
        return quadratic_v(x) + 0.05 * mlp_apply(net, "tanh", x)[:, 0]

    def net_lip_v(centres, half):
        return quadratic_lip_v(centres, half) + 0.05 * ibp.mlp_grad_bound(net, "tanh", centres - half, centres + half)

    r = C.certify(linear_step, net_v, LO, HI, 0.2, lip_v=net_lip_v, lip_f=linear_lip_f, hole_level=0.2, refine=4,
                  batch_size=1024)
    assert r.level > 0.5 * C_STAR
    x = jnp.asarray(rng.uniform(LO, HI, (20000, 2)))
    with C.x64():
        v = np.asarray(net_v(x))
        dv = np.asarray(net_v(linear_step(x))) - v
    certified = (v < r.level) & (v > r.hole_level)
    assert certified.any() and np.all(dv[certified] < 0)


# ----------------------------------------------------------------------------- per-axis rules, host steps, laziness


def shift_step(x):
    """x_0 (a 'cart') is left alone, x_1 contracts: V = x_1^2 is zero on the whole set {x_1 = 0}."""
    return x * np.array([1.0, 0.5])


def slab_v(x):
    return x[:, 1] ** 2


def slab_bounds(centres, half, next_centres):
    """Exact per-axis bounds for V = x_1^2 under x_1' = x_1 / 2 (F's x_0 part moves no V)."""
    h = half[:, 1]
    v_gap = 2.0 * (jnp.abs(centres[:, 1]) + h) * h
    image_half = half * np.array([1.0, 0.5])
    image_v_gap = 2.0 * (jnp.abs(next_centres[:, 1]) + image_half[:, 1]) * image_half[:, 1]
    return C.CellBounds(v_gap, 1.5 * (jnp.abs(centres[:, 1]) + h) * h, image_half, image_v_gap)


def test_boundary_rule_per_axis():
    """A V that vanishes on a whole set reaches D's faces across x_0: the full rule gives c ~ 0, the rule on
    x_1 alone gives a set clipped by D on x_0, still sound (checked on points). F keeps x_0 exactly, so x_0
    is left out of the image test (the scalar image box F(x_i) +- L_F ||h|| leaves D on every face cell)."""
    kwargs = {"bounds_fn": slab_bounds, "hole_level": 0.01, "refine": C.Refine(4, (1,)),
              "image_axes": (False, True), "batch_size": 1024}
    full = C.certify(shift_step, slab_v, LO, HI, 0.1, **kwargs)
    per_axis = C.certify(shift_step, slab_v, LO, HI, 0.1, boundary_fails=(False, True), **kwargs)
    assert full.level <= 0.01 and full.failures.reason_counts()["boundary"] > 0
    assert 0.9 * HI[1] ** 2 < per_axis.level <= HI[1] ** 2
    boundary = per_axis.failures.reasons & C.REASON_BOUNDARY != 0
    assert np.all(np.abs(per_axis.failures.centres[boundary, 1]) + per_axis.failures.half[boundary, 1]
                  >= HI[1] - 1e-9)  # only the x_1 faces
    x = np.random.default_rng(8).uniform(LO, HI, (20000, 2))
    inside = (x[:, 1] ** 2 < per_axis.level) & (x[:, 1] ** 2 > 0.01)
    x_next = shift_step(x)
    assert inside.mean() > 0.5 and np.all(x_next[inside, 1] ** 2 < x[inside, 1] ** 2)
    assert np.all((x_next[inside] >= LO) & (x_next[inside] <= HI))


def drift_step(x):
    return x * np.array([1.0, 0.5]) + np.array([0.05, 0.0])  # x_0 drifts out of D


def test_image_axes_leave_an_axis_to_the_caller():
    kwargs = {"bounds_fn": slab_bounds, "hole_level": 0.01, "refine": C.Refine(3, (1,)),
              "boundary_fails": (False, True), "batch_size": 1024}
    checked = C.certify(drift_step, slab_v, LO, HI, 0.1, **kwargs)
    assumed = C.certify(drift_step, slab_v, LO, HI, 0.1, image_axes=(False, True), **kwargs)
    assert checked.level <= 0.02 and checked.failures.reason_counts()["image"] > 0  # the x_0 face fails
    assert assumed.level > 0.9 * HI[1] ** 2 and assumed.failures.reason_counts()["image"] == 0


def test_host_step_aux_and_fn_params_give_the_traced_result():
    """A HostStep (numpy, outside the float64 program) with per-cell aux, and V's matrix passed as traced
    fn_params, certify exactly what the traced step with constants does."""
    traced = certify_linear(0.1, refine=3)

    def host(centres):
        return centres @ A.T, np.full((len(centres), 1), L_A)

    def param_v(x, params):
        return jnp.einsum("ni,ij,nj->n", x, params, x)

    def aux_bounds(centres, half, next_centres, aux, params):
        radius = jnp.linalg.norm(half, axis=-1)
        image_radius = aux[:, 0] * radius
        image_half = jnp.broadcast_to(image_radius[:, None], half.shape)
        v_gap = quadratic_lip_v(centres, half) * radius
        image_v_gap = quadratic_lip_v(next_centres, image_half) * image_radius
        return C.CellBounds(v_gap, v_gap + image_v_gap, image_half, image_v_gap)

    hosted = C.certify(C.HostStep(host), param_v, LO, HI, 0.1, bounds_fn=aux_bounds, fn_params=P, hole_level=HOLE,
                       refine=3, batch_size=2048)
    assert hosted.level == pytest.approx(traced.level, rel=1e-12)
    assert hosted.n_evaluated == traced.n_evaluated and hosted.n_passed == traced.n_passed


def test_lazy_coarse_same_level_fewer_steps():
    def host(centres):
        return centres @ A.T, np.zeros((len(centres), 0))

    def bounds(centres, half, next_centres, aux):
        return C.LipschitzBounds(dip_lip_v, linear_lip_f)(centres, half, next_centres)

    bounds.value_gap = C.LipschitzBounds(dip_lip_v, linear_lip_f).value_gap
    kwargs = {"bounds_fn": bounds, "hole_level": HOLE, "batch_size": 256}
    # the dip caps the level well inside D: most coarse cells lie above it and never need a step
    eager = C.certify(C.HostStep(host), dip_v, LO, HI, 0.1, refine=C.Refine(3), **kwargs)
    lazy = C.certify(C.HostStep(host), dip_v, LO, HI, 0.1, refine=C.Refine(3, lazy_coarse=True), **kwargs)
    assert lazy.level == pytest.approx(eager.level, rel=1e-12) and lazy.level > HOLE
    assert eager.evaluated_by_depth[0] == math.prod(eager.grid_shape)
    assert lazy.evaluated_by_depth[0] < 0.5 * eager.evaluated_by_depth[0]  # the coarse cells it never stepped
    assert lazy.evaluated_by_depth[1:] == eager.evaluated_by_depth[1:]  # the same refinement
    skipped = lazy.failures.reasons == C.REASON_UNEVALUATED
    assert skipped.sum() > 0 and np.all(lazy.failures.lower[skipped] >= lazy.level)
    with pytest.raises(ValueError, match="value_gap"):
        C.certify(linear_step, quadratic_v, LO, HI, 0.5, bounds_fn=lambda c, h, n: None,
                  refine=C.Refine(1, lazy_coarse=True))


def test_projected_squared_distance_bound_against_autodiff():
    """V(x) = ||phi(x) - phi(Px)||^2 + eps ||x - Px||^2 with P keeping axes 0 and 2: the signed gradient
    interval holds on sampled points, is tight on small boxes, and is exactly 0 on boxes in the set {Px = x}."""
    rng = np.random.default_rng(9)
    d, eps = 4, 1e-2
    layers = random_mlp(rng, [d, 12, 12, 6])
    kept = np.array([True, False, True, False])
    with C.x64():
        def v_set(x):
            phi = mlp_apply(layers, "tanh", x)
            phi_p = mlp_apply(layers, "tanh", jnp.where(kept, x, 0.0))
            return jnp.sum((phi - phi_p) ** 2) + eps * jnp.sum(jnp.where(kept, 0.0, x) ** 2)

        grad = jax.vmap(jax.grad(v_set))
        for half_width, max_ratio in [(0.01, 10.0), (0.3, None)]:
            lo, hi, points = sample_boxes(rng, 12, 200, d, half_width)
            g_lo, g_hi = ibp.projected_squared_distance_grad_bound(layers, "tanh", lo, hi, kept, eps, signed=True)
            g = np.asarray(grad(jnp.asarray(points.reshape(-1, d)))).reshape(12, 200, d)
            assert np.all((np.asarray(g_lo)[:, None] <= g) & (g <= np.asarray(g_hi)[:, None]))
            norm = np.asarray(ibp.projected_squared_distance_grad_bound(layers, "tanh", lo, hi, kept, eps))
            sampled = np.linalg.norm(g, axis=-1).max(1)
            assert np.all(norm >= sampled)
            if max_ratio is not None:
                assert np.all(norm <= max_ratio * sampled + 1e-12), (norm / sampled).max()
        on_set = np.where(kept, rng.uniform(-1, 1, (5, d)), 0.0)
        flat = ibp.projected_squared_distance_grad_bound(layers, "tanh", on_set, on_set, kept, eps, per_axis=True)
        np.testing.assert_array_equal(np.asarray(flat), 0.0)


def test_abs_mlp_grad_interval_against_autodiff():
    rng = np.random.default_rng(10)
    d = 3
    layers = random_mlp(rng, [d, 10, 1])
    with C.x64():
        grad = jax.vmap(jax.grad(lambda x: jnp.abs(mlp_apply(layers, "tanh", x)[0])))
        lo, hi, points = sample_boxes(rng, 24, 200, d, 0.2)
        g_lo, g_hi = ibp.abs_mlp_grad_interval(layers, "tanh", jnp.asarray(lo), jnp.asarray(hi))
        g = np.asarray(grad(jnp.asarray(points.reshape(-1, d)))).reshape(24, 200, d)
    assert np.all((np.asarray(g_lo)[:, None] <= g + 1e-12) & (g <= np.asarray(g_hi)[:, None] + 1e-12))
    f = np.asarray(mlp_apply(layers, "tanh", points))[..., 0]
    one_sign = (f.min(1) > 0) | (f.max(1) < 0)
    assert one_sign.any() and (~one_sign).any()  # both branches were exercised


def test_witnesses_bound_the_level_and_the_floor_stops_the_search():
    """Centres where V does not decrease are witnesses: no cell holding them passes, so the level ends at or
    below the lowest V among them. A level_floor above the level stops the search once the level is sure
    to end below it: a lower (still sound) level, fewer evaluations."""
    kwargs = {"lip_v": dip_lip_v, "lip_f": linear_lip_f, "hole_level": HOLE, "refine": 4, "batch_size": 1024}
    full = C.certify(linear_step, dip_v, LO, HI, 0.1, **kwargs)
    assert math.isfinite(full.witness_level) and full.level <= full.witness_level
    assert not full.stopped_at_floor
    stopped = C.certify(linear_step, dip_v, LO, HI, 0.1, level_floor=2 * full.witness_level, **kwargs)
    assert stopped.stopped_at_floor and stopped.level <= full.level
    assert stopped.n_evaluated < full.n_evaluated
