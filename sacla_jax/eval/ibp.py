"""Interval bounds of an MLP's outputs and Jacobian over boxes (pure JAX, batched over boxes).

An MLP here is f(x) = W_L^T act(... act(W_1^T x + b_1) ...) + b_L, given as `layers`, a list of
(W, b) with W of shape (in, out) as Flax's Dense stores it (row-vector convention: z = x @ W + b).
The activation is applied after every layer but the last.

Bounds are plain interval arithmetic in the dtype of the inputs (float64 when x64 is on, which
`certify` switches on): the pre-activations are propagated as centre +- radius, the slopes act'(z)
are bounded on those intervals, and the Jacobian W_L^T diag(act'(z_{L-1})) ... W_1^T is propagated
forward as an interval matrix. Floating-point rounding is not directed; the final bounds are widened
by a relative slack many times the accumulated rounding, which is the only concession to it.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

Layers = Sequence[tuple[jax.Array, jax.Array]]


def _tanh_slope(z):
    return 1.0 - jnp.tanh(z) ** 2


def _sigmoid_slope(z):
    s = jax.nn.sigmoid(z)
    return s * (1.0 - s)


def _bell_slope_bounds(slope, z_lo, z_hi):
    """Bounds of an even slope that decreases in |z| (tanh', sigmoid') on [z_lo, z_hi]."""
    near = jnp.where((z_lo <= 0) & (z_hi >= 0), 0.0, jnp.minimum(jnp.abs(z_lo), jnp.abs(z_hi)))
    far = jnp.maximum(jnp.abs(z_lo), jnp.abs(z_hi))
    return slope(far), slope(near)


def _slope_bounds(activation: str, z_lo, z_hi):
    """(lower, upper) bounds of act'(z) for z in [z_lo, z_hi], elementwise."""
    if activation == "tanh":
        return _bell_slope_bounds(_tanh_slope, z_lo, z_hi)
    if activation == "sigmoid":
        return _bell_slope_bounds(_sigmoid_slope, z_lo, z_hi)
    if activation == "relu":
        # relu' is 0 or 1; an interval reaching 0 gets the Clarke range [0, 1]
        return (z_lo > 0).astype(z_lo.dtype), (z_hi >= 0).astype(z_hi.dtype)
    if activation == "softplus":
        return jax.nn.sigmoid(z_lo), jax.nn.sigmoid(z_hi)
    if activation in ("identity", "linear"):
        return jnp.ones_like(z_lo), jnp.ones_like(z_hi)
    raise ValueError(f"unsupported activation {activation!r}")


_MONOTONE_ACTIVATIONS = {
    "tanh": jnp.tanh,
    "sigmoid": jax.nn.sigmoid,
    "relu": jax.nn.relu,
    "softplus": jax.nn.softplus,
    "identity": lambda z: z,
    "linear": lambda z: z,
}


def _affine_interval(x_lo, x_hi, w, b):
    """Interval of x @ w + b over the box [x_lo, x_hi]; shapes (n, in) -> (n, out)."""
    mid = 0.5 * (x_lo + x_hi) @ w + b
    rad = 0.5 * (x_hi - x_lo) @ jnp.abs(w)
    return mid - rad, mid + rad


def _interval_product(a_lo, a_hi, b_lo, b_hi):
    """Elementwise interval product [a] * [b]."""
    products = jnp.stack([a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi])
    return products.min(0), products.max(0)


def _scale_by_nonneg(a_lo, a_hi, s_lo, s_hi):
    """[a] * [s] for 0 <= s_lo <= s_hi (an activation's slope): each end picks its factor by its sign."""
    return (jnp.where(a_lo < 0, a_lo * s_hi, a_lo * s_lo), jnp.where(a_hi > 0, a_hi * s_hi, a_hi * s_lo))


def _slack(layers: Layers, dtype) -> float:
    """Relative widening that covers the rounding of the interval sums (a few eps per term)."""
    terms = sum(int(w.shape[0]) for w, _ in layers)
    return 8.0 * terms * float(jnp.finfo(dtype).eps)


def _widen(lo, hi, slack):
    pad = slack * jnp.maximum(jnp.abs(lo), jnp.abs(hi))
    return lo - pad, hi + pad


