"""The rest-point reference against independent answers: the exact gradient intervals of a quadratic,
the rest point of affine maps, the witness bound, the scalar LQR's closed form, and on the MJX pendulum
its linearisation's kinematics and the rest point the asset's geometry predicts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sacla_jax.eval import certify as C
from sacla_jax.eval import rest_point as RP


def test_quadratic_gradient_interval_holds_the_gradients_of_the_box_and_is_tight():
    rng = np.random.default_rng(1)
    m = rng.normal(size=(3, 3))
    params = RP.QuadraticParams(jnp.asarray(m @ m.T), jnp.asarray(rng.normal(size=3)))
    mid, half = rng.normal(size=(50, 3)), rng.uniform(0.01, 0.5, (50, 3))
    with jax.enable_x64(True):
        p64 = RP.QuadraticParams(jnp.asarray(params.p, jnp.float64), jnp.asarray(params.centre, jnp.float64))
        g_lo, g_hi = map(np.asarray, RP.QuadraticGradInterval()(jnp.asarray(mid - half), jnp.asarray(mid + half), p64))
        grad = jax.vmap(jax.grad(lambda x: RP.QuadraticV()(x[None], p64)[0]))
        for _ in range(20):
            x = mid + half * rng.uniform(-1, 1, mid.shape)
            g = np.asarray(grad(jnp.asarray(x)))
            assert np.all((g >= g_lo) & (g <= g_hi))
        # at the box's corners the sign pattern of |P| is attained axis by axis: the interval is exact
        corner = mid + half * np.sign(np.asarray(params.p))[0]
        g0 = np.asarray(grad(jnp.asarray(corner)))[:, 0]
        np.testing.assert_allclose(g0, g_hi[:, 0], rtol=1e-9, atol=1e-9)


def test_rest_point_of_an_affine_contraction():
    a = np.array([[0.9, 0.2], [-0.1, 0.7]])
    b = np.array([0.3, -0.2])
    rest = RP.find_rest_point(lambda x: x @ a.T + b, np.zeros(2), steps=5)
    np.testing.assert_allclose(rest.x, np.linalg.solve(np.eye(2) - a, b), atol=1e-9)
    np.testing.assert_allclose(rest.jacobian, a, atol=1e-8)
    assert rest.settled and rest.spectral_radius == pytest.approx(np.abs(np.linalg.eigvals(a)).max())


def test_a_drift_has_no_rest_point():
    rest = RP.find_rest_point(lambda x: x + np.array([0.01, 0.0]), np.zeros(2), steps=5)
    assert not rest.settled and rest.residual == pytest.approx(0.01)


def test_lqr_gain_scalar_closed_form():
    # x' = a x + b u, cost q x^2 + r u^2: p solves p = q + a^2 p r / (r + b^2 p), k = a b p / (r + b^2 p)
    a, b, q, r = 1.2, 0.5, 1.0, 2.0
    c2 = b * b
    p = ((q * c2 + r * (a * a - 1)) + np.sqrt((q * c2 + r * (a * a - 1)) ** 2 + 4 * c2 * q * r)) / (2 * c2)
    k = RP.lqr_gain([[a]], [[b]], [[q]], [[r]])
    np.testing.assert_allclose(k, [[a * b * p / (r + c2 * p)]], rtol=1e-9)
    assert abs(a - b * k[0, 0]) < 1  # the closed loop is stable although a > 1


def test_level_upper_bound_finds_the_lowest_failing_sample():
    # x' = 0.5 x inside |x| < 1, x' = x beyond: V = x^2 decreases only inside, so no level above 1 holds
    step = lambda x: np.where(np.abs(x) < 1.0, 0.5 * x, x)  # noqa: E731
    v = lambda x: np.sum(x**2, -1)  # noqa: E731
    x = np.linspace(-2, 2, 401)[:, None]
    c_up, x_up = RP.level_upper_bound(step, v, np.array([-2.0]), np.array([2.0]), 0.0, x)
    assert c_up == pytest.approx(1.0) and abs(x_up[0]) == pytest.approx(1.0)
    # a hole above the failing samples' V leaves nothing to fail; an image leaving D fails too
    assert RP.level_upper_bound(step, v, np.array([-2.0]), np.array([2.0]), 4.0, x)[0] == np.inf
    flip = lambda x: -0.9 * x  # noqa: E731  (V falls, but from x > 1/0.9 the step leaves D = [-1, 2])
    c_out, _ = RP.level_upper_bound(flip, v, np.array([-1.0]), np.array([2.0]), 0.0, np.linspace(-1, 2, 301)[:, None])
    assert c_out == pytest.approx(1.12**2)


# ----------------------------------------------------------------------------- on the MJX pendulum


@pytest.fixture(scope="module")
def pendulum_lqr(pendulum):
    """The env's linearisation at the upright state and a full-state LQR of it (Q by D's half widths)."""
    from sacla_jax.eval import certificate as CE

    a, b = RP.linearise(pendulum)
    lo, hi = CE.domain(CE.describe(pendulum))
    return a, b, RP.lqr_gain(a, b, np.diag(1.0 / (0.5 * (hi - lo)) ** 2), np.eye(1))


def test_linearisation_has_the_step_s_kinematics(pendulum, pendulum_lqr):
    a, b, _ = pendulum_lqr
    dt = pendulum.dt
    assert a[0, 2] == pytest.approx(dt, rel=0.05) and a[1, 3] == pytest.approx(dt, rel=0.05)  # x += dt x_dot
    assert a[0, 0] == pytest.approx(1.0, abs=1e-3) and np.all(np.abs(a[1:, 0]) < 1e-3)  # the cart's place is free
    assert a[1, 1] > 1.0  # the upright pole falls
    assert b[2, 0] > 0 > b[3, 0]  # a push right speeds the cart and tips the pole back
    assert np.abs(np.linalg.eigvals(a)).max() > 1.0


def test_rest_point_of_a_biased_lqr_and_its_quadratic(pendulum, pendulum_lqr):
    """clip(bias - K x): at rest the velocities and the action are 0, and the pole balances where its centre
    of mass is above the hinge: the asset's pole runs from (0, 0, 0) to (0.001, 0, 0.6), so |theta*| =
    atan(0.001 / 0.6) (not 0), and the action 0 = bias - K_x x* - K_theta theta* places the cart."""
    from sacla_jax.eval import certificate as CE

    a, b, k = pendulum_lqr
    params = RP.linear_policy_params(k, [0.1])
    step = CE.closed_loop(pendulum, RP.LinearPolicy(), params, 16)
    rest = RP.find_rest_point(step, np.zeros(4))
    assert rest.settled
    theta = rest.x[1]
    assert abs(theta) == pytest.approx(np.arctan(0.001 / 0.6), rel=1e-2)
    np.testing.assert_allclose(rest.x, [(0.1 - k[0, 1] * theta) / k[0, 0], theta, 0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(rest.jacobian, a - b @ k, atol=5e-3)  # unsaturated: the linear closed loop
    assert rest.spectral_radius < 1.0
    desc = CE.describe(pendulum)
    lo, hi = CE.domain(desc)
    p = C.solve_discrete_lyapunov(rest.jacobian, np.diag(1.0 / (0.5 * (hi - lo)) ** 2))
    qp = RP.QuadraticParams(jnp.asarray(p), jnp.asarray(rest.x))
    hole = RP.rest_hole_level(qp, desc)
    samples = rest.x + np.random.default_rng(0).normal(size=(2048, 4)) * 0.02
    c_up, _ = RP.level_upper_bound(step, lambda x: RP.quadratic_values(qp, x), lo, hi, hole, samples)
    assert c_up > 2 * hole  # near x* the smooth controller contracts V_rest beyond the tolerance box


def test_a_policy_blind_to_the_cart_has_no_rest_point_in_the_domain(pendulum, pendulum_lqr):
    """Without the cart gains the pole falls: the closed loop comes to rest on the stops (hinge and rail),
    outside D, and no certificate is attempted."""
    from sacla_jax.eval import certificate as CE

    _, _, k = pendulum_lqr
    blind = RP.linear_policy_params(k * np.array([[0.0, 1.0, 0.0, 1.0]]))
    res = RP.certify_rest_point(pendulum, RP.LinearPolicy(), blind,
                                points=np.zeros((3, 4)), settings=CE.Settings(batch_size=16))
    assert res.c_cert == 0.0 and res.certificate is None
    assert res.reason == "the rest point lies outside D"
    assert res.rest.x[1] == pytest.approx(np.pi / 2, abs=0.01) and abs(res.rest.x[0]) > 0.9


# ----------------------------------------------------------------------------- the contracting P and the z frame


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contracting_lyapunov_matrix_makes_every_direction_fall_like_the_slowest_mode(seed):
    """A^T P A = r^2 (P - Q), r = sqrt(rho(A)): x^T A^T P A x <= r^2 x^T P x at every x, exactly; A's own
    Lyapunov matrix (r = 1) contracts a non-normal A's weakest direction by much less."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(4, 4))
    a = 0.97 * a / np.abs(np.linalg.eigvals(a)).max()
    a[0, 3] += 5.0  # strongly non-normal
    a = 0.97 * a / np.abs(np.linalg.eigvals(a)).max()
    q = np.diag([1.0, 0.25, 0.25, 0.25])
    p = RP.contracting_lyapunov_matrix(a, q)
    r2 = 0.97
    np.testing.assert_allclose(a.T @ p @ a, r2 * (p - q), rtol=1e-8, atol=1e-8 * np.abs(p).max())
    x = rng.normal(size=(2000, 4))
    v = np.einsum("ni,ij,nj->n", x, p, x)
    v_next = np.einsum("ni,ij,nj->n", x @ a.T, p, x @ a.T)
    assert np.all(v_next <= r2 * v * (1 + 1e-9))
    p1 = C.solve_discrete_lyapunov(a, q)
    worst = np.max(np.einsum("ni,ij,nj->n", x @ a.T, p1, x @ a.T) / np.einsum("ni,ij,nj->n", x, p1, x))
    assert worst > r2  # with A itself some direction falls by less than 1 - r^2
    with pytest.raises(ValueError, match="stable"):
        RP.contracting_lyapunov_matrix(1.01 * a / 0.97, q)


