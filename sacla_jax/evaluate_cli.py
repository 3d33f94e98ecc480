"""`sacla-jax evaluate RUN` (ROA three ways -> roa.json, roa_points.npz) and `sacla-jax plot RUN`.

roa.json holds, per run, the ROA % of every estimator (and the sublevel-set share) on
every point set, and per method the mean and std over seeds (sample std, ddof=1; 0 for
one seed). roa_points.npz holds the per-point arrays the figures are drawn from.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from sacla_jax.config import ConfigError

ARROW_POINTS = 8  # Fetch arrow figure: 8^3 = 512 points, as in the paper's Fig. 1
STD_NOTE = "sample std over seeds (ddof=1); 0 when a method has one seed"
# roa_points.npz holds three kinds of arrays, told apart by name (sacla_jax/merge.py joins
# run directories by these rules): points{_SET}, the test points of a point set, shared by
# every run; surface_*, the value-surface episode, one row per method (its first run, whose
# index is in surface_run); every other array has one row per run, in runs.json order (the
# evaluator's per-point outputs, run_method, run_seed).
POINTS_PREFIX = "points"
SURFACE_PREFIX = "surface_"


def register(sub) -> None:
    """The `evaluate` and `plot` subcommands."""
    _register_evaluate(sub)
    _register_plot(sub)


def _register_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  sacla-jax evaluate runs/paper\n"
        "  sacla-jax evaluate runs/paper --points 101 --box 1.0 --estimators wm_mean,true --checkpoint 100000\n"
        "  sacla-jax evaluate runs/paper --eq-radius 1e-3 --out runs/paper/eval_eq1mm   # keeps RUN/roa.json\n"
        "  sacla-jax plot runs/paper --evaluation runs/paper/eval_eq1mm\n",
        help="ROA %% of every run by WM samples, WM mean and the true simulator -> RUN/roa.json",
    )
    p.add_argument(
        "run", type=Path, help="run directory (with checkpoints, or only the export/ of `sacla-jax export`)"
    )
    p.add_argument(
        "--points", type=int, default=None, help="grid points per axis (default: pendulum 71, fetch 17)"
    )
    p.add_argument(
        "--box",
        type=float,
        default=None,
        help="half width of the test box (default 2; fetch also reports the 0.15 goal box)",
    )
    p.add_argument(
        "--estimators",
        default="wm_sample,wm_mean,true",
        help="comma list of wm_sample, wm_mean, true (default all three)",
    )
    p.add_argument("--checkpoint", type=int, default=None, metavar="STEP", help="step (default latest)")
    p.add_argument(
        "--samples", type=int, default=None, metavar="K", help="WM draws per point (default lie_samples)"
    )
    p.add_argument(
        "--eq-radius", type=float, default=None, metavar="R",
        help="sublevel estimate: leave out the points whose state lies within R of the equilibrium "
        "(default 1e-6, the equilibrium alone; Fetch's goal point settles about 0.3 mm from it)",
    )
    p.add_argument("--seed", type=int, default=0, help="key for the WM draws and the episode (default 0)")
    p.add_argument("--surface-samples", type=int, default=100, help="WM draws per step for Fig. 4")
    p.add_argument("--surface-steps", type=int, default=None, help="episode steps for Fig. 4 (default 100)")
    p.add_argument("--no-surface", action="store_true", help="skip the value-surface episode")
    p.add_argument(
        "--out", type=Path, default=None, metavar="DIR",
        help="write roa.json and roa_points.npz into DIR (created) instead of RUN, so an evaluation "
        "with other settings leaves RUN's own in place (default RUN, whose earlier evaluation it replaces)",
    )
    p.set_defaults(func=cmd_evaluate)


def _register_plot(sub) -> None:
    q = sub.add_parser(
        "plot",
        help="draw the paper's figures from RUN/roa.json -> RUN/figures/",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  sacla-jax plot runs/paper\n  sacla-jax plot runs/paper --out figs --estimator wm_mean\n",
    )
    q.add_argument("run", type=Path, help="run directory (run `sacla-jax evaluate RUN` first)")
    q.add_argument(
        "--evaluation", type=Path, default=None, metavar="DIR",
        help="the folder of `sacla-jax evaluate RUN --out DIR` to draw from (default RUN); the "
        "training curves still come from RUN/metrics.jsonl",
    )
    q.add_argument("--out", type=Path, default=None, help="figure folder (default EVALUATION/figures, "
                   "so RUN/figures without --evaluation)")
    q.add_argument(
        "--estimator", default="wm_sample", help="estimator that colours Fig. 1 and 2 (default wm_sample)"
    )
    q.set_defaults(func=cmd_plot)


# --------------------------------------------------------------------------------------


def _positive_int(flag: str, value, low: int = 1) -> None:
    if value is not None and value < low:
        raise ConfigError(f"{flag}: must be an integer >= {low}, got {value}")


def validate_args(args) -> tuple[str, ...]:
    """Check the flags before anything is loaded; return the estimators."""
    from sacla_jax.roa import ESTIMATORS, check_estimators

    run = Path(args.run)
    if not (run / "config.json").is_file():
        raise ConfigError(f"RUN: {run} has no config.json, so it is not a run directory")
    from sacla_jax.merge import merged_note

    if merged_note(run):
        raise ConfigError(f"RUN: {merged_note(run)}")
    _positive_int("--points", args.points, 2)
    if args.box is not None and not (math.isfinite(args.box) and args.box > 0):
        raise ConfigError(f"--box: half width must be a positive finite number, got {args.box}")
    try:
        estimators = check_estimators(args.estimators)
    except ConfigError:
        raise ConfigError(
            f"--estimators: {args.estimators!r}; give a comma list of {', '.join(ESTIMATORS)}"
        ) from None
    _positive_int("--samples", args.samples)
    if args.eq_radius is not None and not (math.isfinite(args.eq_radius) and args.eq_radius >= 0):
        raise ConfigError(f"--eq-radius: must be a finite distance >= 0, got {args.eq_radius}")
    _positive_int("--surface-samples", args.surface_samples)
    _positive_int("--surface-steps", args.surface_steps)
    if args.out is not None:
        check_out_dir(run, args.out)
    if args.checkpoint is not None:
        steps = checkpoint_steps(run)
        if args.checkpoint not in steps:
            have = ", ".join(map(str, steps)) or "none"
            raise ConfigError(f"--checkpoint: no checkpoint at step {args.checkpoint} in {run}; have: {have}")
    return estimators


def check_out_dir(run: Path, where: Path) -> None:
    """`evaluate --out` other than RUN itself must not be a run directory: an evaluation of
    one run's policies written into another's would pass for that run's."""
    if where.exists() and not where.is_dir():
        raise ConfigError(f"--out: {where} is a file, not a folder")
    if where.resolve() != run.resolve() and (where / "config.json").exists():
        raise ConfigError(f"--out: {where} is another run directory (it has config.json); give a folder "
                          f"of its own for this evaluation of {run}, or leave out --out")