def mlp_output_interval(layers: Layers, activation: str, lo, hi):
    """Interval [f_lo, f_hi] of the MLP's outputs over each box.

    lo, hi: (n, d) box corners. Returns two (n, out) arrays."""
    if activation not in _MONOTONE_ACTIVATIONS:
        raise ValueError(f"unsupported activation {activation!r}")
    act = _MONOTONE_ACTIVATIONS[activation]
    x_lo, x_hi = jnp.asarray(lo), jnp.asarray(hi)
    for i, (w, b) in enumerate(layers):
        z_lo, z_hi = _affine_interval(x_lo, x_hi, jnp.asarray(w, x_lo.dtype), jnp.asarray(b, x_lo.dtype))
        last = i == len(layers) - 1
        x_lo, x_hi = (z_lo, z_hi) if last else (act(z_lo), act(z_hi))  # act is monotone
    return _widen(x_lo, x_hi, _slack(layers, x_lo.dtype))


def mlp_jacobian_interval(layers: Layers, activation: str, lo, hi, columns=None):
    """Elementwise interval [J_lo, J_hi] of the Jacobian df/dx over each box.

    lo, hi: (n, d). Returns two (n, out, d) arrays with J_lo <= df_k/dx_j <= J_hi at every x in the
    box (for relu: every element of the Clarke Jacobian). columns: the input axes j wanted (a static
    sequence; default all): (n, out, len(columns)), at that fraction of the cost."""
    if activation not in _MONOTONE_ACTIVATIONS:
        raise ValueError(f"unsupported activation {activation!r}")
    act = _MONOTONE_ACTIVATIONS[activation]
    x_lo, x_hi = jnp.asarray(lo), jnp.asarray(hi)
    n, d = x_lo.shape
    seed = np.eye(d)[:, list(range(d) if columns is None else columns)]
    jac_mid = jnp.broadcast_to(jnp.asarray(seed, x_lo.dtype), (n, *seed.shape))
    jac_rad = jnp.zeros_like(jac_mid)
    for i, (w, b) in enumerate(layers):
        w, b = jnp.asarray(w, x_lo.dtype), jnp.asarray(b, x_lo.dtype)
        # the exact factor W^T acts on the centre, |W^T| on the radius
        jac_mid = jnp.einsum("io,nij->noj", w, jac_mid)
        jac_rad = jnp.einsum("io,nij->noj", jnp.abs(w), jac_rad)
        if i == len(layers) - 1:
            break
        z_lo, z_hi = _affine_interval(x_lo, x_hi, w, b)
        s_lo, s_hi = _slope_bounds(activation, z_lo, z_hi)
        j_lo, j_hi = _scale_by_nonneg(jac_mid - jac_rad, jac_mid + jac_rad, s_lo[..., None], s_hi[..., None])
        jac_mid, jac_rad = 0.5 * (j_lo + j_hi), 0.5 * (j_hi - j_lo)
        x_lo, x_hi = act(z_lo), act(z_hi)
    return _widen(jac_mid - jac_rad, jac_mid + jac_rad, _slack(layers, x_lo.dtype))


def _abs_max(lo, hi):
    return jnp.maximum(jnp.abs(lo), jnp.abs(hi))


def _with_output_weights(layers: Layers, out_weights) -> list:
    """The MLP followed by the exact linear reduction f -> f @ out_weights (scalar output)."""
    w_last, b_last = layers[-1]
    weights = jnp.asarray(out_weights, jnp.asarray(w_last).dtype).reshape(-1, 1)
    return [*layers[:-1], (jnp.asarray(w_last) @ weights, jnp.asarray(b_last) @ weights)]


def mlp_grad_bound(layers: Layers, activation: str, lo, hi, out_weights=None, per_axis: bool = False):
    """Rigorous bound of ||grad_x f||_2 of a scalar MLP over each box.

    lo, hi: (n, d). A vector-output MLP needs `out_weights` (out,), bounding grad of f(x) @ out_weights
    (the reduction is folded into the last layer, which is tighter than reducing the bounds).
    Returns (n,), or with per_axis=True the (n, d) bounds of |df/dx_j| (their 2-norm is the (n,) one).
    |f| has the same bound (|.| is 1-Lipschitz), which covers the "abs" Lyapunov form."""
    if out_weights is not None:
        layers = _with_output_weights(layers, out_weights)
    if int(jnp.asarray(layers[-1][0]).shape[1]) != 1:
        raise ValueError("mlp_grad_bound needs a scalar output: pass out_weights for a vector MLP")
    j_lo, j_hi = mlp_jacobian_interval(layers, activation, lo, hi)
    per_coordinate = _abs_max(j_lo, j_hi)[:, 0, :]
    return per_coordinate if per_axis else jnp.linalg.norm(per_coordinate, axis=-1)


