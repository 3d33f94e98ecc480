"""Grid certificate of one run's V_set sublevel set on the true MJX closed loop (binds eval/certify.py).

F(x) is one env step from state x with the policy's deterministic action tanh(mean(x)); V_set(x) =
V(x, g(x)) with g = env.equilibrium, the projection P that zeroes the regulated axes (pendulum: theta,
theta_dot) and keeps the free ones (cart position and velocity). `certify_run` certifies {x in D : V_set(x)
< c} on a box D in the full state and reports the level, the shares of test points below it, the hole,
the failing cells, the counts and the time taken. Shapes: d the state dimension, n a batch.

Choices (and why):
- Domain D = env.certificate_box, with [-v, v] on env.certificate_rollout_axes (x_dot) when the caller
  passes v (the rollouts' largest |x_dot|). Pendulum: theta and theta_dot over the ROA test box [-2, 2]^2,
  so every test point lies in D, the hinge's stop (|theta| = pi/2) included: cells past it are simulator
  states, the stop pushes the pole back and their stencil sees its stiffness. The cart over [-0.9, 0.9],
  not the whole rail: a cart that reaches the slider's stop within a step (x + 0.04 x_dot past +-1) is
  kicked back and kicks the pole, so V_set rises there at any theta, and cells at the rail's ends cap c
  near 0 whatever the controller (the LQR case on [-1, 1]: c = 0.0078 < c_hole = 0.0102, decided by a
  cell at x in [0.78, 1], x_dot = 1.8 whose stencil saw the stop, dv_gap 77; on [-0.9, 0.9]: c = 1.09).
- Grid: coarse cells of 0.25 on the regulated axes, halved up to 8 times (finest 0.001, below the
  paper's 0.057 spacing; the shell just outside the default hole needs it), and `free_cells` (9) cells on
  each free axis, never split (Refine.split_axes). Coarse cells are visited lazily, lowest V first
  (Refine.lazy_coarse): those whose lower bound of V reaches the running level are never stepped.
- Bounds per axis (the core's bounds_fn), not the scalar L_V (1 + L_F) ||h||: with coarse cart cells
  ||h|| is dominated by the cart half widths, while V_set barely depends on the cart near the equilibrium
  set. For a cell C = x_i +- h, with signed interval bounds [g] of grad V_set over C and [g'] over the
  image box (rigorous, ibp.py), G = max |[g]|, G' = max |[g']|:
      |V(x) - V(x_i)| <= G.h;   F(C) in F(x_i) +- r,   r = (I + Db)(h + u) + 2 rho;
      |dV(x) - dV(x_i)| <= sum_j Lambda_j (h_j + u_j) + G.u + 2 G'.rho,
      Lambda_j = max |[g']_j - [g]_j| + sum_k Db_kj G'_k   (>= sup_C |d dV / dx_j|),
  the spec's sum_j Lambda_ij h_j. Since d dV/dx = (J - I)^T grad V(F(x)) + grad V(F(x)) - grad V(x), the
  two gradients cancel where F(x) is near x; this is never above G.h + G'.r (the split Lipschitz rule,
  itself below L_V (1 + L_F) ||h||): 3-4x below it (median over cells of the LQR case), which cut the
  cells that case needs 4x (1.66M to 0.41M). Db bounds |dF/dx - I|
  elementwise over the cell: the ONE estimated input (below). rho = round_eps eps32 (|F(x_i)| + 1) bounds
  the float32 rounding of the MJX step (F runs in float32; V, dV and the bounds in float64; round_eps 16,
  above the 2.4e-7 two float32 forms of the step differ by off the joint limits); u = eps32 |x_i| is the
  rounding of the centre handed to the step. Margin m = 1e-7 |V(x_i)| + 1e-9.
- Db, the Jacobian bound: per coarse cell, `lip_f_factor` (1.5) x the largest |dF/dx - I| entry over a
  stencil, the cell's 2^d corners and its centre (corners are grid vertices shared by the cells around
  them: each is computed once, and only for cells that are stepped). The identity part of F(x) = x +
  (F(x) - x) is exact, so the factor multiplies what is estimated. Refined cells inherit their coarse
  parent's bound (a bound over the parent holds on its children). dF/dx is a central difference (1 % of
  the coarse cell) through the same compiled, batched float32 step that evaluates F: jax.jacfwd through
  the MJX step compiles for 45-72 s on the 2-core CPU (against none here); the slow test checks the two
  agree to 1 % of the largest entry.
- Boundary rule per axis: on the regulated axes a cell touching D's face caps the level (so {V_set < c}
  stays off those faces); on the free axes it does not. V_set of the quadratic form is zero on the whole
  equilibrium set, for every cart state, so its sublevel sets always reach the cart faces, and the core's
  rule would give c = 0. Soundness does not use the boundary rule (see certify.py): the certified set is
  {x in D : V_set < c}, clipped by D on the free axes.
- Image rule on the free axes (`Settings.free_image`): "assume" (default) checks the image box on the
  regulated axes only and states "the cart stays in D's free box" as an assumption, which `audit_run`
  checks on every rollout; "check" requires it on every axis, rigorous given Db. No box in (x, x_dot) is
  invariant at its corners (x at its end moving outward leaves it, or meets the stop), and V_set is near
  0 there at small theta, so "check" caps c at about the hole level on the cart-pole (LQR case: c =
  0.0078 < c_hole = 0.0102, decided by the corner cell x in [-0.9, -0.7], x_dot = -1.8, reason image;
  "assume": c = 1.09).
- The hole: near the equilibrium set dV -> 0 and no finite margin holds; cells whose V_set upper bound is
  at most c_hole are exempt. Default c_hole: the largest V_set on a 21 x 21 grid over the basin's tolerance
  box (env.basin_tolerance: |theta| <= 0.01, |theta_dot| <= 0.05) times a 9 x 9 grid over D's free axes;
  reported with its extent (how far {V_set <= c_hole} reaches, in tolerance-box units, on a grid over D),
  and c_cert <= c_hole is flagged (`beyond_hole`): then nothing outside the hole is certified.
- The paper's form |net(x)| + eps attains its minimum eps on the whole surface {net = 0}, where V cannot
  decrease: no hole (a hole {V <= c} would be a slab around that surface, not around g), the certifier
  gives a level <= eps, i.e. an empty set, and c_cert = 0 is reported with that reason. Where net changes
  sign on D (a fixed sample says) the search is skipped: it could only confirm that (Settings.search_abs).

Soundness: {x in D : V_set(x) < c_cert} is forward invariant and V_set falls by at least margin_abs a step
outside the hole, GIVEN the Jacobian bound Db (estimated; a too small factor certifies too much, which
the rollout audit catches) and, with free_image="assume", given that the cart stays in D's free box.
Everything else (G, G', the margin, the rounding allowance) is rigorous up to undirected float64 rounding.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sacla_jax.core.networks import LyapunovNet, deterministic_action
from sacla_jax.eval import certify as C
from sacla_jax.eval import ibp

F32_EPS = float(np.finfo(np.float32).eps)

# What the env must say (attribute: meaning); values for the pendulum in docs and tests.
ENV_ATTRIBUTES = {
    "equilibrium_columns": "observation axes that g = equilibrium(x) zeroes (the regulated axes)",
    "certificate_box": "default domain D: one (lo, hi) per observation axis",
    "certificate_rollout_axes": "axes whose D range may come from the rollouts' largest |value| (velocity_bound)",
    "basin_tolerance": "((axis, half width), ...): the basin's tolerance box on the regulated axes",
}


# ----------------------------------------------------------------------------- the env's description


class EnvDescription(NamedTuple):
    """What the certificate needs to know about an env, read from its attributes (`describe`).

    regulated: (d,) bool, the axes g zeroes; lo, hi: (d,) the default D; rollout_axes: axes whose range
    may come from the rollouts; tolerance: (d,) the tolerance box's half widths (inf on free axes)."""

    regulated: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    rollout_axes: tuple[int, ...]
    tolerance: np.ndarray

    @property
    def kept(self) -> np.ndarray:
        return ~self.regulated