def test_whitening_turns_v_rest_into_the_squared_norm_and_its_largest_ball_touches_d():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(4, 4))
    p = m @ m.T + 0.1 * np.eye(4)
    centre = np.array([0.1, -0.2, 0.0, 0.3])
    lo, hi = np.array([-1.0, -2.0, -2.0, -1.5]), np.array([1.0, 2.0, 2.0, 1.5])
    params = RP.QuadraticParams(jnp.asarray(p), jnp.asarray(centre))
    white = RP.Whitening.of(params, lo, hi)
    centre = white.centre  # x* as params hold it
    x = centre + rng.normal(size=(500, 4))
    z = (x - centre) @ white.to_z
    np.testing.assert_allclose(np.sum(z**2, -1), RP.quadratic_values(params, x), rtol=1e-10)
    np.testing.assert_allclose(white.to_state(z), x, atol=1e-10)
    # the ellipsoid {V_rest <= level_inside}: inside D, touching a face (its extreme points along each axis)
    c = white.level_inside
    extent = np.sqrt(c * np.diag(np.linalg.inv(np.asarray(params.p, float))))  # max |x_j - x*_j| over the ellipsoid
    assert np.all(centre + extent <= hi + 1e-9) and np.all(centre - extent >= lo - 1e-9)
    assert np.isclose(np.minimum(hi - centre - extent, centre - extent - lo).min(), 0.0, atol=1e-9)
    # a linear step in z is L^T A L^-T
    a = 0.5 * rng.normal(size=(4, 4))
    z_step = white.z_step(lambda xs: centre + (xs - centre) @ a.T)
    np.testing.assert_allclose(z_step(z), z @ (white.to_z.T @ a @ white.to_x.T).T, atol=1e-9)


