"""`make paper ENV=pendulum`: the paper's grid end to end (train, evaluate, plot, report).

  python -m experiments.paper --env pendulum                  # 4 methods x 5 seeds, 200k steps
  python -m experiments.paper --env pendulum --steps 50000    # a shortened grid, stated as such
  python -m experiments.paper --env pendulum --report-only runs/paper-pendulum
  python -m experiments.paper --env pendulum --stability      # and the stability report

Writes experiments/results/<env>.md: our ROA % by all three estimators beside the paper's
numbers, with the hardware, the wall time and the exact command. With --stability (pendulum)
it also trains the structural-V grid (configs/pendulum_structural.json: the paper's methods
and cert:0.5), evaluates both grids with `evaluate --stability` and writes
experiments/results/<env>_stability.md (experiments/stability.py) with its figures, and
experiments/results/<env>_rest_point.md (experiments/rest_point.py: where the structural
grid's certificates fall short, with the LQR reference).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import statistics
import sys
from pathlib import Path

import jax
from PIL import Image

import sacla_jax
from experiments import rest_point as rest_point_report
from experiments import stability as stability_report
from experiments.lie_signs import load_lies, sign_split
from sacla_jax.cli import main as cli
from sacla_jax.core.config import preset
from sacla_jax.eval.roa import REACH_TOL, TINY_LV, TINY_LV_WARN
from sacla_jax.plots import read_metrics
from sacla_jax.rundir.segments import describe, read_segments, untimed, untimed_text
from sacla_jax.train import train

HERE = Path(__file__).parent
PAPER = {  # ROA %, mean +- std (the paper's Figs. 1-2)
    "pendulum": {
        "sacla:0.5": (85.60, 1.00),
        "sacla:1": (76.20, 0.82),
        "polyc:0.5": (70.84, 3.40),
        "sac": (60.92, 3.10),
    },
    "fetch_reach": {
        "sacla:0.5": (88.87, 0.83),
        "sacla:1": (85.55, 0.28),
        "polyc:0.5": (76.75, 1.67),
        "sac": (79.88, 1.10),
    },
}
ESTIMATORS = ("roa_wm_sample", "roa_wm_mean", "roa_true", "sublevel_true")


FIGURES = {
    "pendulum": "fig2 phase plot, fig3 ROA curves, fig4 value surface, fig5 WM against true LV",
    "fetch_reach": "fig1 action arrows, fig3 ROA curves, fig4 value surface, fig5 WM against true LV",
}
STD_NOTE = (
    "+- is the sample std (ddof=1) over our training seeds. The paper describes its +- as the std of "
    "the ROA % over intervals of 10k steps (its second metric) and its Fig. 3 bars as over 15 test "
    "seeds; we read them as over seeds. The two spreads need not measure the same thing."
)


def grid_config(env: str, steps: int | None, name: str | None = None):
    """The grid of configs/<name or env>.json, optionally shortened to `steps`."""
    spec = json.loads((HERE / "configs" / f"{name or env}.json").read_text())
    spec["methods"] = tuple(spec["methods"])
    if steps is not None:
        spec["total_steps"] = steps
    return preset(spec.pop("env"), **spec)


def _cell(stats: dict | None, seeds: int) -> str:
    if not stats or stats.get("mean") is None:
        return "n/a"
    if seeds < 2:  # roa.json's std of one value is 0, which is no spread
        return f"{stats['mean']:.2f} (1 seed)"
    return f"{stats['mean']:.2f} +- {stats['std']:.2f}"


def _true_sign_splits(run_dir: Path) -> dict:
    """Per point-set suffix ("" or "_goalbox"), the true LVs' ties and the negative share of
    the rest per run (experiments.lie_signs), from roa_points.npz; {} where there is none."""
    path = run_dir / "roa_points.npz"
    if not path.is_file():
        return {}
    try:
        lies = load_lies(path, "true")
    except ValueError as err:  # the tables come from roa.json: report without this sentence
        print(f"warning: {err}; the report leaves out the ties", file=sys.stderr)
        return {}
    return {("" if box == "main" else "_goalbox"): sign_split(lie) for box, lie in lies.items()}


def _ties_sentence(split: dict) -> str:
    ties = [v for v in split["ties"].tolist() if v == v]  # NaN: a run without finite points
    rest = [v for v in split["negative_of_rest"].tolist() if v == v]
    if not ties:
        return ""
    text = (f" A median {statistics.median(ties):.0f}% ({min(ties):.0f}-{max(ties):.0f}%) of the true LVs per "
            "run are exact ties, V(x') == V(x) as floats, which the ROA % counts as not decreasing")
    if rest:
        text += f"; of the rest a median {statistics.median(rest):.0f}% are negative"
    return text + " (`python -m experiments.lie_signs`)."


def _rounding_level_note(roa: dict, splits: dict | None = None) -> list[str]:
    """A paragraph for each point set where most runs' true LVs are rounding-level
    (`tiny_lv_*`, sacla_jax.eval.roa.TINY_LV): the ROA % there counts signs of rounding. With
    `splits` (_true_sign_splits), it says how many are exact ties and how the rest split."""
    def span(vals):
        low, high = f"{min(vals):.0f}", f"{max(vals):.0f}"
        return low if low == high else f"{low}-{high}"

    lines = []
    for suffix, name in (("", "main"), ("_goalbox", "goal box")):
        shares = {e: [row[f"tiny_lv_{e}{suffix}"] for row in roa["runs"] if row.get(f"tiny_lv_{e}{suffix}") is not None]
                  for e in ("true", "wm_mean", "wm_sample")}
        true = shares["true"]
        if not true or statistics.median(true) < TINY_LV_WARN:
            continue
        others = "; ".join(f"{e.replace('_', '-')}: {span(v)}%" for e, v in shares.items() if e != "true" and v)
        lines += [
            "",
            f"On the {name} points most true Lie derivatives are rounding-level: in {span(true)}% of the "
            f"points per run |LV| < {TINY_LV:g} x median V ({others}), where a recompiled program can flip "
            "their signs. The ROA % there counts signs of rounding more than stability."
            + (_ties_sentence(splits[suffix]) if splits and suffix in splits else ""),
        ]
    return lines


def _timing(run_dir: Path, roa: dict, config: dict, summary: dict | None) -> str:
    """How long training took and in how many programs, or where it stopped."""
    runs = len(config["methods"]) * config["seeds"]
    merged_path = run_dir / "merged_from.json"
    if merged_path.is_file():  # `sacla-jax merge` joined parts trained as separate programs
        inputs = json.loads(merged_path.read_text())["inputs"]
        by_method = len({tuple(i["methods"]) for i in inputs}) > 1
        by_seed = len({tuple(i["seeds"]) for i in inputs}) > 1
        split = {(True, False): "split by method, same seeds", (False, True): "split by seed, same methods",
                 (True, True): "split by method and by seed"}.get((by_method, by_seed), "split")
        how = f"in {len(inputs)} programs ({split}; joined with sacla-jax merge)"
        if summary:
            return (f"training wall time {summary['wall_s'] / 60:.1f} min summed for {summary['runs']} runs {how}"
                    + _untimed_parts(summary))
        return (f"training reached step {roa['step']:,} of {config['total_steps']:,} "
                f"(not every part has a summary.json), {runs} runs {how}")
    if summary:
        took = describe(summary["segments"]) if summary.get("segments") else f"{summary['wall_s'] / 60:.1f} min"
        return f"training wall time {took}; all {summary['runs']} runs in one program"
    segments = read_segments(run_dir)  # [] for run directories older than segments.jsonl
    took = f", after {describe(segments)} of training" if segments else ""
    return (f"training stopped at its time limit at step {roa['step']:,} of {config['total_steps']:,} "
            f"(no summary.json){took}; all {runs} runs in one program")


def _untimed_parts(summary: dict) -> str:
    """', a lower bound: ...' naming each part whose segments leave steps without a timing
    record (its summed wall time leaves their time out), or ''."""
    missing = [f"{Path(part['path']).name}'s {untimed_text(gaps)}" for part in summary.get("parts", [])
               if (gaps := untimed(part["summary"].get("segments", [])))]
    return f", a lower bound: {'; '.join(missing)}" if missing else ""


def _tables(env: str, roa: dict) -> list[str]:
    """The main table beside the paper's numbers, and the goal box's table where there is one."""
    lines = [
        "| method | WM samples | WM mean | true | sublevel (true) | paper (WM samples) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for method, paper in PAPER[env].items():
        stats = roa["methods"].get(method, {})
        cells = " | ".join(_cell(stats.get(k), len(stats.get("seeds", []))) for k in ESTIMATORS)
        lines.append(f"| {method} | {cells} | {paper[0]:.2f} +- {paper[1]:.2f} |")
    if "goalbox" in roa["point_sets"]:
        lines += [
            "",
            f"Goal box (+-{roa['point_sets']['goalbox']['box']} m around the goal, "
            f"{roa['point_sets']['goalbox']['n']} points; the paper reports the main box only):",
            "",
            "| method | WM samples | WM mean | true | sublevel (true) |",
            "| --- | ---: | ---: | ---: | ---: |",
        ]
        for method in PAPER[env]:
            stats = roa["methods"].get(method, {})
            cells = " | ".join(_cell(stats.get(f"{k}_goalbox"), len(stats.get("seeds", []))) for k in ESTIMATORS)
            lines.append(f"| {method} | {cells} |")
    return lines


def _unreached_notes(roa: dict) -> list[str]:
    """Fetch: a note per point set where the arm does not settle where the grid asks."""
    lines = []
    for suffix, name in (("", "main"), ("_goalbox", "goal box")):
        unreached = [row[f"unreached{suffix}"] for row in roa["runs"] if row.get(f"unreached{suffix}") is not None]
        if unreached and max(unreached) >= 1.0:
            failed = max(row.get(f"setup_failed{suffix}") or 0.0 for row in roa["runs"])
            median = max(row.get(f"reach_error_median{suffix}") or 0.0 for row in roa["runs"])
            low, high = f"{min(unreached):.1f}", f"{max(unreached):.1f}"
            share = low if low == high else f"{low}-{high}"  # reset_to ignores the policy: usually one value
            lines += [
                "",
                f"On the {name} points the arm does not get where the grid asks: {share}% of them settle "
                f"more than {REACH_TOL * 100:.0f} cm away (median distance up to {median:.2f} m), "
                f"and up to {failed:.1f}% cannot be set up at all (the settle simulation diverges). The true "
                "estimator is measured from where the arm really is; the WM estimators at the requested "
                "observation, so the two do not look at the same states there.",
            ]
    return lines


def _ordering(env: str, roa: dict) -> list[str]:
    """Our ordering of the methods by WM-sample ROA against the paper's, said plainly, with
    the neighbours whose gap is within two standard errors of a difference of two means."""
    stats = {m: roa["methods"][m]["roa_wm_sample"] for m in PAPER[env]
             if (roa["methods"].get(m, {}).get("roa_wm_sample") or {}).get("mean") is not None}
    order_paper = sorted(PAPER[env], key=lambda m: PAPER[env][m][0], reverse=True)
    missing = [m for m in PAPER[env] if m not in stats]
    if missing:
        return ["", f"Ordering: not compared, no WM-sample ROA for {', '.join(missing)}."]
    order_ours = sorted(stats, key=lambda m: stats[m]["mean"], reverse=True)
    seeds = {m: len(roa["methods"][m].get("seeds", [])) for m in stats}
    close = []
    for a, b in zip(order_ours, order_ours[1:], strict=False):
        gap = stats[a]["mean"] - stats[b]["mean"]
        se = float("nan")
        if min(seeds[a], seeds[b]) > 1:
            se = (stats[a]["std"] ** 2 / seeds[a] + stats[b]["std"] ** 2 / seeds[b]) ** 0.5
        if not gap >= 2 * se:  # NaN (one seed) counts as unresolved
            spread = f"standard error {se:.1f}" if se == se else "one seed, no standard error"
            close.append(f"{a} - {b} = {gap:.1f} points ({spread})")
    if order_ours == order_paper:
        verdict = "The paper's ordering reproduces in the means"
        verdict += (", but within seed noise: " + "; ".join(close) + ".") if close \
            else ", each gap beyond two standard errors."
    else:
        verdict = "The paper's ordering does NOT reproduce here."
        if close:
            verdict += " Nor is ours resolved by these seeds: " + "; ".join(close) + "."
    ours, paper = " > ".join(order_ours), " > ".join(order_paper)
    return ["", f"Ordering by WM-sample ROA, ours: {ours}; paper: {paper}. {verdict}"]


def _over_training(env: str, metrics: list[dict]) -> list[str]:
    """The WM-sample ROA of the evaluations made during training (metrics.jsonl), at the steps
    every run has: per method the mean over evaluations and seeds, the std over the
    evaluations within a seed averaged over seeds (the paper's second metric, its "std over
    intervals of 10k steps"), and at how many evaluations its seed mean was the highest. The
    final ordering above is one draw of these; this says whether it holds over training."""
    curves: dict[str, dict[int, dict[int, float]]] = {}
    for row in metrics:
        if row.get("roa_wm_sample") is not None:
            curves.setdefault(row["method"], {}).setdefault(row["seed"], {})[row["step"]] = row["roa_wm_sample"]
    methods = [m for m in PAPER[env] if m in curves]
    if not methods:
        return []
    steps = sorted(set.intersection(*(set(c) for m in methods for c in curves[m].values())))
    if len(steps) < 2:
        return []
    seed_means = {m: [statistics.fmean(c[t] for c in curves[m].values()) for t in steps] for m in methods}
    highest = [max(methods, key=lambda m: seed_means[m][i]) for i in range(len(steps))]
    lines = [
        "",
        f"Over training: the WM-sample ROA (main points) of the {len(steps)} evaluations from step "
        f"{steps[0]:,} to {steps[-1]:,} (metrics.jsonl; they draw their own WM samples, so the last "
        "differs a little from the table above):",
        "",
        "| method | mean over evaluations | std over evaluations (paper's 2nd metric) | paper's +- | highest at |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for m in methods:
        per_seed_std = [statistics.stdev(c[t] for t in steps) for c in curves[m].values()]
        mean = statistics.fmean(seed_means[m])
        lines.append(f"| {m} | {mean:.2f} | {statistics.fmean(per_seed_std):.2f} | {PAPER[env][m][1]:.2f} | "
                     f"{highest.count(m)} of {len(steps)} |")
    return lines


def _sublevel_note(env: str, roa: dict, config: dict) -> list[str]:
    """Why every sublevel estimate is 0 with the paper's V = |net(x)| + eps."""
    if config.get("nlf_form", "abs") != "abs" or not all(
        (roa["methods"].get(m, {}).get("sublevel_true") or {}).get("mean") == 0.0 for m in PAPER[env]
    ):
        return []
    return [
        "The sublevel estimate is 0 for every run: the paper's V = |net(x)| + eps takes its minimum "
        "eps on a whole surface {net = 0}, where the Lie derivative is not negative, so no set "
        "{V < c} above eps is certified. `--set nlf_form=quadratic` (V(g) = 0 at g only) is the "
        "option for a meaningful sublevel estimate.",
        "",
    ]


def _failed_note(summary: dict | None) -> list[str]:
    """A line naming the runs whose training failed (summary.json), which the tables hold as
    trained; none when there is no summary to tell."""
    if summary is None:
        return []
    failed = summary.get("failed_runs") or []
    named = "; ".join(f"run {f['run']} ({f['method']}, seed {f['seed']}): {f['quantity']} non-finite at step "
                      f"{f['step']}, updates stopped there" for f in failed)
    return [f"- runs failed in training: {named or 'none'}"]


def write_report(env: str, run_dir: Path, results: Path, command: str, hardware: str,
                 train_command: str | None = None, scope: str | None = None) -> str:
    """`results` (markdown) from run_dir's roa.json, config and timing, with its figures beside it."""
    roa = json.loads((run_dir / "roa.json").read_text())
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
    config = json.loads((run_dir / "config.json").read_text())
    metrics = read_metrics(run_dir / "metrics.jsonl")  # [] where training logged none
    full_length = roa["step"] == grid_config(env, None).total_steps
    lines = [
        f"# {env}: ROA % after {roa['step']:,} steps ({len(config['methods'])} methods x "
        f"{config['seeds']} seeds)",
        "",
        *([f"- trained and evaluated with: `{train_command}`"] if train_command else []),
        f"- command: `{command}`",
        f"- hardware: {hardware}; {_timing(run_dir, roa, config, summary)}",
        f"- test points: {json.dumps(roa['point_sets'])}; K = {roa['num_samples']} WM samples",
        "- estimators: WM samples (the paper's), WM mean, the true MJX step; sublevel_true = "
        "share of the test points inside the largest {V < c} whose points all decrease (true dynamics"
        + ("; V and LV at the settled starts" if env == "fetch_reach" else "")
        + (f"; points within {roa['eq_radius']:g} of the equilibrium left out)" if "eq_radius" in roa else ")"),
        f"- paper length: {'yes' if full_length else 'NO, shortened'}",
        *([f"- {scope}"] if scope else []),
        *_failed_note(summary),
        "",
        *_tables(env, roa),
        "",
        STD_NOTE,
        *_unreached_notes(roa),
        *_rounding_level_note(roa, _true_sign_splits(run_dir)),
        *_ordering(env, roa),
        *_over_training(env, metrics),
        "",
        f"Figures: `{results.stem}_figures/` beside this file ({FIGURES[env]}).",
        "",
        *_sublevel_note(env, roa, config),
    ]
    text = "\n".join(lines)
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(text)
    figures = results.parent / f"{results.stem}_figures"
    if (run_dir / "figures").is_dir():
        shutil.rmtree(figures, ignore_errors=True)
        copy_figures(run_dir / "figures", figures)
    return text


def copy_figures(src: Path, dst: Path) -> None:
    """The run's figures beside the report, PNGs as 256-colour palette images: a third of
    matplotlib's RGBA size and alike to the eye, so the committed figures stay small."""
    dst.mkdir(parents=True)
    for path in sorted(src.iterdir()):
        if path.suffix == ".png":
            with Image.open(path) as image:
                palette = image.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT)
            palette.save(dst / path.name, optimize=True)
        elif path.is_file():
            shutil.copy2(path, dst / path.name)