def missing_attributes(env) -> list[str]:
    """The ENV_ATTRIBUTES the env lacks ([] when it can be certified)."""
    env = getattr(env, "unwrapped", env)
    return [name for name in ENV_ATTRIBUTES if not hasattr(env, name)]


def describe(env) -> EnvDescription:
    """The env's certificate description; a ValueError names every missing or malformed attribute."""
    env = getattr(env, "unwrapped", env)
    missing = [name for name in ENV_ATTRIBUTES if not hasattr(env, name)]
    if missing:
        lines = "; ".join(f"{name} ({ENV_ATTRIBUTES[name]})" for name in missing)
        raise ValueError(f"certificate: {type(env).__name__} lacks {lines}")
    box = np.asarray(env.certificate_box, float)
    d = int(env.observation_size)
    if box.shape != (d, 2) or not np.all(box[:, 0] < box[:, 1]):
        raise ValueError(f"certificate: certificate_box must be {d} pairs (lo, hi) with lo < hi, got {box.tolist()}")
    regulated = np.zeros(d, bool)
    regulated[list(env.equilibrium_columns)] = True
    tolerance = np.full(d, np.inf)
    for axis, half_width in env.basin_tolerance:
        if not regulated[axis] or not half_width > 0:
            raise ValueError(f"certificate: basin_tolerance axis {axis} must be regulated, half width > 0")
        tolerance[axis] = float(half_width)
    if np.isinf(tolerance[regulated]).any():
        raise ValueError("certificate: basin_tolerance must give every regulated axis a half width")
    rollout_axes = tuple(int(a) for a in env.certificate_rollout_axes)
    return EnvDescription(regulated, box[:, 0].copy(), box[:, 1].copy(), rollout_axes, tolerance)


