"""The rest-point reference certificate: what a quadratic V certifies of a policy's closed loop.

V_set(x) = V(x, g(x)) ignores the cart, so {V_set < c} is a cylinder over every cart state in D. A
learned policy that stabilises the pole THROUGH the cart (its regulated block alone is unstable, the full
closed loop is not) cannot make such a V decrease near the equilibrium set: at theta = theta_dot = 0 with
the cart off its rest point the policy tilts the pole, and V_set rises from 0. This module measures the
policy apart from the learned V: find the closed loop's rest point x* (F(x*) = x*, all axes), linearise
F there (A = dF/dx), solve the discrete Lyapunov equation of A / r, r = sqrt(rho(A)), (A / r)^T P (A / r)
- P = -Q (contracting_lyapunov_matrix: V falls by at least 1 - r^2 of itself a step on the linearisation,
in every direction), and certify the sublevel set {V_rest < c} of V_rest(x) = (x - x*)^T P (x - x*) with
the grid certifier (eval/certify.py) on every axis: in the coordinates z = (x - x*) L, P = L L^T, where
V_rest = |z|^2 and its sublevel sets are balls (Whitening), every z axis is split, the image box is checked
on every axis (no assumption on the cart) and the level stays inside D (the largest ellipsoid in D caps it).

- Q = diag(1 / w_j^2), w the half widths of D: each axis weighed by its range, so P does not favour an axis
  by its units alone.
- Exact gradient bounds: grad V_rest = 2 z is linear, so over a box m +- r it lies in 2 m +- 2 r (widened
  by a few float64 eps; QuadraticGradInterval with P = I). F's Jacobian in z, L^T (dF/dx) L^-T, enters as
  centred intervals (jacobian_interval.CentredBounds: the one estimated input, the stencil's spread over
  each coarse z cell); float32 rounding of F and of the cells' states is mapped into z.
- The hole: V_rest <= c_hole, c_hole = the largest V_rest over x* + the basin's tolerance box on the
  regulated axes (the cart at x*). Inside it the linearisation decides: rho(A) < 1 and P > 0 make x* locally
  asymptotically stable, so the set certified is a region of attraction of x* given F's bound.
A policy without a rest point (a limit cycle, a drifting cart) or with rho(A) >= 1 gets no certificate,
and the reason says which.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from sacla_jax.eval import certificate as CE
from sacla_jax.eval import certify as C
from sacla_jax.eval import jacobian_interval as JI

GRAD_WIDEN = 1e-12  # relative widening of the float64 gradient intervals (their rounding is ~1e-16)


# ----------------------------------------------------------------------------- linear algebra


class RestPoint(NamedTuple):
    """x* (d,), whether the rollout settled there, the residual |F(x*) - x*|_inf, and A = dF/dx at x*."""

    x: np.ndarray
    settled: bool
    residual: float
    jacobian: np.ndarray

    @property
    def spectral_radius(self) -> float:
        return float(np.abs(np.linalg.eigvals(self.jacobian)).max())


def find_rest_point(step: Callable, start, steps: int = 2000, newton: int = 3, tol: float = 1e-4,
                    fd_step: float = 1e-3) -> RestPoint:
    """Roll F (host, (n, d) -> (n, d)) out from `start` (d,) for `steps`, then refine by Newton steps on
    F(x) - x with central-difference Jacobians, each kept only if it lowers the residual (a near-singular
    J - I, as on a free cart axis, must not throw x away). settled: the residual is below tol (per axis)."""
    x = np.asarray(start, float)[None]
    for _ in range(steps):
        x = step(x)
    delta = np.full(x.shape[1], fd_step)
    residual = np.abs(step(x)[0] - x[0]).max()
    for _ in range(newton):
        if not residual > 0:
            break
        jac = CE.central_jacobians(step, x, delta)[0]
        try:
            trial = x - np.linalg.solve(jac - np.eye(len(jac)), step(x)[0] - x[0])[None]
        except np.linalg.LinAlgError:
            break
        trial_residual = np.abs(step(trial)[0] - trial[0]).max()
        if not trial_residual < residual:
            break
        x, residual = trial, trial_residual
    residual = float(np.abs(step(x)[0] - x[0]).max())
    jac = CE.central_jacobians(step, x, delta)[0]
    return RestPoint(x[0], bool(residual < tol), residual, jac)


def contracting_lyapunov_matrix(a, q) -> np.ndarray:
    """P of (A / r)^T P (A / r) - P = -Q with r = sqrt(rho(A)) (rho < 1): then A^T P A = r^2 (P - Q), so on
    the linearisation x^T P x falls by at least the fraction 1 - r^2 a step, in every direction. The
    equation of A itself (r = 1) may leave a direction in which V barely falls, which no finite grid can
    certify; here the weakest direction contracts like the slowest mode, halfway to 1 in log scale."""
    a = np.asarray(a, float)
    rho = float(np.abs(np.linalg.eigvals(a)).max())
    if not rho < 1.0:
        raise ValueError(f"contracting_lyapunov_matrix: A must be stable, its spectral radius is {rho:.4g}")
    return C.local_certificate(a / math.sqrt(rho) if rho > 0 else a, q).P


def lqr_gain(a, b, q, r, iterations: int = 5000, tol: float = 1e-12) -> np.ndarray:
    """K of the discrete LQR u = -K x for x' = A x + B u with costs x^T Q x + u^T R u (Riccati iteration)."""
    a, b, q, r = (np.asarray(m, float) for m in (a, b, q, r))
    p = q.copy()
    for _ in range(iterations):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p_next = q + a.T @ p @ (a - b @ k)
        if np.abs(p_next - p).max() <= tol * max(1.0, np.abs(p).max()):
            break
        p = p_next
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


