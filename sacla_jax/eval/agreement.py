"""How well the paper's one-step metric tracks stability: the one-step sign as a classifier
of basin membership, rank correlation across runs with a bootstrap interval, and the
standard error of a difference of method means. Pure numpy over per-point or per-run
arrays (roa_points.npz, roa.json)."""

from __future__ import annotations

import math

import numpy as np


def confusion(predicted, actual) -> dict:
    """The one-step sign (predicted: LV < 0) against the truth (actual: in the basin), both
    bool arrays of the same shape: counts, precision, recall, specificity and balanced
    accuracy (the mean of recall and specificity; 0.5 is a coin toss). NaN where undefined."""
    predicted, actual = np.asarray(predicted, bool), np.asarray(actual, bool)
    tp = int(np.sum(predicted & actual))
    fp = int(np.sum(predicted & ~actual))
    fn = int(np.sum(~predicted & actual))
    tn = int(np.sum(~predicted & ~actual))
    ratio = lambda a, b: a / (a + b) if a + b else float("nan")
    recall, specificity = ratio(tp, fn), ratio(tn, fp)
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn, "precision": ratio(tp, fp), "recall": recall,
            "specificity": specificity, "balanced_accuracy": 0.5 * (recall + specificity)}


def kendall_tau(a, b) -> float:
    """Kendall's tau-b of two equally long sequences (ties counted as in scipy's tau-b)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape or a.size < 2:
        raise ValueError(f"kendall_tau: need two sequences of the same length >= 2, got {a.shape}, {b.shape}")
    da = np.sign(a[:, None] - a[None, :])
    db = np.sign(b[:, None] - b[None, :])
    upper = np.triu_indices(a.size, 1)
    da, db = da[upper], db[upper]
    concordant_minus_discordant = float(np.sum(da * db))
    pairs_a, pairs_b = float(np.sum(da != 0)), float(np.sum(db != 0))
    if pairs_a == 0 or pairs_b == 0:
        return float("nan")
    return concordant_minus_discordant / math.sqrt(pairs_a * pairs_b)


def bootstrap_tau(a, b, draws: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """(tau, low, high): Kendall's tau and its percentile bootstrap interval over the pairs
    (a_i, b_i) resampled with replacement; resamples whose tau is undefined are dropped."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    rng = np.random.default_rng(seed)
    taus = []
    for _ in range(draws):
        pick = rng.integers(0, a.size, a.size)
        tau = kendall_tau(a[pick], b[pick])
        if math.isfinite(tau):
            taus.append(tau)
    low, high = np.percentile(taus, [50 * (1 - level), 50 * (1 + level)]) if taus else (float("nan"),) * 2
    return kendall_tau(a, b), float(low), float(high)


def difference_of_means(a, b) -> tuple[float, float]:
    """(mean(a) - mean(b), its standard error from the two samples' stds, ddof=1)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 2 or b.size < 2:
        return float(a.mean() - b.mean()), float("nan")
    return float(a.mean() - b.mean()), float(math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size))


def seeds_to_resolve(difference: float, std: float, z: float = 2.0) -> int | None:
    """The seeds per method at which a difference of two means of runs with spread `std` is
    `z` standard errors: n = 2 (z std / difference)^2; None for no difference."""
    if not difference or not math.isfinite(difference) or not math.isfinite(std):
        return None
    return max(2, math.ceil(2 * (z * std / difference) ** 2))
