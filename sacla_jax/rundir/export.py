"""Export trained models (actor, NLF, WM of every run) and load them back as callables."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

import envs
from sacla_jax.core.config import Config, run_hyperparams
from sacla_jax.core.networks import deterministic_action
from sacla_jax.core.trainer import make_train, run_keys
from sacla_jax.core.update import make_networks
from sacla_jax.rundir.checkpoint import CheckpointError, hyperparams_fill, restore_state
from sacla_jax.rundir.files import read_json, write_json_atomic
from sacla_jax.rundir.layout import merged_note


def _run_config(run_dir: Path) -> Config:
    """The config of a run directory that can hold trained parameters (not a merge's output)."""
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise CheckpointError(f"{run_dir}: no config.json, so it is not a run directory")
    if merged_note(run_dir):  # before building the trainer: say why there is no checkpoint
        raise CheckpointError(merged_note(run_dir))
    return Config.from_dict(read_json(config_path, CheckpointError))


def load_run_state(run_dir: Path, step: int | None = None):
    """(config, trainer, TrainState, step) of a run directory's checkpoint."""
    run_dir = Path(run_dir)
    config = _run_config(run_dir)
    trainer = make_train(config)
    like = jax.eval_shape(lambda: trainer.init(run_keys(config)))
    state, step = restore_state(run_dir / "checkpoints", like, step, num_runs=config.num_runs,
                                fill=hyperparams_fill(run_hyperparams(config)))
    return config, trainer, state, step


class ModelParams(NamedTuple):
    """The parameters evaluation reads (learner.Params has these fields and more)."""

    actor: dict
    nlf: dict
    wm: dict


def load_run_params(run_dir: Path, step: int | None = None):
    """(config, trainer, params, step) for evaluating a run directory: from its checkpoints,
    or, where it has none, from its export/ (a run trained on another machine and brought
    back with `sacla-jax export`, without the checkpoints' replay buffers)."""
    run_dir = Path(run_dir)
    export_dir = run_dir / "export"
    if (run_dir / "checkpoints").is_dir() or not (export_dir / "export.json").is_file():
        config, trainer, state, step = load_run_state(run_dir, step)
        # the state is padded to the mesh (trainer.num_padded); results hold the real runs only
        params = jax.tree_util.tree_map(lambda x: x[: config.num_runs], state.runs.learner.params)
        return config, trainer, params, step
    config = _run_config(run_dir)
    exported, _, tree, exported_step = read_export(export_dir)
    if exported != config:
        raise CheckpointError(f"{export_dir}: its config.json is not {run_dir / 'config.json'}; another run's export")
    if step is not None and step != exported_step:
        raise CheckpointError(f"{run_dir}: no checkpoint at step {step}; its export/ holds step {exported_step}")
    params = ModelParams(**{name: jax.tree_util.tree_map(jnp.asarray, tree[name]) for name in ModelParams._fields})
    return config, make_train(config), params, exported_step


def read_export(path: Path) -> tuple[Config, list[dict], dict, int]:
    """(config, runs, parameter tree with a leading runs axis, step) of an export folder."""
    path = Path(path)
    for name in ("config.json", "runs.json", "export.json", "params"):
        if not (path / name).exists():
            raise CheckpointError(f"{path}: missing {name}; not a sacla-jax export (sacla-jax export RUN)")
    try:
        config = Config.from_dict(json.loads((path / "config.json").read_text()))
        runs = json.loads((path / "runs.json").read_text())
        step = int(json.loads((path / "export.json").read_text())["step"])
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: unreadable export metadata: {err}") from None
    try:
        with ocp.StandardCheckpointer() as ckpt:
            tree = ckpt.restore((path / "params").absolute())
    except Exception as err:
        raise CheckpointError(f"{path / 'params'} is unreadable: {err}") from None
    # host copies (numpy), see checkpoint.py
    return config, runs, jax.tree_util.tree_map(np.asarray, tree), step


def export_run(run_dir: Path, out: Path | None = None, step: int | None = None) -> Path:
    """Write actor, NLF and WM parameters of every run, with the config, to `out`."""
    out = Path(out) if out is not None else Path(run_dir) / "export"
    if out.exists():  # before restoring the state (the replay buffers: about 1 GB for Fetch)
        raise FileExistsError(f"{out} exists; remove it or choose another --out")
    config, _, state, step = load_run_state(run_dir, step)
    params = state.runs.learner.params
    # the mesh's padding runs are not runs: export exactly config.num_runs of them
    tree = jax.tree_util.tree_map(
        lambda x: x[: config.num_runs], {"actor": params.actor, "nlf": params.nlf, "wm": params.wm}
    )
    if out.exists():  # again: another export may have finished during the restore
        raise FileExistsError(f"{out} exists; remove it or choose another --out")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save((tmp / "params").absolute(), tree)
    write_json_atomic(tmp / "config.json", config.to_dict())
    write_json_atomic(tmp / "runs.json", config.runs())
    write_json_atomic(tmp / "export.json", {"step": step, "format": 1})
    tmp.rename(out)  # complete or absent, never half-written
    return out


class Model(NamedTuple):
    """Callables for one exported run: policy(obs), V(obs), wm(obs, act) -> (mean, std)."""

    config: Config
    run: dict
    policy: object
    V: object
    wm: object


def load(path: Path, run: int = 0) -> Model:
    """Load an export (or a run directory's export/) and bind run `run`'s parameters."""
    path = Path(path)
    if (path / "export").is_dir() and not (path / "export.json").is_file():
        path = path / "export"
    config, runs, tree, _ = read_export(path)
    if not 0 <= run < len(runs):
        raise ValueError(f"run: {run} out of range; this export holds runs 0..{len(runs) - 1}")
    env = envs.make(config.env)
    nets = make_networks(config, env.observation_size, env.action_size)
    pick = jax.tree_util.tree_map(lambda x: jnp.asarray(x[run]), tree)

    @jax.jit
    def policy(obs):
        return deterministic_action(nets.actor.apply(pick["actor"], obs))

    @jax.jit
    def value(obs):
        return nets.nlf.apply(pick["nlf"], obs, env.equilibrium(obs))

    @jax.jit
    def world_model(obs, action):
        mean, log_std = nets.wm.apply(pick["wm"], obs, action)
        return mean, jnp.exp(log_std)

    return Model(config, runs[run], policy, value, world_model)
