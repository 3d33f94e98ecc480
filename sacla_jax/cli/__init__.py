"""`sacla-jax COMMAND` (also `python -m sacla_jax`): train, evaluate, plot, export, merge,
config. Exit status: 0 done, 130 interrupted (the run checkpointed first), 2 bad input
(the message names the flag, field or file), 1 any other failure, in one line; --debug
or SACLA_JAX_DEBUG=1 adds the traceback."""

from __future__ import annotations

import os
import sys
import traceback

from sacla_jax import settings
from sacla_jax.cli.parsers import build_parser
from sacla_jax.core.config import ConfigError
from sacla_jax.version import __version__

INTERRUPTED = 130


def _commands():
    # The command modules load JAX, Flax, orbax and the envs: imported for the command that
    # runs, so that --help and --version answer at once.
    from sacla_jax.cli import evaluate_cmd, merge_cmd, train_cmd

    return {"train": train_cmd.cmd_train, "config": train_cmd.cmd_config, "evaluate": evaluate_cmd.cmd_evaluate,
            "plot": evaluate_cmd.cmd_plot, "export": evaluate_cmd.cmd_export, "merge": merge_cmd.cmd_merge}


def _bad_input_errors() -> tuple[type[Exception], ...]:
    from sacla_jax.rundir.files import RunFileError
    from sacla_jax.rundir.layout import RunDirError

    return ConfigError, RunFileError, RunDirError, settings.SettingsError, FileExistsError


def main(argv: list[str] | None = None) -> int:
    args = build_parser(__version__).parse_args(argv)
    debug = args.debug or os.environ.get("SACLA_JAX_DEBUG", "").strip() not in ("", "0", "false")
    name = f"sacla-jax {args.command}"
    try:
        settings.configure()
        return _commands()[args.command](args)
    except KeyboardInterrupt:  # a second Ctrl-C, or one outside training's own handler
        print(f"\n{name}: interrupted", file=sys.stderr)
        return INTERRUPTED
    except Exception as err:  # noqa: BLE001  (every error becomes one line and an exit status)
        if debug:
            traceback.print_exc()
        if isinstance(err, _bad_input_errors()):
            print(f"{name}: error: {err}", file=sys.stderr)
            return 2
        hint = "" if debug else " (--debug for the traceback)"
        print(f"{name}: failed: {type(err).__name__}: {err}{hint}", file=sys.stderr)
        return 1
