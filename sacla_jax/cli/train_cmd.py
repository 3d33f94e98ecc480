"""`sacla-jax train` and `sacla-jax config`."""

from __future__ import annotations

import json
from pathlib import Path

from sacla_jax.cli.parsers import TRAIN_FIELD_FLAGS
from sacla_jax.core.config import PRESETS, Config, ConfigError, field_table, parse_methods, preset, read_config_file
from sacla_jax.train import TrainOptions, train

INTERRUPTED = 130


def parse_value(text: str):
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


def _set_fields(items: list[str]) -> dict:
    overrides = {}
    for item in items:
        field, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE")
        field = field.strip()
        if field in TRAIN_FIELD_FLAGS:  # the flag's value (or its default) would silently win
            raise ConfigError(f"{field}: set it with {TRAIN_FIELD_FLAGS[field]}, not --set")
        overrides[field] = parse_value(value)
    return overrides


def _sweep(items: list[str]) -> tuple:
    sweep = []
    for item in items:
        field, sep, values = item.partition("=")
        if not sep:
            raise ConfigError(f"sweep: {item!r}: expected FIELD=V1,V2,...")
        try:
            sweep.append((field.strip(), tuple(float(v) for v in values.split(",") if v.strip())))
        except ValueError:
            raise ConfigError(f"sweep: {item!r}: values must be numbers, e.g. nlf_lr=1e-4,1e-3") from None
    return tuple(sweep)


def config_from_args(args) -> Config:
    """The env's preset, then the --config file, then the flags, then --set: each later one wins."""
    fields = read_config_file(args.config) if args.config is not None else {}
    flags = {"methods": args.methods and tuple(m.label for m in parse_methods(args.methods)),
             "seeds": args.seeds, "seed_offset": args.seed_offset, "total_steps": args.steps,
             "sweep": _sweep(args.sweep) or None}
    fields.update({k: v for k, v in flags.items() if v is not None})
    fields.update(_set_fields(args.set))
    env = args.env or fields.pop("env", None) or "pendulum"
    fields.pop("env", None)
    return preset(env, **fields)


def _refuse_beside_resume(args) -> None:
    """--resume continues the run with its own config.json: a field flag beside it would be ignored."""
    given = [flag for flag, value in (("--env", args.env), ("--config", args.config), ("--methods", args.methods),
                                      ("--seeds", args.seeds), ("--seed-offset", args.seed_offset),
                                      ("--steps", args.steps), ("--out", args.out)) if value is not None]
    given += [flag for flag, value in (("--set", args.set), ("--sweep", args.sweep), ("--overwrite", args.overwrite))
              if value]
    if given:
        raise ConfigError(f"{given[0]}: cannot be given with --resume, which continues {args.resume} with "
                          "its own config.json; train a new --out to change it")


def _next_steps(out: Path) -> str:
    return (f"next: sacla-jax evaluate {out}   (ROA three ways -> {out / 'roa.json'})\n"
            f"      sacla-jax plot {out}       (figures -> {out / 'figures'})")


def cmd_train(args) -> int:
    options = TrainOptions(progress=not args.no_progress, progress_interval=args.progress_interval,
                           tensorboard=args.tensorboard, summary_table=True)
    if args.progress_interval <= 0:
        raise ConfigError(f"--progress-interval: must be a positive number of seconds, got {args.progress_interval}")
    if args.resume is not None:
        _refuse_beside_resume(args)
        out, summary = args.resume, train(None, args.resume, options, resume=True)
    else:
        config = config_from_args(args)
        methods = "_".join(config.methods).replace(":", "")
        out = args.out or Path("runs") / f"{config.env}-{methods}"
        summary = train(config, out, options, overwrite=args.overwrite)
    if summary.get("interrupted"):
        return INTERRUPTED
    print(_next_steps(Path(out)))
    return 0


def cmd_config(args) -> int:
    if args.env is not None and args.env not in PRESETS:
        raise ConfigError(f"--env: unknown environment {args.env!r}; valid: {', '.join(PRESETS)}")
    config = preset(args.env) if args.env else Config()
    if args.json:
        print(config.to_json())
        return 0
    rows = field_table(config)
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    print(f"{'field':<{widths[0]}}  {'type':<{widths[1]}}  {'value':<{widths[2]}}  meaning")
    for name, kind, value, meaning in rows:
        print(f"{name:<{widths[0]}}  {kind:<{widths[1]}}  {value:<{widths[2]}}  {meaning}")
    return 0
