"""The last in-training evaluation against `sacla-jax evaluate`'s of the same parameters, per run.

    python -m experiments.eval_drift RUN

Both evaluate the checkpoint of the final step, so where they differ it is the evaluating
program that differs: its device and matmul precision (a grid trained on a GPU in TF32 and
evaluated here in float32) and, for the WM-sample estimator, its draws. The WM-mean
estimator draws nothing, so its difference is the program's rounding alone. Prints, per
estimator and box, the mean, median |d| and max |d| over runs of d = in-training - roa.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sacla_jax.core.config import ConfigError
from sacla_jax.rundir.files import read_json, read_metrics


def drift(metrics: list[dict], roa: dict) -> dict:
    """{roa key: per-run differences (in-training - roa.json)} for every ROA key both hold at roa's step."""
    step = roa["step"]
    in_training = {row["run"]: row for row in metrics if row.get("step") == step and "run" in row
                   and any(key.startswith("roa_") for key in row)}
    if not in_training:
        raise ValueError(f"metrics.jsonl has no evaluation at step {step:,}, the step roa.json evaluated")
    runs = roa["runs"]
    if not runs:
        raise ValueError("roa.json holds no runs")
    keys = sorted(key for key in runs[0] if key.startswith("roa_")
                  and all(key in in_training.get(row["run"], {}) for row in runs))
    return {key: np.array([in_training[row["run"]][key] - row[key] for row in runs]) for key in keys}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="an evaluated run directory")
    args = parser.parse_args(argv)
    try:
        roa = read_json(args.run / "roa.json", ConfigError, "RUN: ")
        diffs = drift(read_metrics(args.run / "metrics.jsonl", ConfigError, "RUN: "), roa)
    except ValueError as err:  # ConfigError included
        parser.error(str(err))
    print(f"{args.run}: step {roa['step']:,}, {len(roa['runs'])} runs; d = in-training - roa.json, in ROA points")
    for key, d in diffs.items():
        print(f"  {key:24s} mean {d.mean():6.2f}   median |d| {np.median(abs(d)):5.2f}   max |d| {abs(d).max():5.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
