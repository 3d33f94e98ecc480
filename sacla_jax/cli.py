"""Command line: `sacla-jax train | export | evaluate | plot | merge` (also `python -m sacla_jax`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sacla_jax import settings
from sacla_jax.core.config import ConfigError, parse_methods, preset
from sacla_jax.eval.roa import ESTIMATORS
from sacla_jax.evaluate import EvalSettings, check_evaluation_of, evaluate_run, format_table
from sacla_jax.plots import plot_run
from sacla_jax.rundir.export import export_run
from sacla_jax.rundir.files import RunFileError
from sacla_jax.rundir.layout import RunDirError
from sacla_jax.rundir.merge import describe, merge_dirs
from sacla_jax.train import train

EXAMPLES = """examples:
  sacla-jax train --env pendulum                       # SACLA beta=0.5, 1 seed, 200k steps
  sacla-jax train --env pendulum --methods sac,sacla:0.5,sacla:1,polyc:0.5 --seeds 5 \\
                  --steps 200000 --out runs/paper
  sacla-jax train --resume runs/paper                  # continue exactly where it stopped
  sacla-jax export runs/paper                          # -> runs/paper/export
  sacla-jax merge runs/paper runs/half-a runs/half-b   # join runs trained as separate programs
  python -c "import sacla_jax; m = sacla_jax.load('runs/paper/export', run=0); print(m.V)"
"""


# train's defaults, and the flags --resume cannot take (the run's config.json decides them)
TRAIN_DEFAULTS = {"env": "pendulum", "methods": "sacla:0.5", "seeds": 1, "seed_offset": 0, "steps": None,
                  "out": None, "overwrite": False, "set": [], "sweep": []}
RESUME_FIXES = {"--env": "env", "--methods": "methods", "--seeds": "seeds", "--seed-offset": "seed_offset",
                "--steps": "steps", "--out": "out", "--overwrite": "overwrite", "--set": "set", "--sweep": "sweep"}


def _train_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train methods x seeds in one vmapped program",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EXAMPLES,
    )
    p.add_argument("--env", default=TRAIN_DEFAULTS["env"], help="pendulum or fetch_reach (default pendulum)")
    p.add_argument(
        "--methods",
        default=TRAIN_DEFAULTS["methods"],
        help="comma list of sac, sacla:BETA, polyc:BETA (default sacla:0.5)",
    )
    p.add_argument("--seeds", type=int, default=TRAIN_DEFAULTS["seeds"], help="seeds per method (default 1)")
    p.add_argument("--seed-offset", type=int, default=TRAIN_DEFAULTS["seed_offset"], help="first seed (default 0)")
    p.add_argument("--steps", type=int, default=None, help="env steps per run (env preset if omitted)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/ENV-METHODS)")
    p.add_argument("--resume", type=Path, default=None, metavar="RUN", help="continue RUN exactly")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override any config field, e.g. --set nlf_lr=1e-3 --set lie_samples=8",
    )
    p.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="FIELD=V1,V2,...",
        help="hyperparameter grid in the same program, e.g. --sweep nlf_lr=1e-4,1e-3 --sweep tau=0.005,0.02",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.add_argument(
        "--tensorboard", action="store_true", help="also write TensorBoard event files (RUN/tensorboard/)"
    )


# Config fields that have their own flag: --set must not name them (the flag would win).
FLAG_FIELDS = {"env": "--env", "methods": "--methods", "seeds": "--seeds", "seed_offset": "--seed-offset",
               "total_steps": "--steps", "sweep": "--sweep"}


def _parse_value(text: str):
    """JSON (numbers, lists, strings in quotes), else a float such as nan or inf, else the
    text itself (a bare string such as nlf_form=quadratic)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        try:
            return float(text)
        except ValueError:
            return text
    return tuple(value) if isinstance(value, list) else value


def cmd_train(args) -> int:
    if args.resume is not None:
        # the run continues with its own config.json: a flag given beside --resume would be ignored
        given = [flag for flag, dest in RESUME_FIXES.items() if getattr(args, dest) != TRAIN_DEFAULTS[dest]]
        if given:
            raise ConfigError(f"{given[0]}: cannot be given with --resume, which continues {args.resume} with "
                              "its own config.json; train a new --out to change it")
        train(None, args.resume, resume=True, progress=not args.no_progress, tensorboard=args.tensorboard)
        return 0
    overrides = {}
    for item in args.set:
        field, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE")
        field = field.strip()
        if field in FLAG_FIELDS:  # the flag's value (or its default) would silently win
            raise ConfigError(f"{field}: set it with {FLAG_FIELDS[field]}, not --set")
        overrides[field] = _parse_value(value)
    sweep = []
    for item in args.sweep:
        field, sep, values = item.partition("=")
        try:
            sweep.append((field.strip(), tuple(float(v) for v in values.split(",") if v.strip())))
        except ValueError:
            raise ConfigError(f"sweep: {item!r}: values must be numbers, e.g. nlf_lr=1e-4,1e-3") from None
        if not sep:
            raise ConfigError(f"sweep: {item!r}: expected FIELD=V1,V2,...")
    if sweep:
        overrides["sweep"] = tuple(sweep)
    methods = tuple(m.label for m in parse_methods(args.methods))
    overrides.update(methods=methods, seeds=args.seeds, seed_offset=args.seed_offset)
    if args.steps is not None:
        overrides["total_steps"] = args.steps
    config = preset(args.env, **overrides)
    out = args.out or Path("runs") / f"{config.env}-{'_'.join(methods).replace(':', '')}"
    train(config, out, overwrite=args.overwrite, progress=not args.no_progress, tensorboard=args.tensorboard)
    return 0