def jacobian_norm_bound(j_lo, j_hi):
    """Bound of the spectral norm ||J||_2 from elementwise bounds (n, out, d) -> (n,).

    ||J||_2 <= || |J| ||_2 <= ||M||_2 for 0 <= |J| <= M elementwise (the spectral norm is monotone on
    nonnegative matrices), with M = max(|J_lo|, |J_hi|)."""
    return jnp.linalg.norm(_abs_max(j_lo, j_hi), ord=2, axis=(-2, -1))


def squared_distance_grad_bound(
    layers: Layers, activation: str, lo, hi, target, eps: float = 0.0, centre=None, per_axis: bool = False
):
    """Bound of ||grad V||_2 over each box for V(x) = ||phi(x) - target||^2 + eps ||x - centre||^2.

    This is the "quadratic" Lyapunov form with a fixed goal (target = phi(g), centre = g).
    grad_j V = sum_k 2 (phi_k - t_k) dphi_k/dx_j + 2 eps (x_j - c_j), bounded by interval products.
    lo, hi: (n, d); target: (out,); centre: (d,) (default 0). Returns (n,) or (n, d) with per_axis."""
    lo, hi = jnp.asarray(lo), jnp.asarray(hi)
    phi_lo, phi_hi = mlp_output_interval(layers, activation, lo, hi)
    target = jnp.asarray(target, lo.dtype)
    j_lo, j_hi = mlp_jacobian_interval(layers, activation, lo, hi)
    diff_lo, diff_hi = (phi_lo - target)[..., None], (phi_hi - target)[..., None]
    term_lo, term_hi = _interval_product(diff_lo, diff_hi, j_lo, j_hi)
    centre = jnp.zeros(lo.shape[-1], lo.dtype) if centre is None else jnp.asarray(centre, lo.dtype)
    grad_lo = 2.0 * term_lo.sum(1) + 2.0 * eps * (lo - centre)
    grad_hi = 2.0 * term_hi.sum(1) + 2.0 * eps * (hi - centre)
    grad_lo, grad_hi = _widen(grad_lo, grad_hi, _slack(layers, lo.dtype))
    per_coordinate = _abs_max(grad_lo, grad_hi)
    return per_coordinate if per_axis else jnp.linalg.norm(per_coordinate, axis=-1)


def _mlp_point(layers: Layers, activation: str, x):
    act = _MONOTONE_ACTIVATIONS[activation]
    for w, b in layers[:-1]:
        x = act(x @ jnp.asarray(w, x.dtype) + jnp.asarray(b, x.dtype))
    w, b = layers[-1]
    return x @ jnp.asarray(w, x.dtype) + jnp.asarray(b, x.dtype)


def _interval_intersection(a_lo, a_hi, b_lo, b_hi):
    return jnp.maximum(a_lo, b_lo), jnp.minimum(a_hi, b_hi)


