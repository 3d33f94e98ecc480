"""One run's stability numbers from its per-point arrays (numpy): the true basin B, the
trajectory-decrease set D, the one-step shares of the paper's metric, the grid-sampled
sublevel share and the certified share, each on the env's point subsets, and the one-step
sign as a classifier of basin membership. `sacla-jax evaluate --stability` writes them into
roa.json (keys stab_*, per run) beside the one-step ROA %.

Definitions (docs/stability.md): B = converged in the true simulator by T steps; D = B and
V_set decreasing at every step until the tolerance box; P_wm, P_true = the paper's share of
points whose one-step LV (WM samples, true step) is negative; S_grid = the share of points
with V_set < c_grid, c_grid the lowest V_set among points whose one-step true LV is not
negative (the grid-sampled sublevel estimate); S_cert = the share with V_set < c_cert, the
certified level (eval/certificate.py); S_W / B = the share of the basin inside the grid
sublevel set of the oracle W (a Lyapunov function of the policy by construction, from the
rollouts' path cost): how much any V could certify, so B - S_cert splits into the
policy's fault and the learned V's.
"""

from __future__ import annotations

import numpy as np

from sacla_jax.eval.agreement import confusion

PREFIX = "stab_"


def _share(mask, within) -> float:
    n = int(np.sum(within))
    return float(100.0 * np.sum(mask & within) / n) if n else float("nan")


def grid_sublevel_level(v, lie) -> float:
    """c_grid: the lowest V among points whose LV is not negative (NaN counts as not), +inf
    when all decrease."""
    v, lie = np.asarray(v, float), np.asarray(lie, float)
    bad = ~(lie < 0)
    return float(v[bad].min()) if bad.any() else float("inf")


def oracle_sublevel_mask(basin: dict) -> np.ndarray:
    """S_W's points: the oracle W (a function of the path cost, falling along every path)
    below its grid level, the lowest cost among the points that do not converge."""
    cost = np.asarray(basin["cost"], float)
    converged = np.asarray(basin["converged"], bool)
    level = cost[~converged].min() if (~converged).any() else np.inf
    return converged & (cost < level)


def run_stability(basin: dict, v, lies: dict, subsets: dict, cert_level: float | None = None,
                  cert_v=None) -> dict:
    """Scalars of ONE run: {stab_<name>_<subset>: value}, shares in %.

    basin: per-point arrays of eval/basin.py (converged, decrease, limit_contact, task,
    converged_2t, finite); v: V_set at the points (n,); lies: {estimator: one-step LV (n,)}
    (wm_sample, wm_mean, true: whichever the evaluation has); subsets: {name: bool (n,)};
    cert_level: c_cert, or None where no certificate was computed; cert_v: V_set at the
    points as the certificate computes it (float64), so that S_cert counts the same points
    as its audit (default v).
    """
    v = np.asarray(v, float)
    b = np.asarray(basin["converged"], bool)
    d = b & np.asarray(basin["decrease"], bool)
    out = {}
    c_grid = grid_sublevel_level(v, lies["true"]) if "true" in lies else None
    oracle = oracle_sublevel_mask(basin) if "cost" in basin else None
    for name, mask in subsets.items():
        mask = np.asarray(mask, bool)
        row = {"n": int(mask.sum()), "basin": _share(b, mask), "decrease": _share(d, mask),
               "task_basin": _share(np.asarray(basin["task"], bool), mask),
               "limit_of_basin": _share(np.asarray(basin["limit_contact"], bool), b & mask),
               "changed_2t": _share(b != np.asarray(basin["converged_2t"], bool), mask)}
        for estimator, lie in lies.items():
            negative = np.asarray(lie, float) < 0
            row[f"p_{estimator}"] = _share(negative, mask)
            c = confusion(negative[mask], b[mask])
            row[f"sign_{estimator}_balanced_accuracy"] = 100.0 * c["balanced_accuracy"]
            row[f"sign_{estimator}_precision"] = 100.0 * c["precision"]
            row[f"sign_{estimator}_recall"] = 100.0 * c["recall"]
        if c_grid is not None:
            row["grid_sublevel"] = _share(v < c_grid, mask)
        if "cost" in basin:
            row["oracle_of_basin"] = _share(oracle & b, b & mask) if np.any(b & mask) else float("nan")
        if cert_level is not None:
            certified = (v if cert_v is None else np.asarray(cert_v, float)) < cert_level
            row["cert"] = _share(certified, mask)
            row["cert_of_basin"] = _share(certified & b, b & mask) if np.any(b & mask) else float("nan")
        out.update({f"{PREFIX}{key}_{name}": value for key, value in row.items()})
    return out
