"""Compare two grids that differ in one setting (say matmul precision), method by method.

    python -m experiments.compare RUN_A RUN_B --labels highest,tf32 [--out FILE.md]

Reads both run directories' metrics.jsonl and uses the in-training evaluations only, so
grids of different lengths are compared on the steps both reached. Per method it gives the
mean +- std over seeds of each ROA estimator (and of the goal box, where Fetch has it),
averaged over those evaluations and at the last common one, and the mean episode return
over the last 10k common steps. An estimator neither grid evaluated is left out. Where both
grids were evaluated (`sacla-jax evaluate`), it adds their roa.json side by side: every
estimator, the sublevel share, rounding-level LVs and V's spread, on each box. The spread
between seeds of one grid is the yardstick: a difference between the grids well inside it
is not a measured effect of the setting.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sacla_jax.core.config import ConfigError
from sacla_jax.plots import read_metrics
from sacla_jax.rundir.files import read_json

ESTIMATORS = ("roa_wm_sample", "roa_wm_mean", "roa_true")
# Fetch's evaluations also carry the +-0.15 m goal box, as roa_<estimator>_goalbox
KEYS = ESTIMATORS + tuple(f"{key}_goalbox" for key in ESTIMATORS)


# From each run's final evaluation (roa.json's "runs"): the ROA % by estimator, the sublevel
# share, the % of points whose true LV is rounding-level, and V's spread over the points
FINAL_KEYS = ("roa_wm_sample", "roa_wm_mean", "roa_true", "sublevel_true", "tiny_lv_true", "v_spread")


def _label(key: str) -> str:
    return key[4:].replace("_goalbox", ", goal box")


def _by_method(rows: list[dict], key: str, steps: set[int]) -> dict[str, dict[int, list[float]]]:
    """{method: {run: [value at each step in `steps`, in step order]}} for rows carrying `key`."""
    out: dict[str, dict[int, list[tuple[int, float]]]] = {}
    for row in rows:
        if row.get(key) is not None and row["step"] in steps:
            out.setdefault(row["method"], {}).setdefault(row["run"], []).append((row["step"], row[key]))
    return {m: {r: [v for _, v in sorted(vals)] for r, vals in runs.items()} for m, runs in out.items()}


def _eval_steps(rows: list[dict]) -> set[int]:
    return {row["step"] for row in rows if row.get("roa_wm_sample") is not None}


def compare(rows_a: list[dict], rows_b: list[dict], return_window: int = 10_000) -> dict:
    """Per-method summaries of both grids on their common evaluation steps."""
    steps = _eval_steps(rows_a) & _eval_steps(rows_b)
    if not steps:
        raise ValueError("the two grids share no evaluation step: nothing to compare")
    last = max(steps)
    log_steps = {r["step"] for r in rows_a} & {r["step"] for r in rows_b}
    window = {s for s in log_steps if last - return_window < s <= last}
    result: dict = {"common_steps": sorted(steps), "last_step": last, "methods": {}}
    for label, rows in (("a", rows_a), ("b", rows_b)):
        for key in KEYS:
            for method, runs in _by_method(rows, key, steps).items():
                per_run = np.array(list(runs.values()))  # runs x steps
                cell = result["methods"].setdefault(method, {}).setdefault(label, {})
                cell[key] = {"all_evals": _stats(per_run.mean(axis=1)), "last": _stats(per_run[:, -1])}
        for method, runs in _by_method(rows, "episode_return", window).items():
            per_run = np.array([np.mean(v) for v in runs.values()])
            result["methods"].setdefault(method, {}).setdefault(label, {})["return"] = _stats(per_run)
    return result


def compare_final(roa_a: dict, roa_b: dict) -> dict:
    """Per method, mean +- std over seeds of each FINAL_KEYS value (and its goal-box twin)
    of the two grids' roa.json files, read per run so that any of a run's keys can be had."""
    result: dict = {"steps": [roa_a["step"], roa_b["step"]], "methods": {}}
    for label, roa in (("a", roa_a), ("b", roa_b)):
        by_method: dict[str, list[dict]] = {}
        for run in roa["runs"]:
            by_method.setdefault(run["method"], []).append(run)
        for method, runs in by_method.items():
            cell = result["methods"].setdefault(method, {}).setdefault(label, {})
            for key in FINAL_KEYS + tuple(f"{k}_goalbox" for k in FINAL_KEYS):
                values = [run[key] for run in runs if run.get(key) is not None]
                if values:
                    cell[key] = _stats(np.array(values, dtype=float))
    return result


def markdown_final(result: dict, labels: tuple[str, str]) -> str:
    a, b = labels
    step_a, step_b = result["steps"]
    lines = [f"Final evaluation (`roa.json`): {a} at step {step_a:,}, {b} at step {step_b:,}. "
             "Mean +- sample std over seeds.", "",
             f"| method | quantity | {a} | {b} |", "| --- | --- | ---: | ---: |"]
    for method, cells in sorted(result["methods"].items()):
        for box in ("", "_goalbox"):
            for key in FINAL_KEYS:
                ca, cb = cells.get("a", {}).get(key + box), cells.get("b", {}).get(key + box)
                if ca is None and cb is None:
                    continue
                fmt = ".2g" if key == "v_spread" else ".1f"  # (max V - min V) / median V
                name = key.removeprefix("roa_") + (", goal box" if box else "")
                lines.append(f"| {method} | {name} | {_cell(ca, fmt)} | {_cell(cb, fmt)} |")
    return "\n".join(lines) + "\n"


def _stats(values: np.ndarray) -> dict:
    """Mean and sample std (ddof=1, as roa.json and the figures use) over the seeds."""
    std = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    return {"mean": float(np.mean(values)), "std": std, "n": int(len(values))}


def _cell(stats: dict | None, fmt: str = ".1f") -> str:
    return "-" if stats is None else f"{stats['mean']:{fmt}} +- {stats['std']:{fmt}}"


def markdown(result: dict, labels: tuple[str, str]) -> str:
    a, b = labels
    steps = result["common_steps"]
    lines = [
        f"Common evaluation steps: {len(steps)}, from {steps[0]:,} to {steps[-1]:,}. "
        "Mean +- sample std (ddof=1) over seeds.",
        "",
        f"| method | estimator | {a}, all evals | {b}, all evals | {a}, step {result['last_step']:,} "
        f"| {b}, step {result['last_step']:,} |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for method, cells in sorted(result["methods"].items()):
        for key in KEYS:
            ca, cb = cells.get("a", {}).get(key), cells.get("b", {}).get(key)
            if ca is None and cb is None:  # not evaluated in either grid (Fetch trains without true)
                continue
            lines.append(
                f"| {method} | {_label(key)} | {_cell(ca and ca['all_evals'])} | {_cell(cb and cb['all_evals'])} "
                f"| {_cell(ca and ca['last'])} | {_cell(cb and cb['last'])} |"
            )
    lines += ["", f"| method | return, {a} | return, {b} |", "| --- | ---: | ---: |"]
    for method, cells in sorted(result["methods"].items()):
        lines.append(
            f"| {method} | {_cell(cells.get('a', {}).get('return'))} | {_cell(cells.get('b', {}).get('return'))} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_a", type=Path)
    parser.add_argument("run_b", type=Path)
    parser.add_argument("--labels", default="a,b", help="two names for the grids, comma-separated")
    parser.add_argument("--out", type=Path, help="also write the tables (markdown) and a .json beside it")
    args = parser.parse_args(argv)
    labels = tuple(args.labels.split(","))
    if len(labels) != 2:
        parser.error(f"--labels needs two names, got {args.labels!r}")
    for run in (args.run_a, args.run_b):
        if not (run / "metrics.jsonl").is_file():
            parser.error(f"{run}: no metrics.jsonl")
    try:
        result = compare(read_metrics(args.run_a / "metrics.jsonl"), read_metrics(args.run_b / "metrics.jsonl"))
        text = markdown(result, labels)
        if all((run / "roa.json").is_file() for run in (args.run_a, args.run_b)):  # both evaluated
            roas = [read_json(run / "roa.json", ConfigError, "RUN: ") for run in (args.run_a, args.run_b)]
            result["final"] = compare_final(*roas)
            text += "\n" + markdown_final(result["final"], labels)
    except ValueError as err:  # ConfigError included: a file that is not JSON
        parser.error(str(err))
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        args.out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