def check_projection(env, desc: EnvDescription, n: int = 64) -> None:
    """g = env.equilibrium must be the projection P zeroing the regulated axes (the bounds assume it)."""
    x = np.random.default_rng(0).uniform(desc.lo, desc.hi, (n, len(desc.lo))).astype(np.float32)
    g = np.asarray(jax.vmap(getattr(env, "unwrapped", env).equilibrium)(jnp.asarray(x)))
    if not np.array_equal(g, np.where(desc.regulated, 0.0, x).astype(np.float32)):
        raise ValueError("certificate: env.equilibrium is not the projection zeroing equilibrium_columns")


def domain(desc: EnvDescription, velocity_bound: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """D = [lo, hi] (d,): the env's box, with [-v, v] on the rollout axes when velocity_bound v is given."""
    lo, hi = desc.lo.copy(), desc.hi.copy()
    if velocity_bound is not None:
        if not velocity_bound > 0:
            raise ValueError(f"certificate: velocity_bound must be > 0, got {velocity_bound}")
        lo[list(desc.rollout_axes)], hi[list(desc.rollout_axes)] = -velocity_bound, velocity_bound
    return lo, hi


# ----------------------------------------------------------------------------- F: the closed loop in float32


@dataclasses.dataclass(frozen=True)
class ActorPolicy:
    """The trained policy's deterministic action tanh(mean(x)): policy(actor_params, x (n, d)) -> (n, a)."""

    actor: Any

    def __call__(self, params, x):
        return deterministic_action(self.actor.apply(params, x))


@functools.lru_cache(maxsize=8)
def _jitted_closed_loop(env, policy: Callable):
    def step(x, policy_params):
        u = policy(policy_params, x)
        return jax.vmap(lambda xi, ui: env.step(env.reset_to(xi), ui).obs)(x, u)

    return jax.jit(step)


def closed_loop(env, policy: Callable, policy_params, batch_size: int) -> Callable:
    """F on host arrays: f(x (n, d)) -> (n, d) float64 numpy, computed in float32 (x64 off) in padded
    batches of batch_size, so every call reuses one compiled program (per env, policy and batch size)."""
    env = getattr(env, "unwrapped", env)
    jitted = _jitted_closed_loop(env, policy)

    def step(x):
        x = np.asarray(x, np.float32)
        out = np.empty(x.shape, float)
        with jax.enable_x64(False):
            for start in range(0, len(x), batch_size):
                chunk = x[start:start + batch_size]
                pad = batch_size - len(chunk)
                if pad:
                    chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, 0)])
                out[start:start + batch_size] = np.asarray(jitted(chunk, policy_params))[:batch_size - pad]
        return out

    return step


# ----------------------------------------------------------------------------- V_set and its gradient bounds


class NlfParams(NamedTuple):
    """fn_params of the certificate: the Flax params (float64, for V) and the MLP's (W, b) layers (float32,
    for the interval bounds)."""

    flax: Any
    layers: tuple


def nlf_layers(nlf_params) -> tuple:
    """The (W (in, out), b) layers of LyapunovNet's MLP, in order, from its Flax parameter tree."""
    mlp = nlf_params["params"]["MLP_0"]
    names = sorted(mlp, key=lambda name: int(name.rsplit("_", 1)[1]))
    return tuple((mlp[name]["kernel"], mlp[name]["bias"]) for name in names)


def nlf_params64(nlf_params) -> NlfParams:
    as64, as32 = functools.partial(np.asarray, dtype=np.float64), functools.partial(np.asarray, dtype=np.float32)
    flax64 = jax.tree_util.tree_map(as64, nlf_params)
    return NlfParams(flax64, tuple((as32(w), as32(b)) for w, b in nlf_layers(nlf_params)))


@dataclasses.dataclass(frozen=True)
class VSet:
    """V_set(x) = V(x, Px): v(x (n, d), params: NlfParams) -> (n,), in the dtype of x (float64 here)."""

    nlf: LyapunovNet
    kept: tuple[bool, ...]

    def __call__(self, x, params):
        return self.nlf.apply(params.flax, x, jnp.where(jnp.asarray(self.kept), x, 0.0))


HOLE_SLACK = 0.01  # the search stops once the level is sure to end within 1 % of the hole's: nothing beyond it
IBP32_WIDEN = 1e-3  # relative widening of the float32 interval bounds, far above their rounding (~1e-5)


