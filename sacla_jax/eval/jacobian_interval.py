"""Centred Jacobian intervals: a tighter bounds_fn for certificates split on every axis.

certificate.SplitBounds bounds d dV/dx = J^T grad V(F(x)) - grad V(x) through |J - I| <= Db, a magnitude:
the product Db^T G' stays of the size of a step's Jacobian times grad V however small the cell, while the
true d dV/dx near the equilibrium is of the size of dV's own gradient (for a quadratic V and a linear F it is
-2 Q x exactly). Here J is an interval centred where it is measured,

    J in Jc_i +- E_c,   Jc_i = dF/dx at the cell's centre (central differences, every evaluated cell),
                        E_c = factor x the elementwise spread (max - min) of dF/dx over the coarse cell's
                              stencil, its 2^d corners and centre (certificate.JacobianTable.spread),
                              inherited by its refined cells,

and the decrease margin is the interval product [J]^T [grad V]_image - [grad V]_cell, evaluated per axis:
the signs of Jc and of grad V survive, so the two gradients cancel where they do. The spread is the one
estimated input (as Db is for SplitBounds): a stencil that misses the Jacobian's extremes in a coarse cell
certifies too much, which a level above the sampled witness bound (rest_point.level_upper_bound) or the
rollout audit exposes. F(C) lies in F(x_i) +- ((|Jc| + E)(h + u) + 2 rho).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from sacla_jax.eval import certificate as CE
from sacla_jax.eval import certify as C


def _interval_product(a_lo, a_hi, b_lo, b_hi):
    products = jnp.stack([a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi])
    return products.min(0), products.max(0)


@dataclasses.dataclass(frozen=True)
class CentredBounds:
    """The core's bounds_fn from centred Jacobian intervals (module docstring). grad_interval(lo, hi, params)
    -> signed intervals of grad V over boxes (rigorous). aux (n, 2 d^2 + d): Jc (d, d), E (d, d), rho (d,)."""

    grad_interval: Callable

    def value_gap(self, centres, half, params):
        reach = half + CE.F32_EPS * jnp.abs(centres)
        g_lo, g_hi = self.grad_interval(centres - reach, centres + reach, params)
        return jnp.sum(CE._abs_max(g_lo, g_hi) * half, -1)

    def __call__(self, centres, half, next_centres, aux, params):
        n, d = centres.shape
        jc = aux[:, :d * d].reshape(n, d, d)
        spread = aux[:, d * d:2 * d * d].reshape(n, d, d)
        rho = aux[:, 2 * d * d:]
        rounding = CE.F32_EPS * jnp.abs(centres)
        reach = half + rounding
        g_lo, g_hi = self.grad_interval(centres - reach, centres + reach, params)
        g_cell = CE._abs_max(g_lo, g_hi)
        image_half = jnp.einsum("nkj,nj->nk", jnp.abs(jc) + spread, reach) + 2.0 * rho
        gi_lo, gi_hi = self.grad_interval(next_centres - image_half, next_centres + image_half, params)
        g_image = CE._abs_max(gi_lo, gi_hi)
        # (J^T g')_j = sum_k J_kj g'_k over the intervals J_kj in jc +- spread, g'_k in [gi_lo, gi_hi]
        p_lo, p_hi = _interval_product(jc - spread, jc + spread, gi_lo[:, :, None], gi_hi[:, :, None])
        lam = CE._abs_max(p_lo.sum(1) - g_hi, p_hi.sum(1) - g_lo)
        v_gap = jnp.sum(g_cell * half, -1)
        dv_gap = jnp.sum(lam * reach, -1) + jnp.sum(g_cell * rounding, -1) + 2.0 * jnp.sum(g_image * rho, -1)
        return C.CellBounds(v_gap, dv_gap, image_half, jnp.sum(g_image * image_half, -1))


def centred_host_step(step: Callable, table: CE.JacobianTable, lo, coarse_half, shape, round_eps: float):
    """A HostStep function for CentredBounds: (F(x_i), [Jc_i, E_c, rho_i]) per cell centre."""

    def host_step(centres):
        n, d = centres.shape
        x_next = step(centres)
        jc = CE.central_jacobians(step, centres, table.delta)
        spread = table.spread(CE.coarse_index(centres, lo, coarse_half, shape))
        rho = round_eps * CE.F32_EPS * (np.abs(x_next) + 1.0)
        return x_next, np.concatenate([jc.reshape(n, d * d), spread.reshape(n, d * d), rho], -1)

    return host_step
