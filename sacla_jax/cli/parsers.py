"""The command line's parsers: every subcommand, flag and example. Only the config is
imported here, so `sacla-jax --help` and `--version` answer without loading the rest."""

from __future__ import annotations

import argparse
from pathlib import Path

from sacla_jax.core.config import SWEEPABLE, field_table

EXAMPLES = """examples:
  sacla-jax train --env pendulum                       # SACLA beta=0.5, 1 seed, 200k steps
  sacla-jax train --env pendulum --methods sac,sacla:0.5,sacla:1,polyc:0.5 --seeds 5 \\
                  --steps 200000 --out runs/paper      # the paper's grid, one program
  sacla-jax train --config experiments/configs/pendulum.json --out runs/paper
  sacla-jax train --resume runs/paper                  # continue exactly where it stopped
  sacla-jax evaluate runs/paper                        # ROA three ways -> runs/paper/roa.json
  sacla-jax plot runs/paper                            # figures -> runs/paper/figures/
  sacla-jax export runs/paper                          # actor, NLF, WM -> runs/paper/export
  sacla-jax config --env fetch_reach                   # every config field: type, value, meaning
RUN may be left out of evaluate, plot and export: then it is the run directory under
runs/ trained last. Exit status: 0 done, 130 interrupted (a checkpoint was written),
2 bad input, 1 any other failure (--debug, or SACLA_JAX_DEBUG=1, prints the traceback).
"""

# train's flags that set a config field; given beside --resume they are refused
TRAIN_FIELD_FLAGS = {"env": "--env", "methods": "--methods", "seeds": "--seeds", "seed_offset": "--seed-offset",
                     "total_steps": "--steps", "sweep": "--sweep"}


def _common() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true",
                        help="print the traceback of an unexpected error (also SACLA_JAX_DEBUG=1)")
    return common


def _fields_epilog() -> str:
    rows = field_table()
    width = max(len(name) for name, *_ in rows)
    lines = [f"  {name:<{width}}  {value:<14} {meaning}" for name, _, value, meaning in rows]
    return ("config fields (--set FIELD=VALUE, or a --config file; `sacla-jax config` adds types):\n"
            + "\n".join(lines) + "\n")


def _train(sub) -> None:
    p = sub.add_parser("train", parents=[_common()], help="train methods x seeds in one vmapped program",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog=EXAMPLES.split("sacla-jax evaluate")[0].rstrip() + "\n\n" + _fields_epilog())
    p.add_argument("--env", default=None, help="pendulum or fetch_reach (default pendulum)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="config fields from a JSON or TOML file (e.g. experiments/configs/pendulum.json); "
                   "the flags and --set given beside it win")
    p.add_argument("--methods", default=None,
                   help="comma list of sac, sacla:BETA, polyc:BETA, cert:BETA[:OPTIONS] (default sacla:0.5); "
                   "cert's OPTIONS: no-margin, no-domain, no-cex, true-lie, settle, joined with +")
    p.add_argument("--seeds", type=int, default=None, help="seeds per method (default 1)")
    p.add_argument("--seed-offset", type=int, default=None, help="first seed (default 0)")
    p.add_argument("--steps", type=int, default=None, help="env steps per run (default: the env's preset)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/ENV-METHODS)")
    p.add_argument("--resume", type=Path, default=None, metavar="RUN", help="continue RUN exactly")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="set a config field (listed below), e.g. --set nlf_lr=1e-3 --set lie_samples=8")
    p.add_argument("--sweep", action="append", default=[], metavar="FIELD=V1,V2,...",
                   help=f"a hyperparameter grid in the same program over {', '.join(SWEEPABLE)}, e.g. "
                   "--sweep nlf_lr=1e-4,1e-3 --sweep tau=0.005,0.02")
    p.add_argument("--no-progress", action="store_true", help="no progress display")
    p.add_argument("--progress-interval", type=float, default=2.0, metavar="S",
                   help="seconds between progress lines when the output is not a terminal (default 2)")
    p.add_argument("--tensorboard", action="store_true", help="also write TensorBoard event files (RUN/tensorboard/)")


def _config(sub) -> None:
    p = sub.add_parser("config", parents=[_common()], help="list every config field with its type, value and meaning",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  sacla-jax config\n  sacla-jax config --env fetch_reach --json\n")
    p.add_argument("--env", default=None, help="show that env's preset values (default: the defaults)")
    p.add_argument("--json", action="store_true", help="the values as JSON: a --config file to start from")


def _export(sub) -> None:
    p = sub.add_parser("export", parents=[_common()], help="write actor, NLF and WM parameters of a run",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  sacla-jax export runs/paper\n"
                       "  sacla-jax export runs/paper --out model --checkpoint 100000\n")
    p.add_argument("run", type=Path, nargs="?", help="run directory (default: the one trained last under runs/)")
    p.add_argument("--out", type=Path, default=None, help="export folder (default RUN/export)")
    p.add_argument("--checkpoint", type=int, default=None, help="step to export (default latest)")


MERGE_HELP = """Join the small result files of run directories trained as separate programs (a
grid split by method or by seed over several jobs, or sweeps from several machines) into
one run directory, which `sacla-jax plot` and `python -m experiments.paper --report-only`
read as a single one. Every config field but `methods`, `seeds` and `seed_offset` must
agree; together the inputs must hold every method with every seed of one contiguous range,
no (method, seed) twice; evaluated inputs must share the evaluation settings and test
points. Joined: config.json (methods in the order the inputs first name them, the union of
the seeds), runs.json, metrics.jsonl, roa.json and roa_points.npz with every run at its
index in that grid (method means re-summarized over the seeds; each method's value surface
from its first run), summary.json (wall times summed; only when every input has one);
merged_from.json records the inputs. Checkpoints are NOT merged (too large): evaluate,
resume or export the inputs.

Every run is exactly as its part trained it. On a CPU with the default runs_block (1) and
the same CPU thread count (one machine, one device per core), that is bit for bit what one
program would train, however the grid was split and on however many devices. Parts from
accelerators (runs_block 0 there), other machines or another runs_block are the same seeds
under other rounding: statistically equivalent runs, not the same numbers
(docs/reliability.md, "What a run depends on").
"""


def _merge(sub) -> None:
    p = sub.add_parser("merge", parents=[_common()],
                       help="join run directories trained as separate programs (result files only)",
                       description=MERGE_HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n"
                       "  sacla-jax merge runs/paper runs/paper-sac_sacla0.5 runs/paper-sacla1_polyc0.5\n"
                       "  sacla-jax merge runs/fetch5 runs/fetch_seeds01 runs/fetch_seeds234"
                       "   # --seeds 2, then --seeds 3 --seed-offset 2\n")
    p.add_argument("out", type=Path, metavar="OUT", help="merged run directory (new, or empty)")
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="run directories, 2 or more, in method order")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")