MERGE_HELP = """Join the small result files of run directories trained as separate programs (the
grid split by method or by seed over several device calls or sessions, or sweeps from
several machines) into one run directory, which `sacla-jax plot` and `python -m
experiments.paper --report-only` read exactly as a single one. A run's PRNG key depends
only on its seed, so the runs are the same as in one program. Every config field but
`methods`, `seeds` and `seed_offset` must agree; together the inputs must hold every
method with every seed of one contiguous range, no (method, seed) twice; evaluated inputs
must share the evaluation settings and test points. Joined: config.json (methods in the
order the inputs first name them, the union of the seeds), runs.json, metrics.jsonl,
roa.json and roa_points.npz with every run at its index in that grid (method means
re-summarized over the seeds; each method's value surface from its first run),
summary.json (wall times summed; only when every input has one); merged_from.json records
the inputs. Checkpoints are NOT merged (too large): evaluate, resume or export the inputs.
"""
MERGE_EXAMPLES = """examples:
  sacla-jax merge runs/paper runs/paper-sac_sacla0.5 runs/paper-sacla1_polyc0.5
  sacla-jax merge runs/fetch5 runs/fetch_seeds01 runs/fetch_seeds234   # --seeds 2, then --seeds 3 --seed-offset 2
  sacla-jax plot runs/paper
  python -m experiments.paper --env pendulum --report-only runs/paper
"""


def _merge_parser(sub) -> None:
    p = sub.add_parser(
        "merge",
        help="join run directories trained as separate programs (result files only, no checkpoints)",
        description=MERGE_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=MERGE_EXAMPLES,
    )
    p.add_argument("out", type=Path, metavar="OUT", help="merged run directory (new, or empty)")
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="run directories, 2 or more, in method order")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")


def cmd_merge(args) -> int:
    print(describe(merge_dirs(args.out, args.runs, overwrite=args.overwrite)))
    return 0


def cmd_export(args) -> int:
    out = export_run(args.run, args.out, args.checkpoint)
    print(f"exported {args.run} to {out}; load it with sacla_jax.load({str(out)!r}, run=0)")
    return 0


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



def cmd_evaluate(args) -> int:
    opts = EvalSettings(points_per_axis=args.points, box=args.box, estimators=args.estimators,
                        checkpoint=args.checkpoint, num_samples=args.samples, seed=args.seed,
                        eq_radius=args.eq_radius, surface=not args.no_surface,
                        surface_samples=args.surface_samples, surface_steps=args.surface_steps)
    result = evaluate_run(args.run, opts, out_dir=args.out, log=lambda *a: print(*a, file=sys.stderr))
    print(format_table(result))
    out = args.out or Path(args.run)
    print(f"wrote {out / 'roa.json'} and {out / 'roa_points.npz'}")
    return 0


def cmd_plot(args) -> int:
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
    paths = plot_run(run, args.out, estimator=args.estimator, log=print, evaluation_dir=args.evaluation)
    if not paths:
        raise ConfigError(
            f"RUN: nothing to plot in {run}: no roa.json and no roa_* rows in metrics.jsonl; "
            f"run `sacla-jax evaluate {run}` first"
        )
    for path in paths:
        print(path)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="sacla-jax",
        description="SACLA: neural Lyapunov functions learned with self-supervised RL (JAX/MJX).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EXAMPLES,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)
    p = sub.add_parser(
        "export",
        help="write actor, NLF and WM parameters of a run",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  sacla-jax export runs/paper\n"
        "  sacla-jax export runs/paper --out model --checkpoint 100000\n",
    )
    p.add_argument("run", type=Path, help="run directory")
    p.add_argument("--out", type=Path, default=None, help="export folder (default RUN/export)")
    p.add_argument("--checkpoint", type=int, default=None, help="step to export (default latest)")
    _merge_parser(sub)
    _register_evaluate(sub)
    _register_plot(sub)
    args = parser.parse_args(argv)
    settings.configure()
    try:
        return args.func(args) if hasattr(args, "func") else _dispatch(args)
    except (ConfigError, RunFileError, RunDirError, settings.SettingsError, FileExistsError) as err:
        print(f"sacla-jax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nsacla-jax {args.command}: interrupted", file=sys.stderr)
        return 130


def _dispatch(args) -> int:
    return {"train": cmd_train, "export": cmd_export, "merge": cmd_merge}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