def check_evaluation_of(run: Path, where: Path) -> None:
    """roa.json in `where` evaluated RUN's runs (the rows of runs.json), not another grid's."""
    from sacla_jax.checkpoint import read_json

    runs = read_json(run / "runs.json", ConfigError, "RUN: ")
    rows = read_json(where / "roa.json", ConfigError, "--evaluation: ").get("runs", [])
    same = len(rows) == len(runs) and all(
        {k: row.get(k) for k in mine} == mine for row, mine in zip(rows, runs, strict=True))
    if not same:
        raise ConfigError(f"--evaluation: {where / 'roa.json'} evaluated other runs than {run / 'runs.json'} "
                          f"lists (it names {len(rows)} run(s), RUN has {len(runs)}); plot it with the run "
                          "directory it was made from")


def checkpoint_steps(run: Path) -> list[int]:
    """Steps `evaluate --checkpoint` can take: the checkpoints, or the export's one step
    where a run directory has no checkpoints (trained elsewhere, see export.load_run_params)."""
    folder = Path(run) / "checkpoints"
    if not folder.is_dir():
        meta = Path(run) / "export" / "export.json"
        try:
            return [int(json.loads(meta.read_text())["step"])] if meta.is_file() else []
        except (ValueError, KeyError, TypeError):
            return []
    return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit())


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _warn_unreached(rows: list[dict], sfx: str, name: str, log) -> None:
    """One line when the simulator cannot put the arm at many test points (Fetch's +-2 m
    box): there the true estimator measures other states than the WM estimators."""
    from sacla_jax.roa import REACH_TOL

    worst = max(rows, key=lambda row: row[f"unreached{sfx}"])
    median = worst[f"reach_error_median{sfx}"]
    if worst[f"unreached{sfx}"] >= 1.0:
        log(
            f"note: {name} points: in up to {worst[f'unreached{sfx}']:.1f}% of them the arm settles more than "
            f"{REACH_TOL} m from the requested position (median {median if median is None else round(median, 2)} m) "
            f"and {worst[f'setup_failed{sfx}']:.1f}% could not be set up at all (non-finite state); the true "
            "estimator is measured from where the arm really is"
        )


