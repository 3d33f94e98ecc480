"""Grid certificate of a sublevel set {V < c} of a Lyapunov candidate V for x' = F(x).

Pure core: plain, batched, JAX-traceable callables; no MJX, no Flax (`eval/certificate.py` binds it to
an env and the networks). Shapes: d the state dimension, n a batch of cells or points.

A cell C = x_i + prod_j [-h_j, h_j] passes when
    dV(x_i) + dv_gap_i <= -m_i,   m_i = margin_rel |V(x_i)| + margin_abs,   dV(x) = V(F(x)) - V(x),
and its image box F(x_i) +- image_half_i lies in D on the checked axes (`image_axes`); dv_gap_i bounds
sup_C |dV(x) - dV(x_i)|. Cells whose upper bound of V is <= hole_level are exempt from both tests (the
declared hole). A cell also fails if it touches a face of D across an axis of `boundary_fails`, or has a
non-finite value. The level c is the lowest lower bound of V over the failing leaves; every cell with a
lower bound < c has passed or is exempt, so {x in D : V(x) < c} is certified.

Refinement (branch and bound): failing cells whose lower bound is below the running level (the lowest
lower bound among failing leaves that will not be split) are halved along `Refine.split_axes`, best
first, up to `max_depth`; cells at or above it are pruned, and so are those at or above the witness
level, the lowest V(x_i) above the hole at a centre with dV(x_i) >= 0 or F(x_i) outside D (no cell holding
such a point can pass, so the level ends at most there); a spent budget closes the open cells as
failing. With `lazy_coarse`, coarse cells too wait in that order (bounded by V alone) and are stepped
only if their lower bound is below the running level. Whatever the cell sizes, every failing leaf has a
lower bound >= level and the level is the lowest of them.

Soundness (given F's bound). Take x in D with V(x) < c. Its leaf cell has a lower bound <= V(x) < c,
so it passed or is exempt. If it passed, F(x) lies in its image box (dv_gap and image_half are bounds
over the whole cell), which lies in D on the checked axes, and V(F(x)) - V(x) <= dV(x_i) + dv_gap <= -m
< 0, so F(x) is again in {V < c}. If exempt, V(x) <= hole_level. A trajectory from {x in D : V < c}
therefore stays there and loses >= margin_abs of V a step outside the hole: it reaches {V <= hole_level}
in finitely many steps. If also hole_image_level < c (`forward_invariant`: the image of every exempt cell
stays in D with V below hole_image_level), the set is forward invariant as a whole and trajectories stay
in {V <= max(hole_level, hole_image_level)} once in the hole: practical stability to that level.
- The boundary rule is not used above: it only makes c at most min V over the faces it applies to, so
  the certified set stays off them. An axis without it (boundary_fails=False there) gives a set clipped
  by D on that axis, still invariant by the image test.
- An axis left out of `image_axes` is one the caller asserts F keeps in D; the claim is then conditional
  on that assumption (a caller should check it along trajectories).
- "Given F's bound": the bounds of V must be rigorous (interval bounds of the network give this) while
  the bound of F's variation (lip_f, or a bounds_fn's Jacobian bound) is the caller's estimate; one that
  is too small certifies too much, which the audit of trajectories catches.
The hole is asymptotically stable only where a local certificate covers it (`local_certificate`).

Numerics: `certify`, `path_values` and `rollout` switch float64 on themselves (a context manager around
the whole computation); traced callables receive float64 arrays. A step computing in float32 inside is
fine: the relative margin is there for its rounding; a `HostStep` (a float32 simulator outside the
float64 program) passes per-cell data to bounds_fn for a rounding allowance. Floating point is not
outward-rounded: the interval bounds (ibp.py) are widened by a slack of a few eps per term instead.
Caveats: the default LipschitzBounds uses the image box F(x_i) +- L_F ||h||_2 on every axis (a per-axis
F(x_i) +- L_F h box misses part of a rotated cell); with its scalar rule the bottleneck is the shell just
outside the hole, where |dV| ~ |x|^2 must beat ~ ||grad V|| (1 + L_F) ||h||: per-axis bounds_fn help.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# Reason codes of a failing cell: a bit mask, several may be set.
REASON_DECREASE = 1  # dV(x_i) + dv_gap > -margin
REASON_IMAGE = 2  # the image box F(x_i) +- image_half leaves D
REASON_BOUNDARY = 4  # the cell touches the boundary face of D
REASON_NONFINITE = 8  # NaN/inf in F, V or a bound
REASON_UNEVALUATED = 16  # a coarse cell never evaluated (lazy_coarse): its lower bound is at least the level
REASON_NAMES = {REASON_DECREASE: "decrease", REASON_IMAGE: "image", REASON_BOUNDARY: "boundary",
                REASON_NONFINITE: "nonfinite", REASON_UNEVALUATED: "unevaluated"}


def x64():
    """A context manager with float64 on (thread-local: certificates may run in threads)."""
    return jax.enable_x64(True)


# ----------------------------------------------------------------------------- cell bounds


class CellBounds(NamedTuple):
    """What the decrease test needs to know about a cell beyond its centre. All (n,) unless noted.

    v_gap:       >= sup_C |V(x) - V(x_i)|           (lower/upper bounds of V over the cell)
    dv_gap:      >= sup_C |dV(x) - dV(x_i)|         (the Lipschitz margin of the decrease test)
    image_half:  (n, d), F(C) lies in F(x_i) +- image_half
    image_v_gap: >= sup_C |V(F(x)) - V(F(x_i))|     (bounds V after one step from the hole)
    """

    v_gap: jax.Array
    dv_gap: jax.Array
    image_half: jax.Array
    image_v_gap: jax.Array


@dataclasses.dataclass(frozen=True)
class LipschitzBounds:
    """Default `bounds_fn` from scalar per-cell bounds (Berkenkamp et al., NeurIPS 2017).

    lip_f(centres, half) -> (n,): a bound of ||dF/dx||_2 over each cell (estimated by the caller).
    lip_v(centres, half) -> (n,): a rigorous bound of ||grad V||_2 over each box; it is called twice,
    on the cell and on the image box F(x_i) +- r_i (every axis), r_i = L_F,i ||h_i||_2. The image box
    is a cube of radius r_i, not F(x_i) +- L_F h: F(C) lies in the ball of radius r_i, which a
    per-axis L_F h box does not contain in general (a rotation turns a cell's diagonal onto an axis).

    dv_gap = (L_V,cell + L_V,image L_F) ||h||, which is <= max(L_V) (1 + L_F) ||h||, the rule of the
    spec. Hashable (frozen, fields compared by identity), so the jitted evaluator is reused."""

    lip_v: Callable
    lip_f: Callable

    def value_gap(self, centres, half):
        """sup_C |V(x) - V(x_i)| without the step: what `Refine(lazy_coarse=True)` orders cells by."""
        radius = jnp.linalg.norm(half, axis=-1)
        return jnp.asarray(self.lip_v(centres, half), radius.dtype) * radius

    def __call__(self, centres, half, next_centres) -> CellBounds:
        radius = jnp.linalg.norm(half, axis=-1)
        image_radius = jnp.asarray(self.lip_f(centres, half), radius.dtype) * radius
        image_half = jnp.broadcast_to(image_radius[:, None], half.shape)
        v_gap = self.value_gap(centres, half)
        image_v_gap = jnp.asarray(self.lip_v(next_centres, image_half), radius.dtype) * image_radius
        return CellBounds(v_gap, v_gap + image_v_gap, image_half, image_v_gap)


# ----------------------------------------------------------------------------- evaluation


class _Evaluated(NamedTuple):
    """Per-cell results of one batch, numpy arrays of length n."""

    v: np.ndarray
    dv: np.ndarray
    dv_gap: np.ndarray
    margin: np.ndarray
    lower: np.ndarray
    reasons: np.ndarray
    exempt: np.ndarray
    hole_image_upper: np.ndarray  # sup V over the image of an exempt cell (inf if it leaves D), else -inf
    witness: np.ndarray  # V(x_i) where the centre itself cannot be certified (below), else inf


@functools.partial(jax.jit, static_argnames=("step_fn",))
def _traced_step(centres, *, step_fn):
    """F on a batch, traced in float64 (a step_fn that is not a HostStep)."""
    return jnp.asarray(step_fn(centres), jnp.float64)


def _call(fn, *args, **optional):
    """fn(*args, **the optional keywords that are not None): callables that take no aux or params need not."""
    return fn(*args, **{k: v for k, v in optional.items() if v is not None})


@functools.partial(jax.jit, static_argnames=("v_fn", "bounds_fn"))
def _lower_batch(centres, half, fn_params, *, v_fn, bounds_fn):
    """(V at the centres, lower bounds of V over the cells) from V and bounds_fn.value_gap alone (no step)."""
    v = jnp.asarray(_call(v_fn, centres, params=fn_params), jnp.float64)
    gap = jnp.asarray(_call(bounds_fn.value_gap, centres, half, params=fn_params), jnp.float64)
    return v, jnp.where(jnp.isfinite(v) & jnp.isfinite(gap), v - gap, -jnp.inf)


@functools.partial(jax.jit, static_argnames=("v_fn", "bounds_fn"))
def _evaluate_batch(centres, half, x_next, aux, fn_params, lo, hi, margin_rel, margin_abs, hole_level,
                    boundary_axes, image_axes, *, v_fn, bounds_fn):
    """The decrease test on a batch of cells (n, d) whose steps x_next (n, d) are known; one compile per
    batch shape and callables. aux: the HostStep's per-cell data for bounds_fn, or None. fn_params: a
    traced pytree for v_fn and bounds_fn (new values need no new compile), or None."""
    f64 = jnp.float64
    x_next = jnp.asarray(x_next, f64)
    v = jnp.asarray(_call(v_fn, centres, params=fn_params), f64)
    v_next = jnp.asarray(_call(v_fn, x_next, params=fn_params), f64)
    b = _call(bounds_fn, centres, half, x_next, aux=aux, params=fn_params)
    v_gap, dv_gap = jnp.asarray(b.v_gap, f64), jnp.asarray(b.dv_gap, f64)
    image_half, image_v_gap = jnp.asarray(b.image_half, f64), jnp.asarray(b.image_v_gap, f64)
    dv = v_next - v

    v_finite = jnp.isfinite(v) & jnp.isfinite(v_gap)
    lower = jnp.where(v_finite, v - v_gap, -jnp.inf)  # an unknown V bounds nothing: -inf is safe
    upper = jnp.where(v_finite, v + v_gap, jnp.inf)
    finite = (v_finite & jnp.isfinite(v_next) & jnp.isfinite(dv_gap) & jnp.isfinite(image_v_gap)
              & jnp.all(jnp.isfinite(x_next) & jnp.isfinite(image_half), -1))
    margin = margin_rel * jnp.abs(v) + margin_abs
    decrease_ok = dv + dv_gap <= -margin  # False on NaN
    inside = (x_next - image_half >= lo) & (x_next + image_half <= hi)
    image_ok = jnp.all(inside | ~image_axes, -1)
    tol = 1e-9 * (hi - lo)
    touches = jnp.any(((centres - half <= lo + tol) | (centres + half >= hi - tol)) & boundary_axes, -1)
    exempt = upper <= hole_level

    reasons = (jnp.where(~exempt & ~decrease_ok, REASON_DECREASE, 0)
               | jnp.where(~exempt & ~image_ok, REASON_IMAGE, 0)
               | jnp.where(touches, REASON_BOUNDARY, 0)
               | jnp.where(~finite, REASON_NONFINITE, 0))
    image_upper = jnp.where(image_ok & finite, v_next + image_v_gap, jnp.inf)
    hole_image_upper = jnp.where(exempt, image_upper, -jnp.inf)
    # A centre with dV(x_i) >= 0, or whose own image leaves D, fails in every cell that holds it, however
    # small: so the final level is at most V(x_i) (when V(x_i) is above the hole), whatever refinement does.
    centre_out = jnp.any(((x_next < lo) | (x_next > hi)) & image_axes, -1)
    witness = jnp.where(jnp.isfinite(v) & (v > hole_level) & ((dv >= 0) | centre_out), v, jnp.inf)
    return v, dv, dv_gap, margin, lower, reasons, exempt & (reasons == 0), hole_image_upper, witness


@dataclasses.dataclass(frozen=True)
class HostStep:
    """A step F that runs outside the float64 program, e.g. a float32 simulator jitted on its own.

    fn(centres: np.ndarray (n, d) float64) -> (x_next (n, d), aux (n, k)): called on host arrays in
    batches of the fixed size `batch_size` (padded), inside the x64 context (switch it off around a
    float32 program). aux is per-cell data passed on as bounds_fn(centres, half, x_next, aux), e.g. a
    Jacobian bound looked up from the cell's coarse parent."""

    fn: Callable


def _axis_mask(value, d: int, name: str) -> np.ndarray:
    """A per-axis bool (d,) from a bool or a sequence of d bools."""
    mask = np.broadcast_to(np.asarray(value, bool), (d,)) if np.ndim(value) == 0 else np.asarray(value, bool)
    if mask.shape != (d,):
        raise ValueError(f"{name}: need a bool or {d} bools, got {value!r}")
    return mask.copy()


class _Evaluator:
    """Runs the step and `_evaluate_batch` over any number of cells in fixed-size, padded batches."""

    def __init__(self, step_fn, v_fn, bounds_fn, fn_params, lo, hi, margin_rel, margin_abs, hole_level,
                 boundary_axes, image_axes, batch_size):
        self.step_fn = step_fn
        self.fns = {"v_fn": v_fn, "bounds_fn": bounds_fn}
        self.fn_params = fn_params
        self.args = (jnp.asarray(lo), jnp.asarray(hi), jnp.float64(margin_rel), jnp.float64(margin_abs),
                     jnp.float64(hole_level), jnp.asarray(boundary_axes), jnp.asarray(image_axes))
        self.batch_size = batch_size
        self.n_evaluated = 0

    def _step(self, centres: np.ndarray):
        if isinstance(self.step_fn, HostStep):
            x_next, aux = self.step_fn.fn(centres)
            return jnp.asarray(np.asarray(x_next, float)), jnp.asarray(np.asarray(aux, float))
        return _traced_step(jnp.asarray(centres), step_fn=self.step_fn), None

    def _padded(self, centres: np.ndarray, half: np.ndarray):
        """(c, h, real) batches of the fixed size: the last real cell repeated (finite, dropped later)."""
        for start in range(0, len(centres), self.batch_size):
            c, h = centres[start:start + self.batch_size], half[start:start + self.batch_size]
            real = len(c)
            if real < self.batch_size:
                c = np.concatenate([c, np.repeat(c[-1:], self.batch_size - real, 0)])
                h = np.concatenate([h, np.repeat(h[-1:], self.batch_size - real, 0)])
            yield c, h, real

    def lower(self, centres: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(V at the centres, lower bounds of V over the cells), both (n,), without stepping them."""
        parts = [[np.asarray(a)[:real] for a in _lower_batch(jnp.asarray(c), jnp.asarray(h), self.fn_params,
                                                              **self.fns)]
                 for c, h, real in self._padded(centres, half)]
        return tuple(np.concatenate(cols) for cols in zip(*parts, strict=True))

    def __call__(self, centres: np.ndarray, half: np.ndarray) -> _Evaluated:
        n = len(centres)
        if n == 0:
            return _Evaluated(*(np.zeros(0, t) for t in (float, float, float, float, float, int, bool, float, float)))
        parts = []
        for c, h, real in self._padded(centres, half):
            x_next, aux = self._step(c)
            out = _evaluate_batch(jnp.asarray(c), jnp.asarray(h), x_next, aux, self.fn_params, *self.args,
                                  **self.fns)
            parts.append([np.asarray(a)[:real] for a in out])
        self.n_evaluated += n
        return _Evaluated(*(np.concatenate(cols) for cols in zip(*parts, strict=True)))


# ----------------------------------------------------------------------------- cells and results


class FailedCells(NamedTuple):
    """Failing leaf cells, arrays over the m cells: centres/half (m, d), the rest (m,).

    reasons is a bit mask of REASON_*; lower the lower bound of V over the cell; dv, dv_gap, margin
    the terms of the test dV(x_i) + dv_gap <= -margin."""

    centres: np.ndarray
    half: np.ndarray
    depth: np.ndarray
    lower: np.ndarray
    reasons: np.ndarray
    dv: np.ndarray
    dv_gap: np.ndarray
    margin: np.ndarray

    @staticmethod
    def empty(d: int) -> FailedCells:
        return FailedCells(np.zeros((0, d)), np.zeros((0, d)), np.zeros(0, int), np.zeros(0), np.zeros(0, int),
                           np.zeros(0), np.zeros(0), np.zeros(0))

    def select(self, mask_or_index) -> FailedCells:
        return FailedCells(*(a[mask_or_index] for a in self))

    @staticmethod
    def concat(parts: list[FailedCells]) -> FailedCells:
        return FailedCells(*(np.concatenate(cols) for cols in zip(*parts, strict=True)))

    def reason_counts(self) -> dict[str, int]:
        return {name: int(np.sum((self.reasons & code) != 0)) for code, name in REASON_NAMES.items()}


class Refine(NamedTuple):
    """Adaptive refinement (branch and bound) of failing cells.

    max_depth: how often a coarse cell may be halved (0: the uniform grid only).
    split_axes: the axes that are halved (default all: 2^d children).
    max_evaluations: a budget of cell evaluations; when spent, the open cells count as failing.
    batches_per_round: children evaluated per round, in batches. 1 (best first at the finest grain) spends
        the fewest evaluations, which is what an expensive step_fn wants; more amortise the per-round
        numpy book-keeping (O(open cells)) when the step is cheap, at the price of more evaluations.
    split_boundary: halve cells that fail by the boundary rule alone (default). Splitting cannot make them
        pass, only raise their lower bounds a little (a level a little higher); False keeps them whole,
        which saves the evaluations along D's faces once the sublevel set reaches them.
    lazy_coarse: bound V over every coarse cell first (bounds_fn.value_gap, no step) and evaluate coarse
        cells best first too, so those whose lower bound reaches the running level are never stepped
        (they stay failing leaves, REASON_UNEVALUATED). Same level, fewer steps when the set is small."""

    max_depth: int = 0
    split_axes: tuple[int, ...] | None = None
    max_evaluations: int | None = None
    batches_per_round: int = 1
    split_boundary: bool = True
    lazy_coarse: bool = False


class Certificate(NamedTuple):
    """Result of `certify`.

    level: c, the certified set is {x in D : V(x) < c}; -inf when nothing is certified.
    hole_level: the declared hole {V <= hole_level}; certified trajectories reach it in finitely many
        steps (V falls by >= margin_abs a step outside it).
    hole_image_level: sup of V one step after an exempt (hole) cell, inf if such an image may leave D,
        -inf with no exempt cell. forward_invariant = hole_image_level < level: then {V < c} is forward
        invariant and trajectories stay in {V <= max(hole_level, hole_image_level)} once they reach the hole.
    limiting: the failing cell that sets the level (a FailedCells of length 0 or 1); after a stop at the
        floor, the one that made it (the lowest closed leaf, or the witness cell).
    failures: every failing leaf cell (those with lower >= level need no further work).
    n_evaluated: cells evaluated (coarse and refined), and evaluated_by_depth (max_depth + 1,) per depth;
    n_passed, n_exempt: leaf cells that passed / were exempt.
    budget_exhausted: refinement stopped at Refine.max_evaluations (the level is still sound).
    witness_level: the lowest V(x_i) above the hole at a centre that no cell can certify (inf if none).
    stopped_at_floor: the search stopped once the level was sure to end at or below level_floor.
    """

    level: float
    hole_level: float
    hole_image_level: float
    forward_invariant: bool
    limiting: FailedCells
    failures: FailedCells
    n_evaluated: int
    evaluated_by_depth: tuple[int, ...]
    n_passed: int
    n_exempt: int
    grid_shape: tuple[int, ...]
    coarse_half: np.ndarray
    finest_half: np.ndarray
    budget_exhausted: bool
    witness_level: float = math.inf
    stopped_at_floor: bool = False


def grid_shape_and_half(lo, hi, spacing) -> tuple[tuple[int, ...], np.ndarray]:
    """Cells per axis (the spacing is shrunk to tile D exactly) and the half widths (d,)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    spacing = np.broadcast_to(np.asarray(spacing, float), lo.shape)
    counts = np.maximum(1, np.ceil((hi - lo) / spacing - 1e-9)).astype(int)
    return tuple(int(k) for k in counts), 0.5 * (hi - lo) / counts


def _coarse_centres(lo, half, shape, start: int, stop: int) -> np.ndarray:
    """Centres (stop - start, d) of the coarse cells with flat indices start..stop-1."""
    index = np.stack(np.unravel_index(np.arange(start, stop), shape), -1)
    return lo + (2 * index + 1) * half


def _child_offsets(d: int, split_axes) -> np.ndarray:
    """Signs (k, d) of the children's centres relative to the parent's, in units of the child half."""
    axes = range(d) if split_axes is None else split_axes
    signs = np.zeros((1, d))
    for axis in axes:
        plus, minus = signs.copy(), signs.copy()
        plus[:, axis], minus[:, axis] = 1.0, -1.0
        signs = np.concatenate([minus, plus])
    return signs


def _split(cells: FailedCells, split_axes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Children (centres, half, depth) of the cells, halving along split_axes."""
    d = cells.centres.shape[1]
    signs = _child_offsets(d, split_axes)
    split_mask = np.abs(signs).max(0) > 0
    child_half = np.where(split_mask, 0.5 * cells.half, cells.half)  # (m, d)
    centres = cells.centres[:, None, :] + signs[None] * child_half[:, None, :]
    half = np.broadcast_to(child_half[:, None, :], centres.shape)
    depth = np.broadcast_to(cells.depth[:, None] + 1, centres.shape[:2])
    return centres.reshape(-1, d), half.reshape(-1, d).copy(), depth.reshape(-1).copy()


def _failed(ev: _Evaluated, centres, half, depth) -> FailedCells:
    mask = ev.reasons != 0
    return FailedCells(centres[mask], half[mask], depth[mask], ev.lower[mask], ev.reasons[mask], ev.dv[mask],
                       ev.dv_gap[mask], ev.margin[mask])


class _Search:
    """Book-keeping of the branch and bound: the running level and the failing leaves."""

    def __init__(self, d: int, max_depth: int, split_boundary: bool = True):
        self.max_depth = max_depth
        self.split_boundary = split_boundary
        self.level = math.inf  # lowest lower bound among failing leaves that will not be split
        self.witness_level = math.inf  # the lowest V(x_i) at a centre no cell can certify: the level's ceiling
        self.witness_cell = FailedCells.empty(d)
        self.final: list[FailedCells] = []  # failing leaves at max depth (or out of budget)
        self.pruned: list[FailedCells] = []  # failing leaves with lower >= level: never needed
        self.open = FailedCells.empty(d)  # failing leaves that may still be split
        self.pending = FailedCells.empty(d)  # coarse cells not evaluated yet (lazy_coarse)
        self.pending_v = np.zeros(0)  # V at their centres: the order they are evaluated in
        self.n_passed = self.n_exempt = 0
        self.evaluated_by_depth = np.zeros(max_depth + 1, int)
        self.hole_image_level = -math.inf

    def add(self, ev: _Evaluated, centres, half, depth):
        self.evaluated_by_depth += np.bincount(depth, minlength=self.max_depth + 1)[:self.max_depth + 1]
        self.n_exempt += int(ev.exempt.sum())
        self.n_passed += int(((ev.reasons == 0) & ~ev.exempt).sum())
        if ev.exempt.any():
            self.hole_image_level = max(self.hole_image_level, float(ev.hole_image_upper[ev.exempt].max()))
        if ev.witness.min(initial=math.inf) < self.witness_level:
            best = int(np.argmin(ev.witness))
            self.witness_level = float(ev.witness[best])
            self.witness_cell = _failed(ev, centres, half, depth).select(
                np.flatnonzero(ev.reasons != 0) == best)  # a witness fails its decrease or image test
        failed = _failed(ev, centres, half, depth)
        final = failed.depth >= self.max_depth
        if not self.split_boundary:
            final |= failed.reasons == REASON_BOUNDARY
        self.close(failed.select(final))
        self.open = FailedCells.concat([self.open, failed.select(~final)])

    def close(self, cells: FailedCells):
        """Cells that stay failing leaves: the level can be no higher than their lower bounds."""
        if len(cells.lower):
            self.final.append(cells)
            self.level = min(self.level, float(cells.lower.min()))

    def add_pending(self, centres, half, v, lower):
        n = len(lower)
        nan = np.full(n, np.nan)
        cells = FailedCells(centres, half, np.zeros(n, int), lower, np.full(n, REASON_UNEVALUATED), nan, nan, nan)
        self.pending = FailedCells.concat([self.pending, cells])
        self.pending_v = np.concatenate([self.pending_v, np.where(np.isfinite(v), v, -np.inf)])

    def prune(self):
        """Cells whose lower bound reaches the running level, or the witnesses' ceiling, are never needed:
        the final level is at most both."""
        for pool in ("open", "pending"):
            cells = getattr(self, pool)
            keep = cells.lower < min(self.level, self.witness_level)
            self.pruned.append(cells.select(~keep))
            setattr(self, pool, cells.select(keep))
            if pool == "pending":
                self.pending_v = self.pending_v[keep]

    def pop_lowest(self, k: int, pool: str = "open") -> FailedCells:
        """Remove and return k cells of the pool: the open cells with the lowest lower bounds (best first);
        the pending ones with the lowest V at their centres (where the level and the witnesses are likely
        found; a loose bound gives a far lower bound to a cell with a high V)."""
        cells = getattr(self, pool)
        key = self.pending_v if pool == "pending" else cells.lower
        k = min(k, len(key))
        index = np.argpartition(key, k - 1)[:k] if k < len(key) else np.arange(k)
        taken = np.zeros(len(key), bool)
        taken[index] = True
        setattr(self, pool, cells.select(~taken))
        if pool == "pending":
            self.pending_v = self.pending_v[~taken]
        return cells.select(taken)

    def next_pool(self) -> str | None:
        """Where the lowest lower bound is: "pending" (evaluate coarse cells), "open" (split), or None."""
        lows = {pool: getattr(self, pool).lower for pool in ("pending", "open")}
        lows = {pool: float(low.min()) for pool, low in lows.items() if len(low)}
        return min(lows, key=lows.get) if lows else None


def certify(
    step_fn: Callable,
    v_fn: Callable,
    lo,
    hi,
    spacing,
    *,
    lip_v: Callable | None = None,
    lip_f: Callable | None = None,
    bounds_fn: Callable | None = None,
    margin_rel: float = 1e-7,
    margin_abs: float = 1e-9,
    hole_level: float = 0.0,
    refine: Refine | int = 0,
    boundary_fails=True,
    image_axes=True,
    fn_params=None,
    level_floor: float = -math.inf,
    batch_size: int = 4096,
) -> Certificate:
    """Certify the largest sublevel set {x in D : V(x) < c} on a grid over the box D = [lo, hi].

    step_fn(x: (n, d)) -> (n, d), the true closed-loop step F, traced in float64; or a HostStep, run
    outside the float64 program on host batches, whose aux goes to bounds_fn. v_fn(x: (n, d)) -> (n,),
    the candidate V. Bounds: either lip_v and lip_f (see LipschitzBounds: lip_v must bound ||grad V|| on any box it is
    given, it is called on the cell and on the image box), or bounds_fn(centres, half, next_centres) ->
    CellBounds for tighter, e.g. per-axis, margins (dv_gap = sum_j Lambda_ij h_j). All callables must be
    JAX-traceable and are traced once per batch shape; pass the same function objects to reuse compiles.
    spacing: coarse cell widths (scalar or (d,)), shrunk to tile D exactly.
    refine: Refine(...) or an int max_depth; failing cells with a lower bound below the running level
        are halved, best first, up to max_depth. The level stays the lowest lower bound among the failing
        leaves, whatever their sizes.
    boundary_fails: a bool, or one per axis: cells touching a face of D across such an axis cap the level
        (default: every axis). False on an axis clips the certified set {x in D: V < c} by D there, which
        soundness allows (the image test keeps it invariant); the level may then be +inf.
    image_axes: a bool, or one per axis: the axes on which the image box must stay in D (default all).
        An axis left out is one the caller knows F keeps in D by other means (stated as an assumption).
    fn_params: a pytree passed, traced, as v_fn(x, params=fn_params) and bounds_fn(..., params=fn_params):
        a network's weights, so that another run's weights reuse the compiled program.
    level_floor: a level below which the caller has no use for the exact answer (V's minimum on D: the set
        is empty; or the hole's level: nothing beyond the hole). Once the running level or the witness
        level is at or below it, the final level will be too, so the search stops (`stopped_at_floor`);
        the level reported is then the lowest lower bound among the leaves so far (sound, not tight).
    """
    if bounds_fn is None:
        if lip_v is None or lip_f is None:
            raise ValueError("pass lip_v and lip_f, or bounds_fn")
        bounds_fn = LipschitzBounds(lip_v, lip_f)
    refine = Refine(max_depth=refine) if isinstance(refine, int) else refine
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = lo.shape[0]
    shape, coarse_half = grid_shape_and_half(lo, hi, spacing)
    n_children = len(_child_offsets(d, refine.split_axes))
    with x64():
        fn_params = None if fn_params is None else jax.tree_util.tree_map(jnp.asarray, fn_params)
        evaluate = _Evaluator(step_fn, v_fn, bounds_fn, fn_params, lo, hi, margin_rel, margin_abs, hole_level,
                              _axis_mask(boundary_fails, d, "boundary_fails"), _axis_mask(image_axes, d, "image_axes"),
                              batch_size)
        search = _Search(d, refine.max_depth, refine.split_boundary)
        if refine.lazy_coarse and not hasattr(bounds_fn, "value_gap"):
            raise ValueError("lazy_coarse needs bounds_fn.value_gap(centres, half[, params])")
        n_coarse = math.prod(shape)
        chunk = 16 * batch_size
        for start in range(0, n_coarse, chunk):  # generated in chunks: the coarse grid may be large
            centres = _coarse_centres(lo, coarse_half, shape, start, min(start + chunk, n_coarse))
            half = np.broadcast_to(coarse_half, centres.shape).copy()
            if refine.lazy_coarse:
                search.add_pending(centres, half, *evaluate.lower(centres, half))
            else:
                search.add(evaluate(centres, half), centres, half, np.zeros(len(centres), int))
                search.prune()
        budget_exhausted = stopped_at_floor = False
        while True:
            search.prune()
            pool = search.next_pool()
            if pool is None:
                break
            if min(search.level, search.witness_level) <= level_floor:
                stopped_at_floor = True
                break
            k = max(1, refine.batches_per_round * batch_size // n_children)  # cells taken from the pool
            cost = min(k, len(getattr(search, pool).lower)) * (n_children if pool == "open" else 1)
            budget = refine.max_evaluations
            if budget is not None and evaluate.n_evaluated + cost > budget:
                budget_exhausted = True
                search.close(search.open)  # unsplit failing cells: sound, just lower
                search.close(search.pending)  # unevaluated cells too
                search.open = search.pending = FailedCells.empty(d)
                search.pending_v = np.zeros(0)
                break
            if pool == "pending":
                cells = search.pop_lowest(k, "pending")
                search.add(evaluate(cells.centres, cells.half), cells.centres, cells.half, cells.depth)
            else:
                centres, half, depth = _split(search.pop_lowest(k), refine.split_axes)
                search.add(evaluate(centres, half), centres, half, depth)
    failures = FailedCells.concat([*search.final, *search.pruned, search.open, search.pending])
    level = float(failures.lower.min()) if len(failures.lower) else math.inf  # = search.level without witnesses
    limiting = failures.select(np.argsort(failures.lower)[:1]) if len(failures.lower) else failures
    if stopped_at_floor:  # what made the stop: the lowest closed leaf, or the witness
        closed = FailedCells.concat([FailedCells.empty(d), *search.final])
        limiting = (closed.select(np.argsort(closed.lower)[:1]) if search.level <= level_floor
                    else search.witness_cell)
    finest = coarse_half / 2.0 ** refine.max_depth if refine.split_axes is None else coarse_half.copy()
    if refine.split_axes is not None:
        finest[list(refine.split_axes)] /= 2.0 ** refine.max_depth
    return Certificate(
        level=level,
        hole_level=float(hole_level),
        hole_image_level=search.hole_image_level,
        forward_invariant=bool(search.hole_image_level < level),
        limiting=limiting,
        failures=failures,
        n_evaluated=evaluate.n_evaluated,
        evaluated_by_depth=tuple(int(k) for k in search.evaluated_by_depth),
        n_passed=search.n_passed,
        n_exempt=search.n_exempt,
        grid_shape=shape,
        coarse_half=coarse_half,
        finest_half=finest,
        budget_exhausted=budget_exhausted,
        witness_level=search.witness_level,
        stopped_at_floor=stopped_at_floor,
    )


# ----------------------------------------------------------------------------- local certificate


class LocalCertificate(NamedTuple):
    """Quadratic certificate of the linearisation x' - g = A (x - g) on the regulated block.

    P solves A_r^T P A_r - P = -Q; V_loc(x) = (x - g)_r^T P (x - g)_r then satisfies
    V_loc(A x) <= contraction * V_loc(x) with contraction = lambda_max(P^-1 A_r^T P A_r) < 1."""

    spectral_radius: float
    stable: bool
    P: np.ndarray
    Q: np.ndarray
    contraction: float
    regulated: np.ndarray


def solve_discrete_lyapunov(a, q) -> np.ndarray:
    """P with a^T P a - P = -q, by the Kronecker form (I - a^T (x) a^T) vec P = vec q (small d)."""
    a, q = np.asarray(a, float), np.asarray(q, float)
    d = a.shape[0]
    p = np.linalg.solve(np.eye(d * d) - np.kron(a.T, a.T), q.reshape(-1)).reshape(d, d)
    return 0.5 * (p + p.T)


def local_certificate(a, q=None, regulated=None, coupling_tol: float = 1e-9) -> LocalCertificate:
    """Spectral radius and Lyapunov matrix of the (regulated block of the) linearisation A (d, d).

    regulated: indices of the coordinates driven to g (default all). The others (e.g. a cart position
    no reward regulates) must not drive the regulated ones: A[r, not r] = 0, checked."""
    a = np.asarray(a, float)
    d = a.shape[0]
    regulated = np.arange(d) if regulated is None else np.asarray(regulated)
    others = np.setdiff1d(np.arange(d), regulated)
    if others.size and np.abs(a[np.ix_(regulated, others)]).max() > coupling_tol:
        raise ValueError("the unregulated coordinates drive the regulated block: no block certificate")
    a_r = a[np.ix_(regulated, regulated)]
    q = np.eye(len(regulated)) if q is None else np.asarray(q, float)
    rho = float(np.abs(np.linalg.eigvals(a_r)).max())
    if rho >= 1.0:
        return LocalCertificate(rho, False, np.full_like(q, np.nan), q, math.inf, regulated)
    p = solve_discrete_lyapunov(a_r, q)
    contraction = float(np.linalg.eigvals(np.linalg.solve(p, a_r.T @ p @ a_r)).real.max())
    return LocalCertificate(rho, bool(np.linalg.eigvalsh(p).min() > 0), p, q, contraction, regulated)


def ellipsoid_level_in_box(p, centre, lo, hi) -> float:
    """Largest c with {x : (x - centre)^T P (x - centre) <= c} inside the box [lo, hi].

    The ellipsoid's half extent along axis j is sqrt(c (P^-1)_jj)."""
    centre, lo, hi = (np.asarray(a, float) for a in (centre, lo, hi))
    room = np.minimum(hi - centre, centre - lo)
    if np.any(room < 0):
        return 0.0
    return float(np.min(room**2 / np.diag(np.linalg.inv(p))))


def ellipsoid_level_in_ellipsoid(p_inner, p_outer, level_outer: float) -> float:
    """Largest c with {x^T P_inner x <= c} inside {x^T P_outer x <= level_outer} (same centre).

    max of x^T P_outer x on {x^T P_inner x <= c} is c lambda_max(P_inner^-1 P_outer). Use it to fit a
    quadratic hole inside the local certificate's ellipsoid, or the ellipsoid inside a quadratic hole."""
    lam = float(np.linalg.eigvals(np.linalg.solve(p_inner, p_outer)).real.max())
    return level_outer / lam


# ----------------------------------------------------------------------------- shares and audit


def certified_share(v_at_points, level: float, masks: Mapping[str, np.ndarray] | None = None,
                    in_domain=None) -> dict[str, float]:
    """Share of test points with V(x) < level (and inside D, when in_domain (n,) is given).

    v_at_points: (n,). masks: named boolean (n,) subsets; the share on each, plus "all". An empty
    subset gives nan."""
    v = np.asarray(v_at_points, float)
    certified = v < level
    if in_domain is not None:
        certified &= np.asarray(in_domain, bool)
    subsets = {"all": np.ones(v.shape, bool), **(masks or {})}
    return {name: float(certified[np.asarray(m, bool)].mean()) if np.any(m) else math.nan
            for name, m in subsets.items()}


def rollout(step_fn: Callable, x0, n_steps: int) -> np.ndarray:
    """Trajectories (n, n_steps + 1, d) of x' = step_fn(x) from x0 (n, d), in float64."""
    with x64():
        def body(x, _):
            x_next = jnp.asarray(step_fn(x), jnp.float64)
            return x_next, x_next

        x0 = jnp.asarray(x0, jnp.float64)
        _, path = jax.lax.scan(body, x0, None, length=n_steps)
        return np.asarray(jnp.concatenate([x0[None], path]).transpose(1, 0, 2))


def path_values(v_fn: Callable, paths) -> np.ndarray:
    """V along trajectories (n, T + 1, d) -> (n, T + 1), in float64."""
    paths = np.asarray(paths, float)
    n, t, d = paths.shape
    with x64():
        return np.asarray(v_fn(jnp.asarray(paths.reshape(-1, d)))).reshape(n, t)


class Audit(NamedTuple):
    """Soundness audit of a certificate against trajectories.

    certified: (n,) bool, V(x_0) < level. violations: indices of certified points that left
    {V <= max(level, hole_level)} or did not converge. exit_step: per violation, the first step with V
    above that bound (or NaN V), -1 if it never left but did not converge. ok: no violation."""

    certified: np.ndarray
    violations: np.ndarray
    exit_step: np.ndarray
    left: np.ndarray
    not_converged: np.ndarray
    ok: bool


def audit(v_paths, level: float, converged, hole_level: float = 0.0) -> Audit:
    """Check every certified test point against its trajectory; violations are reported, never smoothed.

    v_paths: (n, T + 1), V along each trajectory (path_values). converged: (n,) bool, the caller's verdict
    (e.g. the final state near g, or, for practical stability, final V <= hole_level). Inside the hole V may
    rise (the hole is exempt from the decrease test), but never above max(level, hole_level)."""
    v_paths = np.asarray(v_paths, float)
    converged = np.asarray(converged, bool)
    certified = v_paths[:, 0] < level
    outside = ~(v_paths <= max(level, hole_level))  # NaN counts as outside
    left = certified & outside.any(1)
    not_converged = certified & ~converged
    violations = np.flatnonzero(left | not_converged)
    exit_step = np.where(outside[violations].any(1), outside[violations].argmax(1), -1)
    return Audit(certified, violations, exit_step, np.flatnonzero(left), np.flatnonzero(not_converged),
                 ok=not len(violations))
