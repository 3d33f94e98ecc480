"""Command line: `sacla-jax train | export | evaluate | plot | merge` (also `python -m sacla_jax`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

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
    import json

    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        try:
            return float(text)
        except ValueError:
            return text
    return tuple(value) if isinstance(value, list) else value


def cmd_train(args) -> int:
    from sacla_jax.config import ConfigError, parse_methods, preset
    from sacla_jax.run import train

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
    from sacla_jax.merge import describe, merge_dirs

    print(describe(merge_dirs(args.out, args.runs, overwrite=args.overwrite)))
    return 0


def cmd_export(args) -> int:
    from sacla_jax.export import export_run

    out = export_run(args.run, args.out, args.checkpoint)
    print(f"exported {args.run} to {out}; load it with sacla_jax.load({str(out)!r}, run=0)")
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
    _add_optional_commands(sub)
    args = parser.parse_args(argv)
    from sacla_jax.checkpoint import CheckpointError
    from sacla_jax.config import ConfigError
    from sacla_jax.run import RunDirError

    try:
        return args.func(args) if hasattr(args, "func") else _dispatch(args)
    except (ConfigError, CheckpointError, RunDirError, FileExistsError) as err:
        print(f"sacla-jax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nsacla-jax {args.command}: interrupted", file=sys.stderr)
        return 130


def _dispatch(args) -> int:
    return {"train": cmd_train, "export": cmd_export, "merge": cmd_merge}[args.command](args)


def _add_optional_commands(sub) -> None:
    """evaluate / plot live in their own modules; registered when present."""
    try:
        from sacla_jax import evaluate_cli
    except ImportError:
        return
    evaluate_cli.register(sub)


if __name__ == "__main__":
    sys.exit(main())