def summarize(rows: list[dict], keys: list[str]) -> dict:
    """{method: {seeds, key: {mean, std}}} in the order methods first appear."""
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


WM_DRAWS = "key folded with the run's seed (roa.run_eval_keys)"


def summary_keys(rows: list[dict]) -> list[str]:
    """The per-method keys of roa.json "methods": every per-run scalar of every point set
    (roa_*, sublevel_*, level_*) in the rows' order, the sublevel values c (level_*) last.
    evaluate_run and merge both summarize with it, so a merged roa.json equals one evaluation."""
    from sacla_jax.roa import SCALAR_PREFIXES

    names = list(dict.fromkeys(k for r in rows for k in r if k.startswith(SCALAR_PREFIXES)))
    return [k for k in names if not k.startswith("level_")] + [k for k in names if k.startswith("level_")]


def npz_kind(name: str) -> str:
    """"points" (shared by every run), "surface" (a row per method) or "run" (a row per run)."""
    if name.startswith(POINTS_PREFIX):
        return "points"
    return "surface" if name.startswith(SURFACE_PREFIX) else "run"


def _record_point_set(rows: list[dict], res: dict, estimators, sfx: str, label: str, log) -> None:
    """One point set's per-run scalars (ROA %, reach, flatness) into `rows`, with a warning
    for each run whose ROA % there counts rounding-level signs rather than stability."""
    from sacla_jax import roa

    for name in roa.scalar_keys(res):
        for r, row in enumerate(rows):
            row[f"{name}{sfx}"] = _finite_or_none(res[name][r])
    if "reach_error" in res:
        for r, row in enumerate(rows):
            reach = roa.reach_summary(res["reach_error"][r])
            row.update({f"{k}{sfx}": _finite_or_none(val) for k, val in reach.items()})
        _warn_unreached(rows, sfx, label, log)
    for r, row in enumerate(rows):
        flat = roa.flatness(res["v"][r], {e: res[f"lie_{e}"][r] for e in estimators})
        row.update({f"{k}{sfx}": _finite_or_none(val) for k, val in flat.items()})
        who = f"run {row['run']} ({row['method']}, seed {row['seed']})"
        if flat["v_spread"] < roa.FLAT_V_SPREAD:
            log(
                f"warning: {who}: V is flat on the {label} box (max - min = {flat['v_spread']:.1e} of its "
                f"median), so its LV values are rounding-level and its ROA % there is not a stability estimate"
            )
            continue
        tiny = {e: flat[f"tiny_lv_{e}"] for e in estimators if flat[f"tiny_lv_{e}"] >= roa.TINY_LV_WARN}
        if tiny:
            shares = ", ".join(f"{e} {share:.0f}%" for e, share in tiny.items())
            log(
                f"warning: {who}: on the {label} box most |LV| are below {roa.TINY_LV:g} x median V "
                f"({shares} of the points), where a recompiled program can flip their signs: that ROA % "
                f"counts rounding-level signs"
            )


def _surface_arrays(env, nets, params, runs, key, surface_samples: int, surface_steps) -> dict:
    """Fig. 4's value surface for the first run of each method, as roa_points.npz arrays."""
    import jax

    from sacla_jax import roa

    first: dict[str, int] = {}
    for row in runs:
        first.setdefault(row["method"], row["run"])
    idx = np.array(list(first.values()))
    steps = surface_steps or min(int(getattr(env, "max_episode_steps", 100)), 100)
    surf = roa.make_value_surface(env, nets, num_samples=surface_samples, steps=steps)
    sub = jax.tree_util.tree_map(lambda x: x[idx], params)
    keys = roa.run_eval_keys(key, [runs[r]["seed"] for r in idx], len(idx))
    out = jax.device_get(jax.jit(jax.vmap(surf))(sub, keys))
    arrays = {f"{SURFACE_PREFIX}{name}": np.asarray(val) for name, val in out.items()}
    arrays[f"{SURFACE_PREFIX}run"] = idx
    arrays[f"{SURFACE_PREFIX}method"] = np.array(list(first))
    return arrays