@dataclasses.dataclass(frozen=True)
class LinearPolicy:
    """clip(bias - x K^T, -1, 1): policy(params {"K": (a, d), "bias": (a,)}, x (n, d)) -> (n, a); hashable,
    so its compiled closed-loop step is cached like the actor's."""

    def __call__(self, params, x):
        return jnp.clip(params["bias"] - x @ params["K"].T, -1.0, 1.0)


def linear_policy_params(k, bias=None):
    k = np.asarray(k, np.float32)
    bias = np.zeros(len(k), np.float32) if bias is None else np.asarray(bias, np.float32)
    return {"K": jnp.asarray(k), "bias": jnp.asarray(bias)}


def linearise(env, at=None, delta: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of one env step x' = step(x, u) at state `at` (default 0) and u = 0, by central differences
    through the float32 step (the env's action units)."""
    env = getattr(env, "unwrapped", env)
    d, m = int(env.observation_size), int(env.action_size)
    at = np.zeros(d) if at is None else np.asarray(at, float)
    zero = linear_policy_params(np.zeros((m, d)))
    a = CE.central_jacobians(CE.closed_loop(env, LinearPolicy(), zero, 16), at[None], np.full(d, delta))[0]
    columns = []
    for j in range(m):
        push = np.eye(m)[j] * delta
        plus = CE.closed_loop(env, LinearPolicy(), linear_policy_params(np.zeros((m, d)), push), 16)(at[None])[0]
        minus = CE.closed_loop(env, LinearPolicy(), linear_policy_params(np.zeros((m, d)), -push), 16)(at[None])[0]
        columns.append((plus - minus) / (2 * delta))
    return a, np.stack(columns, -1)


# ----------------------------------------------------------------------------- V_rest and its bounds


class QuadraticParams(NamedTuple):
    p: jnp.ndarray  # (d, d)
    centre: jnp.ndarray  # (d,)


@dataclasses.dataclass(frozen=True)
class QuadraticV:
    """V(x) = (x - c)^T P (x - c): v(x (n, d), params: QuadraticParams) -> (n,)."""

    def __call__(self, x, params):
        z = x - params.centre
        return jnp.einsum("ni,ij,nj->n", z, params.p, z)


@dataclasses.dataclass(frozen=True)
class QuadraticGradInterval:
    """grad V over boxes [lo, hi] (n, d): 2 P (m - c) +- 2 |P| r, exact up to rounding (linear in x)."""

    def __call__(self, lo, hi, params):
        mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
        centre = 2.0 * (mid - params.centre) @ params.p.T
        spread = 2.0 * rad @ jnp.abs(params.p).T
        pad = GRAD_WIDEN * (jnp.abs(centre) + spread) + 1e-300
        return centre - spread - pad, centre + spread + pad


def quadratic_values(params: QuadraticParams, x) -> np.ndarray:
    z = np.asarray(x, float) - np.asarray(params.centre)
    return np.einsum("ni,ij,nj->n", z, np.asarray(params.p), z)


def level_upper_bound(step: Callable, v_values: Callable, lo, hi, hole: float, samples) -> tuple[float, np.ndarray]:
    """(c_up, x_up): the lowest V above the hole at a sample point (n, d) of D where one true step does not
    lower V, or leaves D; inf if none. No certificate of V on D can reach above c_up (its set would hold
    x_up, which fails the decrease or the image test), however fine its grid or tight its bounds; an
    upper bound, exact up to the float32 step's rounding at x_up."""
    x = np.asarray(samples, float)
    x = x[np.all((x >= lo) & (x <= hi), -1)]
    x_next = step(x)
    v, v_next = v_values(x), v_values(x_next)
    fails = (~(v_next < v) | ~np.all((x_next >= lo) & (x_next <= hi), -1)) & (v > hole)
    if not fails.any():
        return math.inf, np.full(x.shape[1], np.nan)
    i = int(np.argmin(np.where(fails, v, np.inf)))
    return float(v[i]), x[i]


# ----------------------------------------------------------------------------- the certificate


class RestCertificate(NamedTuple):
    """Result of `certify_rest_point`. c_cert: {x in D : V_rest < c_cert} certified (0: nothing, reason
    says why); shares: test points below it; rest: the rest point and linearisation; p: P."""

    c_cert: float
    hole_level: float
    reason: str
    shares: dict
    rest: RestPoint
    p: np.ndarray
    counts: dict
    lo: np.ndarray
    hi: np.ndarray
    timings: dict
    certificate: C.Certificate | None
    witness_level: float = math.inf  # c_up from the witness sample (level_upper_bound); inf without one

    def summary(self) -> dict:
        return {"c_cert": self.c_cert, "hole_level": self.hole_level, "reason": self.reason,
                "witness_level": self.witness_level,
                "shares": self.shares, "rest_point": self.rest.x.tolist(), "settled": self.rest.settled,
                "residual": self.rest.residual, "spectral_radius": self.rest.spectral_radius,
                "counts": self.counts, "lo": self.lo.tolist(), "hi": self.hi.tolist(), "timings": self.timings}


def rest_hole_level(params: QuadraticParams, desc: CE.EnvDescription, per_axis: int = 21) -> float:
    """The largest V_rest over x* + the tolerance box on the regulated axes, the free axes at x*."""
    centre = np.asarray(params.centre)
    axes = [c + np.linspace(-t, t, per_axis) if r else np.array([c])
            for r, t, c in zip(desc.regulated, desc.tolerance, centre, strict=True)]
    return float(quadratic_values(params, CE._mesh(axes)).max())


def _no_certificate(reason, rest, p, lo, hi, timings, points) -> RestCertificate:
    shares = {} if points is None else {"all": 0.0}
    return RestCertificate(0.0, 0.0, reason, shares, rest, p, {}, lo, hi, timings, None)


def certify_rest_point(env, policy: Callable, policy_params, *, points=None,
                       masks: Mapping[str, np.ndarray] | None = None, velocity_bound: float | None = None,
                       settings: CE.Settings | None = None,
                       witness_sample: Callable | None = None) -> RestCertificate:
    """The rest-point reference certificate of F(x) = env.step(x, policy(policy_params, x)) (module
    docstring). policy as in certificate.certify_closed_loop; points, masks: test points for the shares.
    witness_sample(lo, hi, x*) -> states (n, d): a sample for the witness bound c_up (level_upper_bound),
    taken before the search; at c_up <= (1 + HOLE_SLACK) c_hole a sampled point just outside the hole
    where one true step does not lower V_rest already shows that nothing beyond the hole can be
    certified, and the search is skipped (the grid's centres rarely fall in so thin a shell, so the
    search itself would only stop at its budget)."""
    settings = CE.Settings() if settings is None else settings
    t_start, timings = time.perf_counter(), {}
    env = getattr(env, "unwrapped", env)
    desc = CE.describe(env)
    lo, hi = CE.domain(desc, velocity_bound)
    d = len(lo)
    rest = find_rest_point(CE.closed_loop(env, policy, policy_params, 16), np.zeros(d))
    timings["rest_point"] = time.perf_counter() - t_start
    p = np.full((d, d), np.nan)
    if not rest.settled:
        return _no_certificate(f"no rest point: F(x) - x is {rest.residual:.3g} after the rollout from 0 "
                               f"(a limit cycle or a drifting cart)", rest, p, lo, hi, timings, points)
    if not np.all((rest.x > lo) & (rest.x < hi)):
        return _no_certificate("the rest point lies outside D", rest, p, lo, hi, timings, points)
    if not rest.spectral_radius < 1.0:
        return _no_certificate(f"the linearisation at the rest point is not stable (spectral radius "
                               f"{rest.spectral_radius:.4g})", rest, p, lo, hi, timings, points)
    p = contracting_lyapunov_matrix(rest.jacobian, np.diag(1.0 / (0.5 * (hi - lo)) ** 2))
    params = QuadraticParams(jnp.asarray(p), jnp.asarray(rest.x))
    hole = rest_hole_level(params, desc)
    c_up = math.inf
    if witness_sample is not None:
        step = CE.closed_loop(env, policy, policy_params, settings.batch_size)
        c_up, _ = level_upper_bound(step, lambda x: quadratic_values(params, x), lo, hi, hole,
                                    witness_sample(lo, hi, rest.x))
        timings["witness"] = time.perf_counter() - t_start - timings["rest_point"]
    if c_up <= (1 + CE.HOLE_SLACK) * hole:
        cert, counts, c_cert = None, {"search_skipped": True}, 0.0
        reason = (f"nothing beyond the hole can be certified: one true step does not lower V_rest at a sampled "
                  f"state at {c_up / hole:.4f} x the hole's level")
    else:
        cert, counts = _search(env, policy, policy_params, params, lo, hi, hole, settings, timings)
        c_cert = float(cert.level) if cert.level > hole else 0.0
        reason = "" if c_cert > 0 else f"nothing beyond the hole is certified (level {cert.level:.3g} <= {hole:.3g})"
    shares = {}
    if points is not None:
        points = np.asarray(points, float)
        in_domain = np.all((points >= lo) & (points <= hi), -1)
        shares = C.certified_share(quadratic_values(params, points), c_cert, masks, in_domain)
    timings["total"] = time.perf_counter() - t_start
    return RestCertificate(c_cert, hole, reason, shares, rest, p, counts, lo, hi, timings, cert, c_up)


def _search(env, policy, policy_params, params: QuadraticParams, lo, hi, hole, settings: CE.Settings, timings):
    """The grid certifier on every axis with V_rest, in the coordinates where V_rest is |z|^2 (Whitening),
    with centred Jacobian intervals (jacobian_interval.py)."""
    white = Whitening.of(params, lo, hi)
    d = len(lo)
    radius = math.sqrt(white.level_inside)
    z_lo, z_hi = np.full(d, -radius), np.full(d, radius)
    spacing = np.full(d, 2 * radius / settings.whitened_cells)
    shape, coarse_half = C.grid_shape_and_half(z_lo, z_hi, spacing)
    step = CE.closed_loop(env, policy, policy_params, settings.batch_size)
    table = CE.JacobianTable(white.z_step(step), z_lo, shape, coarse_half, settings.lip_f_factor,
                             settings.fd_fraction)
    host_step = white.host_step(step, table, z_lo, coarse_half, shape, settings)
    unit = QuadraticParams(jnp.eye(d), jnp.zeros(d))
    t = time.perf_counter()
    every = np.ones(d, bool)
    cert = C.certify(C.HostStep(host_step), QuadraticV(), z_lo, z_hi, spacing,
                     bounds_fn=JI.CentredBounds(QuadraticGradInterval()), margin_rel=settings.margin_rel,
                     margin_abs=settings.margin_abs, hole_level=hole,
                     refine=C.Refine(settings.max_depth, None, settings.max_evaluations,
                                     split_boundary=settings.split_boundary, lazy_coarse=True),
                     boundary_fails=every, image_axes=every, fn_params=unit,
                     level_floor=(1 + CE.HOLE_SLACK) * hole, batch_size=settings.batch_size)
    timings["certify"], timings["jacobian_spread"] = time.perf_counter() - t, table.seconds
    counts = {"coarse": math.prod(shape), "evaluated": cert.n_evaluated, "passed": cert.n_passed,
              "exempt": cert.n_exempt, "failed": len(cert.failures.lower),
              "budget_exhausted": cert.budget_exhausted, "stopped_at_floor": cert.stopped_at_floor,
              "level_inside_domain": white.level_inside}
    return cert, counts


class Whitening(NamedTuple):
    """z = (x - x*) L with P = L L^T, so V_rest(x) = |z|^2: a sublevel set of V_rest is a ball in z. Cells
    of the z grid follow the ellipsoids however tilted and stretched P is, where cells on the state axes
    would need to be finer than the ellipsoid's thinnest axis everywhere. level_inside: the largest level
    whose ellipsoid lies in D (x* + ball(sqrt(c)) L^-1 inside [lo, hi]); the z box is that ball's box."""

    centre: np.ndarray
    to_z: np.ndarray  # L
    to_x: np.ndarray  # L^-1
    level_inside: float

    @staticmethod
    def of(params: QuadraticParams, lo, hi) -> Whitening:
        centre, p = np.asarray(params.centre, float), np.asarray(params.p, float)
        to_z = np.linalg.cholesky(0.5 * (p + p.T))
        to_x = np.linalg.inv(to_z)
        reach = np.linalg.norm(to_x, axis=0)  # max of (z L^-1)_j over |z| <= 1
        level = float(np.min(np.minimum(hi - centre, centre - lo) / reach) ** 2)
        return Whitening(centre, to_z, to_x, level)

    def to_state(self, z):
        return self.centre + np.asarray(z, float) @ self.to_x

    def z_step(self, step: Callable) -> Callable:
        return lambda z: (step(self.to_state(z)) - self.centre) @ self.to_z

    def host_step(self, step: Callable, table: CE.JacobianTable, z_lo, coarse_half, shape, settings: CE.Settings):
        """A HostStep function for CentredBounds in z: (F~(z_i), [Jc_i, E_c, rho_i]). Jc is taken in the state
        (central differences that divide by the float32 differences taken) and mapped, L^T J L^-T; E_c is
        the z table's spread; rho bounds in z the float32 rounding of F and of the cell centre's state."""
        delta_x = settings.fd_fraction * 2 * (np.abs(coarse_half) @ np.abs(self.to_x))

        def host_step(centres):
            n, d = centres.shape
            x = self.to_state(centres)
            fx = step(x)
            jx = CE.central_jacobians(step, x, delta_x)
            jc = np.einsum("km,nkj,ij->nmi", self.to_z, jx, self.to_x)
            spread = table.spread(CE.coarse_index(centres, z_lo, coarse_half, shape))
            # F's float32 rounding, and what the float32 cast of x_i moves F by (|J| eps32 |x_i|)
            rounding_x = (settings.round_eps * CE.F32_EPS * (np.abs(fx) + 1.0)
                          + np.einsum("nkj,nj->nk", np.abs(jx), CE.F32_EPS * np.abs(x)))
            rho = rounding_x @ np.abs(self.to_z)
            return (fx - self.centre) @ self.to_z, np.concatenate([jc.reshape(n, d * d), spread.reshape(n, d * d),
                                                                   rho], -1)

        return host_step