@dataclasses.dataclass(frozen=True)
class VSetGradInterval:
    """Rigorous signed intervals of grad V_set over boxes: g(lo, hi (n, d), params) -> (grad_lo, grad_hi) (n, d).

    Computed in float32 (the interval propagation is most of a cell's cost; float64 doubles it): the box is
    rounded outward to float32 (one ulp), ibp's slack is float32's, and the result is widened by IBP32_WIDEN
    of its magnitude before it returns to float64. V and dV themselves stay float64."""

    form: str
    eps: float
    kept: tuple[bool, ...]

    def __call__(self, lo, hi, params):
        f32 = jnp.float32
        lo32 = jnp.nextafter(jnp.asarray(lo).astype(f32), f32(-jnp.inf))
        hi32 = jnp.nextafter(jnp.asarray(hi).astype(f32), f32(jnp.inf))
        if self.form == "abs":  # |net| + eps
            g_lo, g_hi = ibp.abs_mlp_grad_interval(params.layers, "tanh", lo32, hi32)
        else:
            g_lo, g_hi = ibp.projected_squared_distance_grad_bound(params.layers, "tanh", lo32, hi32, self.kept,
                                                                   self.eps, signed=True)
        pad = IBP32_WIDEN * _abs_max(g_lo, g_hi)
        return (g_lo - pad).astype(jnp.float64), (g_hi + pad).astype(jnp.float64)


def _abs_max(lo, hi):
    return jnp.maximum(jnp.abs(lo), jnp.abs(hi))


@dataclasses.dataclass(frozen=True)
class SplitBounds:
    """The core's bounds_fn with per-axis margins (module docstring). aux (n, d*d + d): the cell's bound
    Db (d, d) of |dF/dx - I| (elementwise, so |dF_k/dx_j| <= I_kj + Db_kj) and the rounding allowance rho (d,)
    of F(x_i). The image box is F(x_i) +- ((I + Db)(h + u) + 2 rho).

    dv_gap = sum_j Lambda_j (h_j + u_j) + G.u + 2 G'.rho, u = eps32 |x_i| (the centre's float32 rounding),
    Lambda_j >= sup |d dV/dx_j| over the cell, d dV/dx_j = dV(F)/dx_j - dV/dx_j + sum_k (J - I)_kj dV(F)/dx_k:
        Lambda_j = max |[grad V]_image,j - [grad V]_cell,j| + sum_k Db_kj G'_k
    (signed intervals: the two gradients nearly cancel where F(x) is near x, which a bound of each alone,
    G_j + G'_j, would not see). Never above G.h + G'.((I + Db) h), the split Lipschitz rule."""

    grad_interval: VSetGradInterval

    @staticmethod
    def _reach(centres, half):
        rounding = F32_EPS * jnp.abs(centres)  # the centre is rounded to float32 for the step
        return half + rounding, rounding

    def value_gap(self, centres, half, params):
        """sup over the cell of |V(x) - V(x_i)| <= G.h (the lazy coarse pass orders cells by it)."""
        reach, _ = self._reach(centres, half)
        return jnp.sum(_abs_max(*self.grad_interval(centres - reach, centres + reach, params)) * half, -1)

    def __call__(self, centres, half, next_centres, aux, params):
        n, d = centres.shape
        db, rho = aux[:, :d * d].reshape(n, d, d), aux[:, d * d:]
        reach, rounding = self._reach(centres, half)
        g_lo, g_hi = self.grad_interval(centres - reach, centres + reach, params)
        g_cell = _abs_max(g_lo, g_hi)
        v_gap = jnp.sum(g_cell * half, -1)
        image_half = reach + jnp.einsum("nkj,nj->nk", db, reach) + 2.0 * rho
        gi_lo, gi_hi = self.grad_interval(next_centres - image_half, next_centres + image_half, params)
        g_image = _abs_max(gi_lo, gi_hi)
        image_v_gap = jnp.sum(g_image * image_half, -1)
        lam = _abs_max(gi_lo - g_hi, gi_hi - g_lo) + jnp.einsum("nkj,nk->nj", db, g_image)
        dv_gap = jnp.sum(lam * reach, -1) + jnp.sum(g_cell * rounding, -1) + 2.0 * jnp.sum(g_image * rho, -1)
        return C.CellBounds(v_gap, dv_gap, image_half, image_v_gap)


@functools.lru_cache(maxsize=32)
def _jitted_v(v: VSet):
    return jax.jit(v)


def v_set_values(nlf: LyapunovNet, nlf_params, kept, x, batch_size: int = 65536) -> np.ndarray:
    """V_set at points x (n, d), in float64: (n,) numpy."""
    v = _jitted_v(VSet(nlf, tuple(bool(k) for k in kept)))
    x = np.asarray(x, float).reshape(-1, len(kept))
    with C.x64():
        params = jax.tree_util.tree_map(jnp.asarray, nlf_params64(nlf_params))
        return np.concatenate([np.asarray(v(jnp.asarray(x[i:i + batch_size]), params))
                               for i in range(0, len(x), batch_size)] or [np.zeros(0)])


def v_set_fn(env, nets, params) -> Callable:
    """x (n, d) -> V_set(x) (n,) float64 numpy, for one run's params (test points, rollouts)."""
    desc = describe(env)
    return functools.partial(v_set_values, nets.nlf, params.nlf, tuple(desc.kept))