def _cloud(lo, hi, centre):
    return centre + np.random.default_rng(0).normal(size=(20000, len(lo))) * 0.05 * (hi - lo) / 2


def test_lqr_rest_point_certificate_reaches_beyond_the_hole_and_is_sound(pendulum, pendulum_lqr):
    """The MJX pendulum under its full-state LQR: the z-frame certificate passes the hole by far, stays below
    the largest ellipsoid in D and the sampled witness bound, and one true step lowers V_rest at sampled
    points of the certified shell (a small budget: 2x the hole; the default one reaches 8x, 97 % of the
    largest ellipsoid in D)."""
    from sacla_jax.eval import certificate as CE

    _, _, k = pendulum_lqr
    params = RP.linear_policy_params(k)
    res = RP.certify_rest_point(pendulum, RP.LinearPolicy(), params, points=np.zeros((1, 4)),
                                settings=CE.Settings(max_evaluations=120_000), witness_sample=_cloud)
    assert res.c_cert > 1.5 * res.hole_level, res.reason  # 2.0x at this budget, 8x at the default
    assert res.c_cert <= res.counts["level_inside_domain"] and res.c_cert <= res.witness_level
    assert res.witness_level > 2 * res.hole_level
    qp = RP.QuadraticParams(jnp.asarray(res.p), jnp.asarray(res.rest.x))
    step = CE.closed_loop(pendulum, RP.LinearPolicy(), params, 4096)
    white = RP.Whitening.of(qp, res.lo, res.hi)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(20000, 4))
    z *= np.sqrt(rng.uniform(res.hole_level, res.c_cert, (len(z), 1))) / np.linalg.norm(z, axis=1, keepdims=True)
    x = white.to_state(z)
    v, v_next = RP.quadratic_values(qp, x), RP.quadratic_values(qp, step(x))
    assert np.all(v_next < v)
    assert np.all((x >= res.lo) & (x <= res.hi))