def _evaluate_point_sets(config, env, nets, params, num_params, rows, seeds, key, all_sets, figure_only,
                         estimators, num_samples, points_per_axis, eq_radius, log):
    """Evaluate every point set: per-point arrays for roa_points.npz, and (except for the
    figure-only sets) each set's description and its per-run numbers, recorded into rows."""
    import jax

    from sacla_jax import roa

    arrays: dict[str, np.ndarray] = {}
    point_sets = {}
    for i, (suffix, (half, pts)) in enumerate(all_sets.items()):
        fn = roa.make_batched_evaluator(env, nets, pts, estimators=estimators, num_samples=num_samples,
                                        eq_tol=eq_radius)
        keys = roa.run_eval_keys(jax.random.fold_in(key, i), seeds, num_params)
        res = jax.device_get(fn(params, keys))
        sfx = f"_{suffix}" if suffix else ""
        arrays[f"{POINTS_PREFIX}{sfx}"] = np.asarray(pts)
        for name, val in res.items():
            if name.startswith(roa.SCALAR_PREFIXES):
                continue
            arrays[f"{name}{sfx}"] = np.asarray(val)
        if suffix in figure_only:
            continue
        n_axis = points_per_axis or roa.DEFAULT_GRIDS[config.env][1]
        info = {"box": half, "points_per_axis": n_axis, "n": int(pts.shape[0])}
        if config.env == "fetch_reach":
            info["goal"] = roa.fetch_goal(env).tolist()
        point_sets[suffix or "main"] = info
        _record_point_set(rows, res, estimators, sfx, suffix or "main", log)
    return arrays, point_sets


def _roa_json(run_dir, env_name, step, estimators, num_samples, seed, eq_radius, point_sets, rows) -> dict:
    """roa.json: the evaluation's settings, every run's numbers and the per-method summary."""
    return {
        "run_dir": str(run_dir),
        "env": env_name,
        "step": int(step),
        "estimators": list(estimators),
        "num_samples": int(num_samples),
        "seed": int(seed),
        "eq_radius": float(eq_radius),  # sublevel_*: points within it of the equilibrium left out
        # how the WM draws were keyed; `merge` refuses parts evaluated another way (the
        # draws of older roa.json files depended on a run's index in its program)
        "wm_draws": WM_DRAWS,
        "point_sets": point_sets,
        "units": "roa_*, sublevel_* and undecided_* (LV exactly 0 or not finite) in % of the test "
        "points; level_* is the sublevel value c (null: every point decreases); v_spread = "
        "(max V - min V) / median V (below 1e-3: V is flat and the ROA % there means little); "
        "tiny_lv_* = % of the finite-LV points with |LV| < 2e-4 x median V, rounding-level signs",
        "std": STD_NOTE,
        "runs": rows,
        "methods": summarize(rows, summary_keys(rows)),
    }


def evaluate_run(
    run_dir: Path,
    points_per_axis=None,
    box=None,
    estimators=("wm_sample", "wm_mean", "true"),
    checkpoint=None,
    num_samples=None,
    seed: int = 0,
    eq_radius: float | None = None,
    surface_samples: int = 100,
    surface_steps: int | None = None,
    surface: bool = True,
    out_dir: Path | None = None,
    log=print,
) -> dict:
    """Evaluate every run of `run_dir`; write roa.json and roa_points.npz into `out_dir`
    (default `run_dir`); return roa.json. One evaluation of a directory at a time (its
    evaluate lock, run_lock), whatever its `out_dir`; training may go on."""
    from sacla_jax.run import RunDirError
    from sacla_jax.run_lock import hold

    settings = dict(points_per_axis=points_per_axis, box=box, estimators=estimators, checkpoint=checkpoint,
                    num_samples=num_samples, seed=seed, eq_radius=eq_radius, surface_samples=surface_samples,
                    surface_steps=surface_steps, surface=surface, out_dir=out_dir, log=log)
    with hold(run_dir, RunDirError, role="evaluate"):
        return _evaluate_run_locked(Path(run_dir), **settings)


