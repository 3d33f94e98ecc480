"""How the Lie derivatives' signs split, per run: exact ties, and the negative share of the rest.

    python -m experiments.lie_signs RUN [RUN ...] [--estimator true]

Reads each evaluated run directory's roa_points.npz (written by `sacla-jax evaluate`). A tie
is an LV of exactly 0: V(x') and V(x) came out as the same float. The ROA % counts a tie as
not decreasing, so where V is flat (Fetch's goal box) the ROA % is mostly
(1 - ties) x (negative share of the rest), and a negative share near 50 % says the
remaining signs are a coin toss. Prints, per box, the min / median / max over each grid's
runs, and with --per-run every run.
"""

from __future__ import annotations

import argparse
import sys
import zipfile
from pathlib import Path

import numpy as np

from sacla_jax.core.config import ConfigError
from sacla_jax.rundir.files import read_json

ESTIMATORS = ("true", "wm_mean", "wm_sample")


def sign_split(lie: np.ndarray) -> dict:
    """Per row of `lie` (runs x points): % of the finite points tied at 0, and % negative of the rest."""
    finite = np.isfinite(lie)
    n_finite = finite.sum(axis=-1)
    ties = (lie == 0).sum(axis=-1)
    negative = (lie < 0).sum(axis=-1)
    rest = n_finite - ties
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "ties": np.where(n_finite > 0, 100.0 * ties / n_finite, np.nan),
            "negative_of_rest": np.where(rest > 0, 100.0 * negative / rest, np.nan),
        }


def load_lies(path: Path, estimator: str) -> dict:
    """The estimator's LV arrays from the roa_points.npz at `path`, by point set: main, and
    goalbox where present; a ValueError naming the file when it is missing, cut short or
    lacks the estimator."""
    if not path.is_file():
        raise ValueError(f"{path}: missing (run `sacla-jax evaluate {path.parent}` first)")
    key = f"lie_{estimator}"
    try:
        with np.load(path) as points:
            if key not in points:
                raise ValueError(f"{path}: no {key!r} (evaluated without the {estimator} estimator?)")
            return {box: np.asarray(points[name]) for box, name in (("main", key), ("goalbox", f"{key}_goalbox"))
                    if name in points}
    except (OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: unreadable ({err})") from None


def _range(values: np.ndarray) -> str:
    values = values[np.isfinite(values)]
    if values.size == 0:
        return "-"
    return f"{values.min():.1f} / {np.median(values):.1f} / {values.max():.1f}"


def report(run: Path, estimator: str, per_run: bool) -> list[str]:
    lies = load_lies(run / "roa_points.npz", estimator)
    runs = read_json(run / "runs.json", ConfigError, "RUN: ")
    lines = [f"{run}: {len(runs)} runs, {estimator} LV; % min / median / max over runs"]
    for box, lie in lies.items():
        split = sign_split(lie)
        lines.append(f"  {box:8s} ties {_range(split['ties'])}   negative of the rest "
                     f"{_range(split['negative_of_rest'])}")
        if per_run:
            for i, meta in enumerate(runs):
                lines.append(f"    run {i:2d} {meta['method']:10s} seed {meta['seed']}: ties "
                             f"{split['ties'][i]:5.1f}, negative of the rest {split['negative_of_rest'][i]:5.1f}")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="evaluated run directories")
    parser.add_argument("--estimator", choices=ESTIMATORS, default="true")
    parser.add_argument("--per-run", action="store_true", help="also print every run")
    args = parser.parse_args(argv)
    try:
        for run in args.runs:
            print("\n".join(report(run, args.estimator, args.per_run)))
    except ValueError as err:  # ConfigError included
        parser.error(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
