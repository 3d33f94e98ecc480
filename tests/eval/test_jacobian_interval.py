"""Centred Jacobian intervals against sampled truth and the closed form of a linear system.

The maps here are numpy host steps (no MJX): a stable linear map, whose quadratic Lyapunov function's
largest certifiable sublevel set in a box is known, and a smooth nonlinear one for the bounds' soundness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sacla_jax.eval import certificate as CE
from sacla_jax.eval import certify as C
from sacla_jax.eval import jacobian_interval as JI
from sacla_jax.eval import rest_point as RP

A = np.array([[0.9, 0.2], [-0.15, 0.85]])
LO, HI = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
SPACING = 0.25


def linear(x):
    return x @ A.T


def wavy(x):
    return x @ A.T + 0.05 * np.sin(3.0 * x[:, ::-1])


def quadratic():
    p = C.solve_discrete_lyapunov(A, np.eye(2))
    return p, RP.QuadraticParams(jnp.asarray(p), jnp.zeros(2))


def bounds_and_aux(step, centres, half):
    """CentredBounds on cells (centres, half) and the host step's aux, with the table of the SPACING grid."""
    shape, coarse_half = C.grid_shape_and_half(LO, HI, SPACING)
    table = CE.JacobianTable(step, LO, shape, coarse_half, 1.5, 0.01)
    x_next, aux = JI.centred_host_step(step, table, LO, coarse_half, shape, 16.0)(centres)
    return x_next, aux


def test_centred_bounds_hold_over_sampled_cells_of_a_nonlinear_map():
    rng = np.random.default_rng(0)
    _, params = quadratic()
    centres = rng.uniform(-0.8, 0.8, (200, 2))
    half = rng.uniform(0.002, 0.06, (200, 2))
    x_next, aux = bounds_and_aux(wavy, centres, half)
    with jax.enable_x64(True):
        b = JI.CentredBounds(RP.QuadraticGradInterval())(jnp.asarray(centres), jnp.asarray(half),
                                                           jnp.asarray(x_next), jnp.asarray(aux), params)
        dv_gap, image_half = np.asarray(b.dv_gap), np.asarray(b.image_half)

    def dv(x):
        return RP.quadratic_values(params, wavy(x)) - RP.quadratic_values(params, x)

    for _ in range(50):
        x = centres + half * rng.uniform(-1, 1, centres.shape)
        assert np.all(np.abs(dv(x) - dv(centres)) <= dv_gap)
        assert np.all(np.abs(wavy(x) - x_next) <= image_half)


@pytest.mark.parametrize("a, most", [(A, 0.6), (np.array([[0.2, 1.0], [-0.8, 0.1]]), 0.25)])
def test_centred_bounds_are_tighter_than_the_split_rule_near_the_equilibrium(a, most):
    """For a linear map d dV/dx = 2 (A^T P A - P) x = -2 x: the centred margin is near that, the split rule's
    |J - I| G' term is not, the less so the further A is from I (the second map: a fast rotation)."""
    p = C.solve_discrete_lyapunov(a, np.eye(2))
    params = RP.QuadraticParams(jnp.asarray(p), jnp.zeros(2))
    centres = np.array([[0.05, -0.03], [0.2, 0.1], [-0.4, 0.3]])
    half = np.full((3, 2), 0.01)
    x_next, aux = bounds_and_aux(lambda x: x @ a.T, centres, half)
    d = 2
    db = np.broadcast_to(np.abs(a - np.eye(2)) * 1.5, (3, d, d)).reshape(3, d * d)
    split_aux = np.concatenate([db, aux[:, 2 * d * d:]], -1)
    with jax.enable_x64(True):
        args = (jnp.asarray(centres), jnp.asarray(half), jnp.asarray(x_next))
        centred = np.asarray(JI.CentredBounds(RP.QuadraticGradInterval())(*args, jnp.asarray(aux), params).dv_gap)
        split = np.asarray(CE.SplitBounds(RP.QuadraticGradInterval())(*args, jnp.asarray(split_aux), params).dv_gap)
    true_gap = np.sum(2.0 * (np.abs(centres) + half) * half, -1)  # sup |-2 x . dx| over the cell, per axis
    assert np.all(centred >= 0.99 * true_gap)
    assert np.all(centred < most * split), centred / split


def certify_linear(bounds_fn, host_step, hole, max_evaluations=60_000):
    _, params = quadratic()
    return C.certify(C.HostStep(host_step), RP.QuadraticV(), LO, HI, SPACING, bounds_fn=bounds_fn,
                     hole_level=hole, refine=C.Refine(6, None, max_evaluations, lazy_coarse=True),
                     fn_params=params, batch_size=1024)


def test_linear_system_certifies_nearly_the_largest_sublevel_set_in_the_box():
    """V = x^T P x decreases everywhere along x' = A x, so the largest certifiable {V < c} in D = [-1, 1]^2 is
    the largest inside D: c* = min_j 1 / (P^-1)_jj (V's minimum over the faces x_j = +-1)."""
    p, _ = quadratic()
    c_star = float(np.min(1.0 / np.diag(np.linalg.inv(p))))
    shape, coarse_half = C.grid_shape_and_half(LO, HI, SPACING)
    table = CE.JacobianTable(linear, LO, shape, coarse_half, 1.5, 0.01)
    host = JI.centred_host_step(linear, table, LO, coarse_half, shape, 16.0)
    cert = certify_linear(JI.CentredBounds(RP.QuadraticGradInterval()), host, hole=0.02 * c_star)
    assert cert.level <= c_star * (1 + 1e-9)
    assert cert.level >= 0.9 * c_star, (cert.level, c_star)


@pytest.mark.parametrize("factor", [1.5])
def test_the_spread_table_measures_the_jacobian_range_of_each_coarse_cell(factor):
    shape, coarse_half = C.grid_shape_and_half(LO, HI, SPACING)
    table = CE.JacobianTable(wavy, LO, shape, coarse_half, factor, 4e-4)
    cell = int(np.ravel_multi_index((3, 5), shape))
    spread = table.spread([cell])[0]
    lo_corner = LO + 2 * coarse_half * np.array([3, 5])
    # dF/dx of wavy: A + 0.15 cos(3 x_other) on the anti-diagonal; its range over the cell, from a fine mesh
    mesh = lo_corner + 2 * coarse_half * np.stack(np.meshgrid(*[np.linspace(0, 1, 41)] * 2), -1).reshape(-1, 2)
    off = 0.15 * np.cos(3.0 * mesh[:, ::-1])
    exact = np.array([[0.0, np.ptp(off[:, 0])], [np.ptp(off[:, 1]), 0.0]])
    np.testing.assert_allclose(spread, factor * exact, atol=1e-3)
    assert table.n_stencil == 4 + 1  # the cell's corners and centre, each once