def projected_squared_distance_grad_bound(layers: Layers, activation: str, lo, hi, kept, eps: float = 0.0,
                                          per_axis: bool = False, signed: bool = False):
    """Bound of ||grad V||_2 over each box for V(x) = ||phi(x) - phi(Px)||^2 + eps ||x - Px||^2, P = diag(kept).

    This is the "quadratic" Lyapunov form on its equilibrium SET, g(x) = Px: P keeps the axes g keeps (the
    cart) and zeroes the regulated ones. grad V = 2 M^T delta + 2 eps (I - P) x, with M = J(x) - J(Px) P and
    delta = phi(x) - phi(Px), both bounded as signed intervals (so the sum over k keeps its cancellations).
    delta lies in two intervals, intersected:
      centred: delta(c) +- (|J|_box h + |J|_Pbox P h), c the box centre, h its half widths;
      mean value theorem along the segment from Px to x (inside the hull of the box and its projection):
        |delta_k| <= sum_{j regulated} sup_hull |dphi_k/dx_j| |x_j|, which vanishes on the equilibrium set.
    lo, hi: (n, d); kept: (d,) bools (static). Returns (n,), or (n, d) with per_axis, or with signed the
    interval (grad_lo, grad_hi) (n, d) of the gradient itself."""
    lo, hi = jnp.asarray(lo), jnp.asarray(hi)
    kept_np = np.asarray(kept, bool)
    keep, regulate = np.flatnonzero(kept_np).tolist(), np.flatnonzero(~kept_np).tolist()
    kept = jnp.asarray(kept_np)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    p_lo, p_hi = jnp.where(kept, lo, 0.0), jnp.where(kept, hi, 0.0)
    j_lo, j_hi = mlp_jacobian_interval(layers, activation, lo, hi)  # (n, k, d)
    jp_lo, jp_hi = mlp_jacobian_interval(layers, activation, p_lo, p_hi, keep)  # (n, k, kept)
    jh = _abs_max(*mlp_jacobian_interval(layers, activation, jnp.minimum(lo, p_lo), jnp.maximum(hi, p_hi),
                                         regulate))  # (n, k, regulated)
    mvt = jnp.sum(jh * _abs_max(lo, hi)[:, None, regulate], -1)  # (n, k)
    delta_c = _mlp_point(layers, activation, centre) - _mlp_point(layers, activation, jnp.where(kept, centre, 0.0))
    width = (jnp.sum(_abs_max(j_lo, j_hi) * half[:, None, :], -1)
             + jnp.sum(_abs_max(jp_lo, jp_hi) * half[:, None, keep], -1))
    delta_lo, delta_hi = _interval_intersection(delta_c - width, delta_c + width, -mvt, mvt)
    # the columns of M: differences on the kept axes, J(x) alone on the regulated ones
    m_lo = jnp.stack([j_lo[..., j] - jp_hi[..., keep.index(j)] if j in keep else j_lo[..., j]
                      for j in range(lo.shape[-1])], -1)
    m_hi = jnp.stack([j_hi[..., j] - jp_lo[..., keep.index(j)] if j in keep else j_hi[..., j]
                      for j in range(lo.shape[-1])], -1)
    # sum_k [M_kj] [delta_k] in centre-radius form: m_c d_c +- (|m_c| d_r + m_r |d_c| + m_r d_r)
    m_c, m_r = 0.5 * (m_lo + m_hi), 0.5 * (m_hi - m_lo)
    d_c, d_r = 0.5 * (delta_lo + delta_hi), 0.5 * jnp.maximum(delta_hi - delta_lo, 0.0)
    term_c = jnp.einsum("nkj,nk->nj", m_c, d_c)
    term_r = jnp.einsum("nkj,nk->nj", jnp.abs(m_c), d_r) + jnp.einsum("nkj,nk->nj", m_r, jnp.abs(d_c) + d_r)
    grad_lo = 2.0 * (term_c - term_r) + 2.0 * eps * jnp.where(kept, 0.0, lo)
    grad_hi = 2.0 * (term_c + term_r) + 2.0 * eps * jnp.where(kept, 0.0, hi)
    grad_lo, grad_hi = _widen(grad_lo, grad_hi, _slack(layers, lo.dtype))
    if signed:
        return grad_lo, grad_hi
    per_coordinate = _abs_max(grad_lo, grad_hi)
    return per_coordinate if per_axis else jnp.linalg.norm(per_coordinate, axis=-1)


def abs_mlp_grad_interval(layers: Layers, activation: str, lo, hi):
    """Interval (lo, hi) (n, d) of the gradient of |f(x)| (scalar MLP f) over each box: sign(f) grad f where
    f keeps one sign on the box, else the Clarke hull [-M, M], M = max |grad f| per axis."""
    f_lo, f_hi = mlp_output_interval(layers, activation, lo, hi)
    j_lo, j_hi = mlp_jacobian_interval(layers, activation, lo, hi)
    g_lo, g_hi = j_lo[:, 0, :], j_hi[:, 0, :]
    bound = _abs_max(g_lo, g_hi)
    positive, negative = f_lo[:, :1] > 0, f_hi[:, :1] < 0
    return (jnp.where(positive, g_lo, jnp.where(negative, -g_hi, -bound)),
            jnp.where(positive, g_hi, jnp.where(negative, -g_lo, bound)))