def _evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate", parents=[_common()], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="ROA %% of every run by WM samples, WM mean and the true simulator -> RUN/roa.json",
        epilog="examples:\n  sacla-jax evaluate runs/paper\n"
        "  sacla-jax evaluate runs/paper --points 101 --box 1.0 --estimators wm_mean,true --checkpoint 100000\n"
        "  sacla-jax evaluate runs/paper --eq-radius 1e-3 --out runs/paper/eval_eq1mm   # keeps RUN/roa.json\n"
        "  sacla-jax evaluate runs/paper --stability      # + the true basin and the certified sublevel set\n"
        "  sacla-jax plot runs/paper --evaluation runs/paper/eval_eq1mm\n")
    p.add_argument("run", type=Path, nargs="?",
                   help="run directory, with checkpoints or only the export/ of `sacla-jax export` "
                   "(default: the one trained last under runs/)")
    p.add_argument("--points", type=int, default=None, help="grid points per axis (default: the env's, "
                   "pendulum 71, fetch 17)")
    p.add_argument("--box", type=float, default=None,
                   help="half width of the test box (default 2; fetch also reports the 0.15 goal box)")
    p.add_argument("--estimators", default="wm_sample,wm_mean,true",
                   help="comma list of wm_sample, wm_mean, true (default all three)")
    p.add_argument("--checkpoint", type=int, default=None, metavar="STEP", help="step (default latest)")
    p.add_argument("--samples", type=int, default=None, metavar="K", help="WM draws per point (default lie_samples)")
    p.add_argument("--eq-radius", type=float, default=None, metavar="R",
                   help="sublevel estimate: leave out the points whose state lies within R of the equilibrium "
                   "(default 1e-6, the equilibrium alone; Fetch's goal point settles about 0.3 mm from it)")
    p.add_argument("--seed", type=int, default=0, help="key for the WM draws and the episode (default 0)")
    p.add_argument("--surface-samples", type=int, default=100, help="WM draws per step for Fig. 4")
    p.add_argument("--surface-steps", type=int, default=None, help="episode steps for Fig. 4 (default 100)")
    p.add_argument("--no-surface", action="store_true", help="skip the value-surface episode")
    p.add_argument("--stability", action="store_true",
                   help="also the true basin by closed-loop rollouts and the stability numbers (docs/stability.md; "
                   "about 1.5 CPU-minutes a pendulum run)")
    p.add_argument("--horizon", type=int, default=None, metavar="T",
                   help="with --stability: rollout steps T (default the env's: pendulum 1000, fetch 50)")
    p.add_argument("--no-certificate", dest="certificate", action="store_false",
                   help="with --stability: skip the certified sublevel set (the rollouts only)")
    p.add_argument("--cert-cells", type=int, default=None, metavar="N",
                   help="the certificate's refinement budget in cells (default 600000; the level stays sound "
                   "when it is spent, only lower)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="write roa.json and roa_points.npz into DIR (created) instead of RUN, so an evaluation "
                   "with other settings leaves RUN's own in place (default RUN, whose earlier one it replaces)")


def _plot(sub) -> None:
    q = sub.add_parser("plot", parents=[_common()], help="draw the paper's figures from RUN/roa.json -> RUN/figures/",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  sacla-jax plot runs/paper\n"
                       "  sacla-jax plot runs/paper --out figs --estimator wm_mean\n")
    q.add_argument("run", type=Path, nargs="?",
                   help="run directory, evaluated first (default: the one trained last under runs/)")
    q.add_argument("--evaluation", type=Path, default=None, metavar="DIR",
                   help="the folder of `sacla-jax evaluate RUN --out DIR` to draw from (default RUN); the "
                   "training curves still come from RUN/metrics.jsonl")
    q.add_argument("--out", type=Path, default=None,
                   help="figure folder (default EVALUATION/figures, so RUN/figures without --evaluation)")
    q.add_argument("--estimator", default="wm_sample", help="estimator that colours Fig. 1 and 2 (default wm_sample)")


def build_parser(version: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sacla-jax", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EXAMPLES,
        description="SACLA: neural Lyapunov functions learned with self-supervised RL, in JAX on MuJoCo-MJX.")
    parser.add_argument("--version", action="version", version=f"sacla-jax {version}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_train, _evaluate, _plot, _export, _merge, _config):
        add(sub)
    return parser