def _env_of(parser, args) -> str:
    """The grid's env: RUN's own with --report-only (a Fetch run reported as the pendulum
    would get the pendulum's paper numbers and overwrite pendulum.md), else --env."""
    if args.report_only is None:
        return args.env or "pendulum"
    config = args.report_only / "config.json"
    if not config.is_file():
        parser.error(f"--report-only {args.report_only}: no config.json there, so it is not a run directory")
    env = json.loads(config.read_text())["env"]
    if args.env not in (None, env):
        parser.error(f"--env {args.env}: --report-only {args.report_only} is a {env} run")
    return env


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default=None, choices=sorted(PAPER),
                        help="default pendulum; with --report-only, RUN's own env")
    parser.add_argument("--steps", type=int, default=None, help="shorten the grid (stated in the report)")
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/paper-ENV)")
    parser.add_argument(
        "--results", type=Path, default=None, help="report (default experiments/results/ENV.md)"
    )
    parser.add_argument("--report-only", type=Path, default=None, metavar="RUN",
                        help="write the report for an evaluated run directory")
    parser.add_argument("--hardware", default=None, help="hardware line for the report")
    parser.add_argument("--stability", action="store_true",
                        help="pendulum: also the structural-V grid and the stability report of both grids")
    parser.add_argument("--train-command", default=None,
                        help="with --report-only: the command that trained and evaluated RUN (recorded)")
    args = parser.parse_args(argv)
    args.env = _env_of(parser, args)
    sacla_jax.configure()
    command = "python -m experiments.paper " + shlex.join(argv if argv is not None else sys.argv[1:])
    device = jax.devices()[0]
    hardware = args.hardware or f"{device.platform} {device.device_kind}"
    results = args.results or HERE / "results" / f"{args.env}.md"
    if args.stability and args.env != "pendulum":
        parser.error("--stability: the stability report covers the pendulum (Fetch has no certificate domain)")
    run_dir = args.report_only
    if run_dir is None:
        run_dir = args.out or Path("runs") / f"paper-{args.env}"
        if not _run_grid(parser, grid_config(args.env, args.steps), run_dir, args.stability):
            return 1
    print(write_report(args.env, Path(run_dir), results, command, hardware, args.train_command))
    if args.stability:
        structural = Path(f"{run_dir}-structural")
        if args.report_only is None and not _run_grid(
                parser, grid_config(args.env, args.steps, f"{args.env}_structural"), structural, True):
            return 1
        for d in (Path(run_dir), structural):
            if not (d / "roa_points.npz").is_file():
                parser.error(f"--stability: {d} has no stability evaluation (sacla-jax evaluate {d} --stability)")
        out = results.with_name(f"{results.stem}_stability.md")
        out.write_text(stability_report.report([Path(run_dir), structural], command, hardware,
                                               out.with_name(f"{out.stem}_figures")))
        print(f"wrote {out}")
        rest = results.with_name(f"{results.stem}_rest_point.md")
        rows = rest_point_report.run_rows(structural, (), 100_000, print) + [
            rest_point_report.lqr_row(args.env, 100_000, print, w) for w in rest_point_report.LQR_CART_WEIGHTS]
        rest.write_text(rest_point_report.report(rows, command, hardware))
        rest.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=float))
        print(f"wrote {rest}")
    return 0


def _run_grid(parser, config, run_dir: Path, stability: bool) -> bool:
    """Train `config` into run_dir (resuming an unfinished run of the same grid), then
    evaluate (with --stability if asked) and plot it; False if a step failed."""
    resume = (run_dir / "config.json").is_file() and not (run_dir / "summary.json").is_file()
    if (run_dir / "config.json").is_file():  # continue or report it only if it is this grid
        saved = json.loads((run_dir / "config.json").read_text())
        differ = [k for k, v in config.to_dict().items() if json.dumps(saved.get(k)) != json.dumps(v)]
        if differ:
            parser.error(f"{run_dir} holds another grid ({differ[0]}: {saved.get(differ[0])!r}, this one "
                         f"{config.to_dict()[differ[0]]!r}); choose another --out")
    if not (run_dir / "summary.json").is_file():
        train(None if resume else config, run_dir, resume=resume)
    evaluate = ["evaluate", str(run_dir)] + (["--stability"] if stability else [])
    return all(cli(step) == 0 for step in (evaluate, ["plot", str(run_dir)]))


if __name__ == "__main__":
    raise SystemExit(main())