def net_values(nlf_params, x) -> np.ndarray:
    """The abs form's raw net(x) (n,) in float64 (its sign says where the minimum surface lies)."""
    layers = nlf_params64(nlf_params).layers
    h = np.asarray(x, float)
    for w, b in layers[:-1]:
        h = np.tanh(h @ w + b)
    w, b = layers[-1]
    return (h @ w + b)[:, 0]


# ----------------------------------------------------------------------------- L_F: the Jacobian bound per coarse cell


def _axis_grids(lo, hi, shape, half):
    vertices = [np.linspace(lo[j], hi[j], shape[j] + 1) for j in range(len(lo))]
    centres = [lo[j] + (2 * np.arange(shape[j]) + 1) * half[j] for j in range(len(lo))]
    return vertices, centres


def _mesh(axes) -> np.ndarray:
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))


def central_jacobians(step: Callable, points: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """dF/dx (n, d, d) at points (n, d) by central differences x +- delta_j e_j, through `step` (float32
    inside: each quotient divides by the float32 difference actually taken)."""
    n, d = points.shape
    probes = [(points + sign * delta[j] * np.eye(d)[j]).astype(np.float32).astype(float)
              for sign in (1.0, -1.0) for j in range(d)]
    images = step(np.concatenate(probes)).reshape(2, d, n, d)
    columns = [(images[0, j] - images[1, j]) / (probes[j][:, j] - probes[d + j][:, j])[:, None] for j in range(d)]
    return np.stack(columns, -1)  # (n, k, j)


_CORNER_CACHE: dict[int, np.ndarray] = {}


def _corner_offsets(d: int) -> np.ndarray:
    """The 2^d corner offsets {0, 1}^d of a cell in vertex-index units."""
    if d not in _CORNER_CACHE:
        _CORNER_CACHE[d] = np.stack(np.meshgrid(*[[0, 1]] * d, indexing="ij"), -1).reshape(-1, d)
    return _CORNER_CACHE[d]


class JacobianTable:
    """Per coarse cell, filled on first use, from central-difference Jacobians over the cell's stencil (its
    2^d corners and its centre): Db = factor x the largest |dF/dx - I| entry (elementwise; `bound`), and
    factor x the elementwise spread max - min of dF/dx (`spread`, for jacobian_interval.py). Corners are
    grid vertices shared by the cells around them, so each vertex's Jacobian is computed once. Cells never
    stepped are never stencilled.

    bound(cells (m,) flat coarse indices) -> (m, d, d); spread(cells) -> (m, d, d); largest_norm(): the
    stencils' largest ||dF/dx||_2."""

    def __init__(self, step: Callable, lo, shape, half, factor: float, fd_fraction: float):
        self.step, self.lo, self.shape, self.half = step, np.asarray(lo, float), tuple(shape), np.asarray(half)
        self.factor, self.delta = factor, fd_fraction * 2 * self.half
        d = len(self.shape)
        self.vertex_shape = tuple(k + 1 for k in self.shape)
        self.vertex_jac = np.full((math.prod(self.vertex_shape), d, d), np.nan)
        self.cell_bound = np.full((math.prod(self.shape), d, d), np.nan)
        self.cell_spread = np.full((math.prod(self.shape), d, d), np.nan)
        self.cell_norm = np.full(math.prod(self.shape), np.nan)
        self.n_stencil = 0
        self.seconds = 0.0

    def _filled(self, cells) -> np.ndarray:
        cells = np.asarray(cells)
        missing = np.unique(cells[np.isnan(self.cell_bound[cells, 0, 0])])
        if missing.size:
            start = time.perf_counter()
            self._fill(missing)
            self.seconds += time.perf_counter() - start
        return cells

    def bound(self, cells) -> np.ndarray:
        return self.cell_bound[self._filled(cells)]

    def spread(self, cells) -> np.ndarray:
        return self.cell_spread[self._filled(cells)]

    def largest_norm(self) -> np.ndarray:
        return self.cell_norm[np.isfinite(self.cell_norm)]

    def _fill(self, cells: np.ndarray):
        d = len(self.shape)
        multi = np.stack(np.unravel_index(cells, self.shape), -1)  # (m, d)
        corners = np.ravel_multi_index(tuple((multi[:, None, :] + _corner_offsets(d)).reshape(-1, d).T),
                                       self.vertex_shape).reshape(len(cells), -1)  # (m, 2^d)
        new_vertices = np.unique(corners[np.isnan(self.vertex_jac[corners, 0, 0])])
        vertex_points = self.lo + 2 * self.half * np.stack(np.unravel_index(new_vertices, self.vertex_shape), -1)
        centre_points = self.lo + (2 * multi + 1) * self.half
        jac = central_jacobians(self.step, np.concatenate([vertex_points, centre_points]), self.delta)
        self.n_stencil += len(jac)
        n_new = len(new_vertices)
        self.vertex_jac[new_vertices] = jac[:n_new]
        stencil = np.concatenate([self.vertex_jac[corners], jac[n_new:, None]], 1)  # (m, 2^d + 1, d, d)
        self.cell_bound[cells] = self.factor * np.abs(stencil - np.eye(d)).max(1)
        self.cell_spread[cells] = self.factor * (stencil.max(1) - stencil.min(1))
        self.cell_norm[cells] = np.linalg.norm(stencil, ord=2, axis=(-2, -1)).max(1)


def coarse_index(centres, lo, half, shape) -> np.ndarray:
    """Flat index of the coarse cell holding each (refined) cell centre (n, d)."""
    index = np.floor((np.asarray(centres) - lo) / (2 * half)).astype(int)
    return np.ravel_multi_index(tuple(np.clip(index, 0, np.asarray(shape) - 1).T), shape)


# ----------------------------------------------------------------------------- the hole


def default_hole_level(v_values: Callable, desc: EnvDescription, lo, hi, per_regulated: int = 21,
                       per_free: int = 9) -> float:
    """The largest V_set on a grid over the tolerance box (regulated axes) times D (free axes)."""
    axes = [np.linspace(-t, t, per_regulated) if r else np.linspace(a, b, per_free)
            for r, t, a, b in zip(desc.regulated, desc.tolerance, lo, hi, strict=True)]
    return float(np.max(v_values(_mesh(axes))))


def hole_extent(v_values: Callable, desc: EnvDescription, lo, hi, level: float, per_regulated: int = 81,
                per_free: int = 5) -> float:
    """How far {V_set <= level} reaches on a grid over D: max over its points of max_j |x_j| / tol_j on the
    regulated axes (1: inside the tolerance box, on this sample). 0 if no point is that low."""
    axes = [np.linspace(a, b, per_regulated if r else per_free) for r, a, b in zip(desc.regulated, lo, hi, strict=True)]
    x = _mesh(axes)
    inside = v_values(x) <= level
    if not inside.any():
        return 0.0
    scaled = np.abs(x[inside][:, desc.regulated]) / desc.tolerance[desc.regulated]
    return float(scaled.max())


# ----------------------------------------------------------------------------- the binding


class Settings(NamedTuple):
    """The certificate's knobs (module docstring says why each default)."""

    regulated_spacing: float = 0.25  # coarse cell width on the regulated axes
    max_depth: int = 8  # halvings of the regulated axes: finest 0.25 / 256 = 0.001
    free_cells: int = 9  # coarse cells per free axis, never split
    lip_f_factor: float = 1.5  # safety factor on the stencil's Jacobian deviation
    fd_fraction: float = 0.01  # central-difference step, as a fraction of the coarse cell width
    round_eps: float = 16.0  # float32 rounding allowance of F: round_eps eps32 (|F| + 1) per axis
    margin_rel: float = 1e-7
    margin_abs: float = 1e-9
    free_image: str = "assume"  # "assume": the image box stays in D on the regulated axes; "check": on every axis
    max_evaluations: int | None = 600_000  # refinement budget in cells (the level stays sound when spent)
    split_boundary: bool = True  # refine cells failing by the boundary rule alone (a slightly higher level)
    batch_size: int = 4096
    # The abs form's level is 0 whenever net changes sign on D (_zero_reason): its search is skipped
    # (no cell stepped) unless search_abs, which runs it for the raw level and the failing cells.
    search_abs: bool = False
    whitened_cells: int = 8  # coarse cells per axis of the rest-point certificate's z box (rest_point.py)


class RunCertificate(NamedTuple):
    """Result of `certify_run`. Levels are in V_set units.

    c_cert: the certified level, {x in D : V_set < c_cert}; 0 when the set is empty (zero_reason says why).
    level: the core's raw level. stop_reason: why the search stopped early (level_floor), or "".
    hole_level, hole_extent: the declared hole {V_set <= c_hole} and how far it reaches in tolerance-box
    units; beyond_hole: c_cert > c_hole (else nothing outside the hole is certified). forward_invariant:
    the hole's image stays below c_cert (practical stability to max(c_hole, hole_image_level)).
    shares: share of test points (in D) with V_set < c_cert, overall and per mask. counts, failures, grid,
    lip_f: cells by outcome and depth, the failing cells' reasons and the deciding cell, the grid, the
    stencil's Jacobian norms. lo, hi: D. assumptions: what "sound given" means for this result.
    timings (s): hole (c_hole and its extent), step_compile (the first call of the MJX step: compile or
    cache load), certify (the search, including certify_step, the MJX steps, and lip_f, the stencils),
    total."""

    c_cert: float
    level: float
    zero_reason: str
    stop_reason: str
    beyond_hole: bool
    hole_level: float
    hole_image_level: float
    forward_invariant: bool
    hole_extent: float
    shares: dict
    counts: dict
    failures: dict
    lo: np.ndarray
    hi: np.ndarray
    grid: dict
    lip_f: dict
    assumptions: tuple[str, ...]
    timings: dict
    certificate: C.Certificate

    def summary(self) -> dict:
        """JSON-ready scalars and small lists (no arrays of cells)."""
        out = {k: v for k, v in self._asdict().items() if k not in ("certificate", "lo", "hi")}
        out.update(lo=self.lo.tolist(), hi=self.hi.tolist(), assumptions=list(self.assumptions))
        return out


def _failures_summary(cert: C.Certificate) -> dict:
    f = cert.failures
    below = f.lower <= cert.level + 1e-12 * max(1.0, abs(cert.level)) if len(f.lower) else np.zeros(0, bool)
    limiting = {}
    if len(cert.limiting.lower):
        lim = cert.limiting
        limiting = {"centre": lim.centres[0].tolist(), "half": lim.half[0].tolist(), "depth": int(lim.depth[0]),
                    "lower": float(lim.lower[0]), "dv": float(lim.dv[0]), "dv_gap": float(lim.dv_gap[0]),
                    "margin": float(lim.margin[0]),
                    "reasons": [name for code, name in C.REASON_NAMES.items() if lim.reasons[0] & code]}
    return {"n_failed": len(f.lower), "reasons": f.reason_counts(), "at_level": int(below.sum()),
            "limiting": limiting}


def certify_closed_loop(env, policy: Callable, policy_params, nlf: LyapunovNet, nlf_params, *, points=None,
                        masks: Mapping[str, np.ndarray] | None = None, velocity_bound: float | None = None,
                        hole_level: float | None = None, settings: Settings | None = None) -> RunCertificate:
    """Certify V_set of (nlf, nlf_params) for F(x) = env.step(x, policy(policy_params, x)).

    policy(params, x (n, d) float32) -> actions (n, a): hashable (its compiled step is cached on it).
    points (m, d) and masks {name: (m,) bool}: test points for the shares. hole_level: None for the default."""
    settings = Settings() if settings is None else settings
    timings, t_start = {}, time.perf_counter()
    env = getattr(env, "unwrapped", env)
    desc = describe(env)
    check_projection(env, desc)
    if settings.free_image not in ("check", "assume"):
        raise ValueError(f"certificate: free_image must be 'check' or 'assume', got {settings.free_image!r}")
    lo, hi = domain(desc, velocity_bound)
    d = len(lo)
    kept = tuple(bool(k) for k in desc.kept)
    v_values = functools.partial(v_set_values, nlf, nlf_params, kept)

    if nlf.form == "abs":
        hole = 0.0  # its minimum is a surface, not the equilibrium set: no hole around g exists
    else:
        hole = default_hole_level(v_values, desc, lo, hi) if hole_level is None else float(hole_level)
    extent = hole_extent(v_values, desc, lo, hi, hole) if hole > 0 else 0.0
    timings["hole"] = time.perf_counter() - t_start

    spacing = np.where(desc.regulated, settings.regulated_spacing, (hi - lo) / settings.free_cells)
    shape, coarse_half = C.grid_shape_and_half(lo, hi, spacing)
    step = closed_loop(env, policy, policy_params, settings.batch_size)
    t = time.perf_counter()
    step(lo[None])  # compile (or load) the step's program once, timed apart
    timings["step_compile"] = time.perf_counter() - t
    table = JacobianTable(step, lo, shape, coarse_half, settings.lip_f_factor, settings.fd_fraction)
    step_time = [0.0]

    def host_step(centres):
        t0 = time.perf_counter()
        x_next = step(centres)
        step_time[0] += time.perf_counter() - t0
        db = table.bound(coarse_index(centres, lo, coarse_half, shape))
        rho = settings.round_eps * F32_EPS * (np.abs(x_next) + 1.0)
        return x_next, np.concatenate([db.reshape(len(centres), d * d), rho], -1)

    bounds = SplitBounds(VSetGradInterval(nlf.form, float(nlf.eps), kept))
    v_floor = float(nlf.eps) if nlf.form == "abs" else 0.0  # V_set >= v_floor everywhere
    floor = max(v_floor, (1 + HOLE_SLACK) * hole)  # below it the exact level is of no use
    sign_change = nlf.form == "abs" and _net_changes_sign(nlf_params, lo, hi)
    abs_capped = sign_change and not settings.search_abs
    if abs_capped:  # c_cert is 0 whatever the search would find: stop before stepping any cell
        floor = math.inf
    t = time.perf_counter()
    cert = C.certify(C.HostStep(host_step), VSet(nlf, kept), lo, hi, spacing, bounds_fn=bounds,
                     margin_rel=settings.margin_rel, margin_abs=settings.margin_abs, hole_level=hole,
                     refine=C.Refine(settings.max_depth, tuple(np.flatnonzero(desc.regulated).tolist()),
                                     settings.max_evaluations, split_boundary=settings.split_boundary,
                                     lazy_coarse=True),
                     boundary_fails=desc.regulated, image_axes=desc.regulated | (settings.free_image == "check"),
                     fn_params=nlf_params64(nlf_params), level_floor=floor, batch_size=settings.batch_size)
    timings["certify"] = time.perf_counter() - t  # includes the next two
    timings["certify_step"], timings["lip_f"] = step_time[0], table.seconds

    c_cert, zero_reason, stop_reason = float(cert.level), "", ""
    if abs_capped:
        stop_reason = ("not searched: the abs form's minimum eps is attained where net changes sign on D, so no "
                       "level above it is certified (Settings.search_abs searches anyway); the level reported is "
                       "the lowest lower bound of V_set over the coarse cells, a sound lower bound")
    elif cert.stopped_at_floor:
        stop_reason = (f"stopped early: the level is sure to end at or below {floor:.4g}"
                       f" (lowest failing leaf so far {cert.level:.4g}; lowest V_set at a centre with dV >= 0 or "
                       f"its step outside D {cert.witness_level:.4g}), so nothing beyond the hole is certified; "
                       f"the level reported is a sound lower bound")
    if not c_cert > v_floor:
        c_cert = 0.0
        zero_reason = _zero_reason(nlf, sign_change, cert)
    shares = {}
    if points is not None:
        points = np.asarray(points, float)
        in_domain = np.all((points >= lo) & (points <= hi), -1)
        shares = C.certified_share(v_values(points), c_cert, masks, in_domain)
    timings["total"] = time.perf_counter() - t_start
    assumptions = ["the Jacobian bound: stencil max of |dF/dx - I| x lip_f_factor, inherited by refined cells"]
    if settings.free_image == "assume":
        assumptions.append("the cart stays in D's free box (x, x_dot) along the trajectory")
    n_leaves = cert.n_passed + cert.n_exempt + len(cert.failures.lower)
    return RunCertificate(
        c_cert=c_cert, level=float(cert.level), zero_reason=zero_reason, stop_reason=stop_reason,
        beyond_hole=c_cert > hole, hole_level=hole,
        hole_image_level=float(cert.hole_image_level), forward_invariant=bool(cert.forward_invariant and c_cert > 0),
        hole_extent=extent, shares=shares,
        counts={"coarse": math.prod(shape), "evaluated": cert.n_evaluated, "by_depth": list(cert.evaluated_by_depth),
                "leaves": n_leaves, "passed": cert.n_passed, "exempt": cert.n_exempt,
                "failed": len(cert.failures.lower), "stencil_points": table.n_stencil,
                "budget_exhausted": cert.budget_exhausted, "stopped_at_floor": cert.stopped_at_floor,
                "witness_level": cert.witness_level},
        failures=_failures_summary(cert), lo=lo, hi=hi,
        grid={"shape": list(shape), "coarse_half": cert.coarse_half.tolist(), "finest_half": cert.finest_half.tolist()},
        lip_f={"factor": settings.lip_f_factor, "cells": int(table.largest_norm().size),
               "largest_norm": float(table.largest_norm().max(initial=0.0)),
               "median_norm": float(np.median(table.largest_norm())) if table.largest_norm().size else math.nan},
        assumptions=tuple(assumptions), timings=timings, certificate=cert)


def _net_changes_sign(nlf_params, lo, hi) -> bool:
    """Whether the abs form's net takes both signs on a fixed sample of D (then {net = 0} meets D)."""
    net = net_values(nlf_params, np.random.default_rng(0).uniform(lo, hi, (4096, len(lo))))
    return bool((net > 0).any() and (net < 0).any())


def _zero_reason(nlf: LyapunovNet, sign_change: bool, cert: C.Certificate) -> str:
    if nlf.form == "abs":
        where = "net changes sign on D" if sign_change else "net keeps one sign on this sample of D"
        return (f"abs form: V = |net| + eps >= eps attains its minimum eps on the surface {{net = 0}} ({where}), "
                f"where V cannot decrease: no sublevel set above the minimum is certified (c_cert = 0 by "
                f"construction; raw level {cert.level:.3g})")
    return (f"the first failing cell reaches down to V_set's minimum 0 (its lower bound {cert.level:.3g}): "
            f"no sublevel set is certified")


def certify_run(env, nets, params, **kwargs) -> RunCertificate:
    """`certify_closed_loop` for one run's Params (nets: the trainer's Networks): the actor's tanh(mean)."""
    return certify_closed_loop(env, ActorPolicy(nets.actor), params.actor, nets.nlf, params.nlf, **kwargs)


def audit_run(result: RunCertificate, v_paths, converged, paths=None) -> C.Audit:
    """The core's audit of the certified test points' trajectories (v_paths (n, T + 1) = V_set along them,
    converged (n,) the rollouts' verdict). With free_image="assume" and paths (n, T + 1, d) given, a
    certified path whose state leaves D also counts as a violation (the assumption failed)."""
    converged = np.asarray(converged, bool)
    if paths is not None:
        paths = np.asarray(paths, float)
        converged = converged & np.all((paths >= result.lo) & (paths <= result.hi), axis=(1, 2))
    return C.audit(v_paths, result.c_cert, converged, result.hole_level)
