"""`sacla-jax evaluate`, `plot` and `export`."""

from __future__ import annotations

import sys
from pathlib import Path

from sacla_jax.core.config import ConfigError
from sacla_jax.eval.roa import ESTIMATORS
from sacla_jax.evaluate import EvalSettings, check_evaluation_of, evaluate_run, format_table
from sacla_jax.plots import plot_run
from sacla_jax.rundir.export import export_run
from sacla_jax.rundir.layout import latest_run


def _run_or_latest(args) -> Path:
    """RUN as given, or the run directory under runs/ trained last (said on stderr)."""
    if args.run is not None:
        return Path(args.run)
    run = latest_run(Path("runs"))
    if run is None:
        raise ConfigError("RUN: none given and no run directory under runs/; train one first "
                          "(sacla-jax train, make train) or name it")
    print(f"RUN not given: using {run}, the run directory under runs/ trained last", file=sys.stderr)
    return run


def cmd_evaluate(args) -> int:
    run = _run_or_latest(args)
    opts = EvalSettings(points_per_axis=args.points, box=args.box, estimators=args.estimators,
                        checkpoint=args.checkpoint, num_samples=args.samples, seed=args.seed,
                        eq_radius=args.eq_radius, surface=not args.no_surface,
                        surface_samples=args.surface_samples, surface_steps=args.surface_steps,
                        stability=args.stability, horizon=args.horizon,
                        certificate=args.certificate, cert_cells=args.cert_cells)
    result = evaluate_run(run, opts, out_dir=args.out, log=lambda *a: print(*a, file=sys.stderr))
    print(format_table(result))
    out = args.out or run
    print(f"wrote {out / 'roa.json'} and {out / 'roa_points.npz'}; next: sacla-jax plot {run}"
          + (f" --evaluation {args.out}" if args.out else ""))
    return 0


def cmd_plot(args) -> int:
    run = _run_or_latest(args)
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
        raise ConfigError(f"RUN: nothing to plot in {run}: no roa.json and no roa_* rows in metrics.jsonl; "
                          f"run `sacla-jax evaluate {run}` first")
    for path in paths:
        print(path)
    return 0


def cmd_export(args) -> int:
    run = _run_or_latest(args)
    out = export_run(run, args.out, args.checkpoint)
    print(f"exported {run} to {out}; load it with sacla_jax.load({str(out)!r}, run=0)")
    return 0