def _evaluate_run_locked(run_dir: Path, points_per_axis, box, estimators, checkpoint, num_samples, seed,
                         eq_radius, surface_samples, surface_steps, surface, out_dir, log) -> dict:
    import jax

    from sacla_jax import roa
    from sacla_jax.checkpoint import file_sha256, write_json_atomic, write_npz_atomic
    from sacla_jax.export import load_run_params
    from sacla_jax.run import enable_compile_cache

    enable_compile_cache()
    config, trainer, params, step = load_run_params(run_dir, checkpoint)
    jax.config.update("jax_default_matmul_precision", config.matmul_precision)
    env, nets = trainer.env.unwrapped, trainer.nets
    runs = config.runs()
    # WM draws keyed by each run's seed (roa.run_eval_keys): a run gets the same numbers
    # whichever runs its program held, so merged parts equal the one program.
    seeds = [row["seed"] for row in runs]
    num_params = jax.tree_util.tree_leaves(params)[0].shape[0]
    num_samples = config.lie_samples if num_samples is None else num_samples
    eq_radius = roa.EQ_TOL if eq_radius is None else eq_radius
    key = jax.random.PRNGKey(seed)
    sets = roa.default_point_sets(config.env, env, box, points_per_axis)
    figure_sets = {}
    if config.env == "fetch_reach":
        figure_sets["arrows"] = (sets[""][0], roa.grid_points(config.env, env, sets[""][0], ARROW_POINTS))
    log(
        f"evaluating {len(runs)} run(s) of {run_dir} at step {step}: "
        f"{', '.join(estimators)}, K={num_samples} (compiling first)..."
    )
    rows = [dict(r) for r in runs]
    arrays, point_sets = _evaluate_point_sets(
        config, env, nets, params, num_params, rows, seeds, key, {**sets, **figure_sets}, set(figure_sets),
        estimators, num_samples, points_per_axis, eq_radius, log,
    )

    if surface:
        surface_key = jax.random.fold_in(key, 1000)
        arrays.update(_surface_arrays(env, nets, params, runs, surface_key, surface_samples, surface_steps))

    arrays["run_method"] = np.array([r["method"] for r in runs])
    arrays["run_seed"] = np.array([r["seed"] for r in runs])
    result = _roa_json(run_dir, config.env, step, estimators, num_samples, seed, eq_radius, point_sets, rows)
    out = run_dir if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_npz_atomic(out / "roa_points.npz", arrays)
    result["points_sha256"] = file_sha256(out / "roa_points.npz")  # the pair is one evaluation
    write_json_atomic(out / "roa.json", result)
    return result


def format_table(result: dict) -> str:
    """One table per point set: method, seeds, ROA % of each estimator, sublevel true."""
    lines = []
    for set_name, info in result["point_sets"].items():
        sfx = "" if set_name == "main" else f"_{set_name}"
        cols = [f"roa_{e}{sfx}" for e in result["estimators"]]
        if "true" in result["estimators"]:
            cols.append(f"sublevel_true{sfx}")
        head = f"{result['env']} step {result['step']}, {set_name} box +-{info['box']:g} ({info['n']} points)"
        lines.append(head)
        widths = [14, 6] + [17] * len(cols)
        names = ["method", "seeds"] + [c.removesuffix(sfx) for c in cols]
        lines.append("".join(n.ljust(w) for n, w in zip(names, widths, strict=True)))
        for method, entry in result["methods"].items():
            cells = [method, str(len(entry["seeds"]))]
            for c in cols:
                stat = entry.get(c, {"mean": None})
                cells.append("-" if stat["mean"] is None else f"{stat['mean']:.2f} +- {stat['std']:.2f}")
            lines.append("".join(s.ljust(w) for s, w in zip(cells, widths, strict=True)))
        lines.append("")
    return "\n".join(lines)


def cmd_evaluate(args) -> int:
    estimators = validate_args(args)
    result = evaluate_run(
        args.run,
        points_per_axis=args.points,
        box=args.box,
        estimators=estimators,
        checkpoint=args.checkpoint,
        num_samples=args.samples,
        seed=args.seed,
        eq_radius=args.eq_radius,
        surface_samples=args.surface_samples,
        surface_steps=args.surface_steps,
        surface=not args.no_surface,
        out_dir=args.out,
        log=lambda *a: print(*a, file=sys.stderr),
    )
    print(format_table(result))
    out = args.out or Path(args.run)
    print(f"wrote {out / 'roa.json'} and {out / 'roa_points.npz'}")
    return 0


def cmd_plot(args) -> int:
    from sacla_jax import plots
    from sacla_jax.roa import ESTIMATORS

    run = Path(args.run)
    if not (run / "runs.json").is_file():
        raise ConfigError(f"RUN: {run} has no runs.json, so it is not a run directory")
    if args.estimator not in ESTIMATORS:
        raise ConfigError(f"--estimator: {args.estimator!r}; valid: {', '.join(ESTIMATORS)}")
    if args.evaluation is not None:
        if not (args.evaluation / "roa.json").is_file():
            raise ConfigError(f"--evaluation: {args.evaluation} has no roa.json; write one with "
                              f"`sacla-jax evaluate {run} --out {args.evaluation}`")
        check_evaluation_of(run, args.evaluation)  # a copy of RUN, or RUN itself, is fine
    paths = plots.plot_run(run, args.out, estimator=args.estimator, log=print, evaluation_dir=args.evaluation)
    if not paths:
        raise ConfigError(
            f"RUN: nothing to plot in {run}: no roa.json and no roa_* rows in metrics.jsonl; "
            f"run `sacla-jax evaluate {run}` first"
        )
    for path in paths:
        print(path)
    return 0

