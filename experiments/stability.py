"""The stability report: the paper's metric against the true basin and the certified set.

    python -m experiments.stability RUN_DIR [RUN_DIR ...] --out REPORT.md [--figures DIR]
        [--command "the command that trained and evaluated"] [--hardware "..."]

Each RUN_DIR holds a roa.json and roa_points.npz written by `sacla-jax evaluate --stability`.
Methods are labelled with the run's NLF form ("sacla:0.5 [abs]"), so programs that differ
only in the form sit side by side. Numbers are means +- std over seeds (docs/stability.md
defines each).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

from sacla_jax.eval.agreement import bootstrap_tau, difference_of_means, seeds_to_resolve

SUBSETS = ("feasible", "all", "train_band")
SUBSET_NOTE = {"feasible": "|theta| <= pi/2, the hinge's range", "all": "the paper's whole 71 x 71 grid",
               "train_band": "|theta| <= 0.2, where training episodes live"}
COLUMNS = (("P_wm", "p_wm_sample"), ("P_true", "p_true"), ("task", "task_basin"), ("D", "decrease"), ("B", "basin"),
           ("S_grid", "grid_sublevel"), ("S_cert", "cert"), ("S_cert/B", "cert_of_basin"),
           ("S_W/B", "oracle_of_basin"))


def load(run_dir: Path) -> tuple[list[dict], dict, dict]:
    """(rows with a "label", per-point arrays, roa.json) of one evaluated run directory."""
    roa = json.loads((run_dir / "roa.json").read_text())
    config_path = run_dir / "config.json"  # an evaluation written elsewhere (--out) names its run
    config = json.loads((config_path if config_path.exists() else Path(roa["run_dir"]) / "config.json").read_text())
    if not any(k.startswith("stab_") for k in roa["runs"][0]):
        raise SystemExit(f"{run_dir}: roa.json has no stability numbers (run `sacla-jax evaluate --stability`)")
    form = config.get("nlf_form", "abs")
    certs = {(c["method"], c["seed"]): c for c in roa.get("certificates", [])}
    rows = []
    for row in roa["runs"]:
        cert = certs.get((row["method"], row["seed"]))
        rows.append({**row, "label": f"{row['method']} [{form}]", "certificate": cert})
    with np.load(run_dir / "roa_points.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    return rows, arrays, roa


def _stats(values) -> tuple[float, float]:
    v = np.array([np.nan if x is None else x for x in values], float)
    v = v[np.isfinite(v)]
    if not v.size:
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def _cell(values) -> str:
    mean, std = _stats(values)
    return "n/a" if math.isnan(mean) else f"{mean:.1f} +- {std:.1f}"


def by_label(rows: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for row in rows:
        out.setdefault(row["label"], []).append(row)
    return out


def shares_table(rows: list[dict], subset: str) -> list[str]:
    head = "| method | seeds | " + " | ".join(name for name, _ in COLUMNS) + " |"
    lines = [head, "| --- | ---: |" + " ---: |" * len(COLUMNS)]
    for label, mine in by_label(rows).items():
        cells = [_cell([r.get(f"stab_{key}_{subset}") for r in mine]) for _, key in COLUMNS]
        lines.append(f"| {label} | {len(mine)} | " + " | ".join(cells) + " |")
    return lines


def classifier_table(rows: list[dict], subset: str = "feasible") -> list[str]:
    lines = ["| method | estimator | balanced accuracy | precision | recall |", "| --- | --- | ---: | ---: | ---: |"]
    for label, mine in by_label(rows).items():
        for est in ("wm_sample", "true"):
            key = f"stab_sign_{est}_%s_{subset}"
            if key % "balanced_accuracy" not in mine[0]:
                continue
            lines.append(f"| {label} | {est} | " + " | ".join(
                _cell([r.get(key % m) for r in mine]) for m in ("balanced_accuracy", "precision", "recall")) + " |")
    return lines


def tau_lines(rows: list[dict], subset: str = "feasible") -> list[str]:
    p = np.array([r.get(f"stab_p_wm_sample_{subset}") for r in rows], float)
    out = []
    for name, key in (("B", "basin"), ("S_cert", "cert")):
        y = np.array([np.nan if r.get(f"stab_{key}_{subset}") is None else r[f"stab_{key}_{subset}"] for r in rows],
                     float)
        ok = np.isfinite(p) & np.isfinite(y)
        if ok.sum() < 3 or np.ptp(y[ok]) == 0:
            out.append(f"- Kendall tau(P_wm, {name}) over {int(ok.sum())} runs: undefined ({name} is constant)")
            continue
        tau, lo, hi = bootstrap_tau(p[ok], y[ok])
        out.append(f"- Kendall tau(P_wm, {name}) over {int(ok.sum())} runs: {tau:+.2f} "
                   f"(bootstrap 95 % interval {lo:+.2f} .. {hi:+.2f})")
    return out


def difference_lines(rows: list[dict], subset: str = "feasible") -> list[str]:
    out = []
    groups = by_label(rows)
    for label in groups:
        if not label.startswith("sacla:0.5 "):
            continue
        base = "sac " + label.removeprefix("sacla:0.5 ")
        if base not in groups:
            continue
        a = [r[f"stab_basin_{subset}"] for r in groups[label]]
        b = [r[f"stab_basin_{subset}"] for r in groups[base]]
        diff, se = difference_of_means(a, b)
        spread = float(np.sqrt((np.var(a, ddof=1) + np.var(b, ddof=1)) / 2)) if min(len(a), len(b)) > 1 else math.nan
        need = seeds_to_resolve(diff, spread)
        out.append(f"- {label} minus {base} on B ({subset}): {diff:+.1f} +- {se:.1f} points (standard error); "
                   f"seed spread {spread:.1f}; resolving a difference this size at 2 SE takes about "
                   f"{need if need else 'n/a'} seeds per method")
    return out


GOAL_OF_BASIN = 50.0  # % of B the cert method's certified set should cover (feasible points, mean over seeds)


def _base_and_options(label: str) -> tuple[str, str]:
    """'cert:0.5:no-cex [quadratic]' -> ('cert:0.5 [quadratic]', 'no-cex'); ('', '') if not cert."""
    method, _, form = label.partition(" ")
    name, _, rest = method.partition(":")
    if name != "cert":
        return "", ""
    beta, _, options = rest.partition(":")
    return f"cert:{beta} {form}", options


def ablation_lines(rows: list[dict], subset: str = "feasible") -> list[str]:
    """The cert method against each of its variants (same seeds): B, S_cert, S_cert/B, and
    the variant's B minus the full method's with its standard error; then the goal."""
    groups = by_label(rows)
    bases = [lb for lb in groups if _base_and_options(lb)[0] == lb]  # the full cert methods
    variants = [(lb, *_base_and_options(lb)) for lb in groups]
    variants = [(lb, base, opt) for lb, base, opt in variants if opt and base in bases]
    if not bases:
        return []
    keys = (("P_true", "p_true"), ("task", "task_basin"), ("B", "basin"), ("S_cert", "cert"),
            ("S_cert/B", "cert_of_basin"))
    lines = []
    if variants:
        lines += [f"Each cert variant against the full method on the {subset.replace('_', ' ')} points "
                  "(mean +- std over seeds; the difference of B with its standard error):", "",
                  "| method | options | seeds | " + " | ".join(k for k, _ in keys) + " | B minus full |",
                  "| --- | --- | ---: |" + " ---: |" * (len(keys) + 1)]
        for base in bases:
            for label in [base] + [lb for lb, b, _ in variants if b == base]:
                mine = groups[label]
                cells = [_cell([r.get(f"stab_{key}_{subset}") for r in mine]) for _, key in keys]
                if label == base:
                    diff = "-"
                else:
                    diff, se = difference_of_means([r[f"stab_basin_{subset}"] for r in mine],
                                                   [r[f"stab_basin_{subset}"] for r in groups[base]])
                    diff = f"{diff:+.1f} +- {se:.1f}"
                lines.append(f"| {label} | {_base_and_options(label)[1] or 'all on'} | {len(mine)} | "
                             + " | ".join(cells) + f" | {diff} |")
        lines.append("")
    for label in [lb for lb in groups if _base_and_options(lb)[0]]:
        mine = groups[label]
        share, _ = _stats([r.get(f"stab_cert_of_basin_{subset}") for r in mine])
        verdict = "n/a (no basin)" if math.isnan(share) else (
            f"{share:.1f} %: {'met' if share >= GOAL_OF_BASIN else 'not met'}")
        where = subset.replace("_", " ")
        lines.append(f"- Goal S_cert/B >= {GOAL_OF_BASIN:.0f} % ({where} points; seeds with B > 0), {label}: {verdict}")
    return lines


def certificate_lines(rows: list[dict]) -> list[str]:
    certified = [r for r in rows if r.get("certificate")]
    if not certified:
        return ["No certificates were computed (evaluate ran with --no-certificate)."]
    violations = sum(r["certificate"]["audit"]["violations"] for r in certified)
    lines = [f"Soundness audit: {violations} violation(s) over {len(certified)} certificates "
             f"({sum(r['certificate']['audit']['certified'] for r in certified)} certified test points, "
             "each rolled out: converged, below its level, inside D)." if not violations else
             f"**SOUNDNESS AUDIT FAILED: {violations} violation(s)**; the certified numbers are not to be trusted.",
             "", "| method | seed | c_cert | c_hole | beyond hole | S_cert (feasible) | cells | time s |",
             "| --- | ---: | ---: | ---: | --- | ---: | ---: | ---: |"]
    for r in certified:
        c = r["certificate"]
        lines.append(f"| {r['label']} | {r['seed']} | {c['c_cert']:.4g} | {c['hole_level']:.3g} | "
                     f"{'yes' if c['beyond_hole'] else 'no'} | {r.get('stab_cert_feasible', math.nan):.1f} | "
                     f"{c['counts']['evaluated']:,} | {c['timings']['total']:.0f} |")
    zero = [r["certificate"]["zero_reason"] for r in certified if r["certificate"]["zero_reason"]]
    kinds: dict[str, list[str]] = {}
    for reason in zero:  # one line per kind of reason (the text up to its first number)
        kinds.setdefault(re.split(r"[-\d]", reason, maxsplit=1)[0], []).append(reason)
    for same in kinds.values():
        lines += ["", f"Why the level is zero ({len(same)} run(s)), for example: {same[0]}"]
    lines += ["", *_limiting_lines(certified)]
    assumptions = certified[0]["certificate"]["assumptions"]
    lines += ["", "Sound given: " + "; ".join(assumptions) + "."]
    return lines


def _limiting_lines(certified: list[dict]) -> list[str]:
    """What decided the levels: cells passed, the budget, and the deciding cell's decrease
    against its Lipschitz term (dv_gap), the quantity a certifiable V must beat."""
    passed = [r["certificate"]["counts"]["passed"] for r in certified]
    spent = sum(bool(r["certificate"]["counts"]["budget_exhausted"]) for r in certified)
    limiting = [r["certificate"]["failures"]["limiting"] for r in certified if r["certificate"]["failures"]["limiting"]]
    out = [f"Cells that passed the decrease condition: {min(passed):,} to {max(passed):,} a run; the cell "
           f"budget was spent in {spent} of {len(certified)} runs."]
    if limiting:
        dv = np.array([c["dv"] for c in limiting])
        gap = np.array([c["dv_gap"] for c in limiting])
        out.append(f"The deciding cell: dV at its centre {np.median(dv):+.3g} (median; {dv.min():+.3g} .. "
                   f"{dv.max():+.3g}) against a Lipschitz term of {np.median(gap):.3g} (median; {gap.min():.3g} "
                   f".. {gap.max():.3g}): a cell passes only where -dV exceeds it.")
    return out


def figure(label: str, rows: list[dict], arrays: dict, path: Path) -> None:
    """Per seed: basin mask, certified contour, the paper's one-step signs (WM samples), and
    the joint-limit and training-band lines, on the (theta, theta_dot) slice."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = arrays["points"]
    theta, theta_dot = points[:, 1], points[:, 3]
    n = int(round(math.sqrt(len(points))))
    grid = lambda a: np.asarray(a).reshape(n, n)  # noqa: E731
    fig, axes = plt.subplots(1, len(rows), figsize=(3.2 * len(rows), 3.4), squeeze=False, sharey=True)
    for ax, row in zip(axes[0], rows, strict=True):
        i = row["index"]
        extent = (theta.min(), theta.max(), theta_dot.min(), theta_dot.max())
        basin = grid(arrays["basin_converged"][i]).T if _theta_major(points) else grid(arrays["basin_converged"][i])
        ax.imshow(basin, origin="lower", extent=extent, cmap="Greens", vmin=0, vmax=1.6, aspect="auto",
                  interpolation="nearest")
        negative = arrays["lie_wm_sample"][i] < 0
        ax.scatter(theta[negative], theta_dot[negative], s=0.4, c="k", linewidths=0)
        cert = row.get("certificate")
        if cert and cert["c_cert"] > 0:
            inside = (arrays["v"][i] < cert["c_cert"]).astype(float)
            ax.contour(grid(theta), grid(theta_dot), grid(inside), levels=[0.5], colors="tab:red", linewidths=1.2)
        for x in (math.pi / 2, 0.2):
            ax.axvline(x, color="tab:blue" if x > 1 else "tab:orange", lw=0.8, ls="--")
            ax.axvline(-x, color="tab:blue" if x > 1 else "tab:orange", lw=0.8, ls="--")
        ax.set_title(f"seed {row['seed']}: B {row['stab_basin_feasible']:.0f}%, "
                     f"S_cert {row.get('stab_cert_feasible') or 0:.0f}%", fontsize=8)
        ax.set_xlabel("theta (rad)")
    axes[0][0].set_ylabel("theta_dot (rad/s)")
    fig.suptitle(f"{label}: basin (green), certified set (red), WM one-step LV < 0 (dots);\n"
                 f"|theta| = pi/2 (blue), 0.2 (orange)", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _theta_major(points) -> bool:
    """Whether the grid's points run over theta_dot fastest (theta constant along a row)."""
    return bool(points[0, 1] == points[1, 1])


def report(run_dirs: list[Path], command: str, hardware: str, figures: Path | None,
           methods: tuple[str, ...] = ()) -> str:
    """The report over run_dirs; `methods` (labels as in runs.json) keeps only those runs."""
    rows, per_dir = [], []
    for d in run_dirs:
        mine, arrays, roa = load(d)
        for i, r in enumerate(mine):  # the row of the run in this directory's point arrays
            r["index"], r["dir"] = i, len(per_dir)
        rows += [r for r in mine if not methods or r["method"] in methods]
        per_dir.append((d, arrays, roa))
    env, step = per_dir[0][2]["env"], per_dir[0][2]["step"]
    lines = [f"# Stability of the trained policies: {env}, step {step}", "",
             "What the paper's one-step ROA % (P_wm) says against the true basin B (closed-loop rollouts "
             "in the MJX simulator), the trajectory-decrease set D, the grid-sampled sublevel share S_grid, "
             "the certified sublevel share S_cert, and what any V could certify of B (the oracle, S_W/B); "
             "task is the share of starts that never pass |theta| = 0.2 (the task done, not settled); "
             "docs/stability.md defines each. Shares in % of the test points, mean +- std over seeds.", "",
             f"Command: `{command}`", "", f"Hardware: {hardware}", ""]
    for subset in SUBSETS:
        which = "all" if subset == "all" else "the " + subset.replace("_", " ")
        lines += [f"## Shares on {which} points ({SUBSET_NOTE[subset]})", "",
                  *shares_table(rows, subset), ""]
    lines += ["## The one-step sign as a classifier of basin membership (feasible points)", "",
              *classifier_table(rows), "", "## Does the paper's metric track stability?", "", *tau_lines(rows),
              *difference_lines(rows), ""]
    ablation = ablation_lines(rows)
    if ablation:
        lines += ["## The cert method: ablation and goal", "", *ablation, ""]
    lines += ["## The certificates", "", *certificate_lines(rows), ""]
    if figures is not None:
        lines += ["## Figures", ""]
        for label, mine in by_label(rows).items():
            name = "stability_" + label.replace(":", "_").replace(" ", "_").replace("[", "").replace("]", "") + ".png"
            figure(label, mine, per_dir[mine[0]["dir"]][1], figures / name)
            lines.append(f"![{label}]({figures.name}/{name})")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.stability", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dirs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True, help="the report (markdown)")
    p.add_argument("--figures", type=Path, default=None, help="folder for the per-method figures (beside --out)")
    p.add_argument("--command", default="(not given)")
    p.add_argument("--hardware", default="(not given)")
    p.add_argument("--methods", default="", help="comma-separated method labels to keep (default: all runs)")
    args = p.parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    text = report(args.run_dirs, args.command, args.hardware, args.figures, methods)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
