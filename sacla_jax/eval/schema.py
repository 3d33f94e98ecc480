"""The layout of an evaluation's two files, shared by `evaluate` and `merge`.

roa.json holds the evaluation's settings, per run every scalar of every point set
(roa_*, sublevel_*, level_*, with the set's suffix, e.g. roa_true_goalbox; stab_* of the
stability evaluation, with the point subset's name), and per method
their mean and std over seeds (summarize). roa_points.npz holds three kinds of arrays, told
apart by name (npz_kind): points{_SET}, the test points of a point set, shared by every
run; surface_*, the value-surface episode, one row per method (its first run, whose index is
in surface_run); every other array has one row per run, in runs.json order.
"""

from __future__ import annotations

import numpy as np

POINTS_PREFIX = "points"
SURFACE_PREFIX = "surface_"
SCALAR_PREFIXES = ("roa_", "sublevel_", "level_", "stab_")
STD_NOTE = "sample std over seeds (ddof=1); 0 when a method has one seed"
# how the WM draws are keyed; `merge` refuses parts evaluated another way (the draws of
# older roa.json files depended on a run's index in its program)
WM_DRAWS = "key folded with the run's seed (roa.run_eval_keys)"


def npz_kind(name: str) -> str:
    """"points" (shared by every run), "surface" (a row per method) or "run" (a row per run)."""
    if name.startswith(POINTS_PREFIX):
        return "points"
    return "surface" if name.startswith(SURFACE_PREFIX) else "run"


def scalar_keys(result: dict) -> list[str]:
    """The per-run scalar entries of an evaluator's output (roa_*, sublevel_*, level_*)."""
    return [k for k in result if k.startswith(SCALAR_PREFIXES)]


def summarize(rows: list[dict], keys: list[str]) -> dict:
    """{method: {seeds, beta, key: {mean, std}}} in the order methods first appear."""
    out = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        entry = {"seeds": [r["seed"] for r in mine], "beta": mine[0].get("beta")}
        for key in keys:
            vals = np.array([np.nan if r.get(key) is None else r[key] for r in mine], float)
            vals = vals[np.isfinite(vals)]
            if vals.size == 0:
                entry[key] = {"mean": None, "std": None}
                continue
            std = float(vals.std(ddof=1)) if vals.size > 1 else 0.0
            entry[key] = {"mean": float(vals.mean()), "std": std}
        out[method] = entry
    return out


def summary_keys(rows: list[dict]) -> list[str]:
    """The per-method keys of roa.json "methods": every per-run scalar of every point set
    in the rows' order, the sublevel values c (level_*) last. evaluate and merge both
    summarize with it, so a merged roa.json equals one evaluation."""
    names = list(dict.fromkeys(k for r in rows for k in r if k.startswith(SCALAR_PREFIXES)))
    return [k for k in names if not k.startswith("level_")] + [k for k in names if k.startswith("level_")]