class FlippedOutsideBand:
    """The LQR within |theta - theta_c| <= width, its sign flipped (pushing the pole over) beyond."""

    def __call__(self, params, x):
        linear = params["bias"] - x @ params["K"].T
        inside = jnp.abs(x[:, 1:2] - params["theta_c"]) <= params["width"]
        return jnp.clip(jnp.where(inside, linear, -linear), -1.0, 1.0)

    def __hash__(self):
        return hash(type(self))

    def __eq__(self, other):
        return type(other) is type(self)


def test_a_sampled_witness_at_the_hole_skips_the_search(pendulum, pendulum_lqr):
    """A policy that rests like the LQR but pushes the pole over just outside the tolerance band: the
    witness sample finds a state just above the hole's level where V_rest does not fall, so no search runs
    and nothing beyond the hole is claimed."""
    _, _, k = pendulum_lqr
    params = {**RP.linear_policy_params(k), "theta_c": jnp.float32(-0.00167), "width": jnp.float32(0.0102)}
    res = RP.certify_rest_point(pendulum, FlippedOutsideBand(), params, points=np.zeros((1, 4)),
                                witness_sample=_cloud)
    assert res.rest.settled and res.rest.spectral_radius < 1.0
    assert res.hole_level < res.witness_level <= 1.01 * res.hole_level
    assert res.c_cert == 0.0 and res.certificate is None and res.counts == {"search_skipped": True}
    assert "nothing beyond the hole can be certified" in res.reason and res.shares["all"] == 0.0
