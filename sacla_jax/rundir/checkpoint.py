"""Orbax checkpoints of the FULL training state, and exported models.

The state pytree is stored as a flat {key path: array} dict, so it reads back into the
exact structure built by `make_train(config).init`, and a checkpoint of another env or
other network sizes fails with a message that names the first mismatching entry.
Zero-size leaves (MJX keeps some) are not stored; orbax refuses them, and their shape is
all there is to restore. With `num_runs`, leaves under `.runs` (leading runs axis) are
stored without the padding that the device mesh added, and padded again on restore for
the mesh in use: 5 runs trained on 2 devices (padded to 6) reload on 1 device or 4.
Orbax writes each step to a temporary folder and renames it
when complete, so a killed process never leaves a half-written checkpoint behind.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from sacla_jax.rundir.files import RunFileError

logging.getLogger("absl").setLevel(logging.ERROR)


class CheckpointError(RunFileError):
    """A checkpoint is missing, corrupt or does not match the configuration."""


def _flat(tree) -> dict[str, jax.Array]:
    return {jax.tree_util.keystr(path): leaf for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def _manager(directory: Path, max_to_keep: int | None = 3) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(
        directory.absolute(), options=options, item_handlers=ocp.StandardCheckpointHandler()
    )


RUNS_PREFIX = ".runs"  # TrainState.runs: every leaf below it has a leading runs axis


def _is_runs_leaf(key: str, num_runs: int | None) -> bool:
    return num_runs is not None and key.startswith(RUNS_PREFIX)


def _stored(state, num_runs: int | None) -> dict[str, np.ndarray]:
    """The entries a checkpoint holds: host copies of every non-empty leaf (own memory: the
    next chunk donates, and so reuses, the state's buffers while a write may still run),
    the runs axis without the mesh's padding when `num_runs` is given."""
    return {
        k: np.array(v[:num_runs] if _is_runs_leaf(k, num_runs) and v.shape[0] != num_runs else v, copy=True)
        for k, v in _flat(state).items() if np.size(v) > 0
    }


def save_state(directory: Path, step: int, state, max_to_keep: int | None = 3, num_runs: int | None = None) -> None:
    """Save `state` as checkpoint `step` under `directory`, blocking until it is written."""
    with Checkpointer(directory, num_runs, max_to_keep) as ckpt:
        ckpt.save(step, state)


class Checkpointer:
    """One orbax CheckpointManager for a run's checkpoints/, kept open for the whole run.

    save() copies the state to host memory and returns; orbax writes the files in the
    background (into a temporary folder renamed when complete, so a kill mid-write leaves
    the earlier checkpoints as they were) while training goes on. `on_written` runs as soon
    as that save's files are complete, on a thread of its own. At most one save is in
    flight: the next save() waits for it. close() (or leaving the `with`) waits for the
    last one, and raises what a background write raised."""

    def __init__(self, directory: Path, num_runs: int | None = None, max_to_keep: int | None = 3):
        self.num_runs = num_runs
        self._mngr = _manager(Path(directory), max_to_keep)
        self._finisher: threading.Thread | None = None
        self._error: BaseException | None = None

    def save(self, step: int, state, on_written=None) -> None:
        self.wait()
        self._mngr.save(step, args=ocp.args.StandardSave(_stored(state, self.num_runs)), force=True)
        self._finisher = threading.Thread(target=self._finish, args=(on_written,), daemon=True)
        self._finisher.start()

    def _finish(self, on_written) -> None:
        try:
            self._mngr.wait_until_finished()
            if on_written is not None:
                on_written()
        except BaseException as err:  # noqa: BLE001  (re-raised by wait() in the training thread)
            self._error = err

    def wait(self) -> None:
        if self._finisher is not None:
            self._finisher.join()
            self._finisher = None
        error, self._error = self._error, None
        if error is not None:
            raise CheckpointError(f"writing a checkpoint failed: {error}") from error

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self._mngr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def latest_step(directory: Path) -> int | None:
    directory = Path(directory)
    if not directory.is_dir():
        return None
    with _manager(directory) as mngr:
        return mngr.latest_step()


def restore_state(directory: Path, like, step: int | None = None, num_runs: int | None = None,
                  fill: dict | None = None):
    """Restore a checkpoint into the structure of `like` (a state or its eval_shape).
    With `num_runs`, the runs axis is read as stored (padded or not: checkpoints written
    before padding was stripped keep it), cut to `num_runs` and padded like `like` by
    repeating the last run, which is exactly what a padding run computes. `fill` gives the
    values of entries a checkpoint may lack ({key path: array}, e.g. per-run hyperparameters
    a newer version adds, which the config determines); any other missing entry is an error."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"no checkpoint folder at {directory}")
    with _manager(directory) as mngr:
        step = mngr.latest_step() if step is None else step
        if step is None or step not in mngr.all_steps():
            raise CheckpointError(f"no checkpoint{'' if step is None else f' {step}'} in {directory}")
        target = _flat(like)
        # Restored onto one local device whatever the saving topology was (a run trained
        # on 2 CPU devices or 8 GPUs reloads on 1); the caller re-shards for its own mesh.
        one_device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        stored_like = {
            k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=one_device)
            for k, v in target.items() if np.size(v) > 0
        }
        meta = _read_metadata(mngr, step, directory)
        filled = {k: v for k, v in (fill or {}).items() if k in stored_like and k not in meta}
        stored_like = {k: v for k, v in stored_like.items() if k not in filled}
        stored_like = _stored_runs_shapes(meta, stored_like, num_runs)
        _check_metadata(meta, stored_like, directory / str(step))
        try:
            restored = mngr.restore(step, args=ocp.args.StandardRestore(stored_like))
        except Exception as err:  # orbax raises many types; name the file instead
            raise CheckpointError(f"checkpoint {directory / str(step)} is unreadable: {err}") from None
    # Host copies (numpy): independent of how orbax placed its arrays. Eager indexing of
    # orbax-restored jax arrays aborted inside XLA's CPU gather in the full test suite.
    restored = {**restored, **{k: np.asarray(v) for k, v in filled.items()}}
    leaves = [
        _fit_runs(np.array(restored[k]), v.shape[0], num_runs) if _is_runs_leaf(k, num_runs) and k in restored
        else np.array(restored[k]) if k in restored else np.zeros(v.shape, v.dtype)
        for k, v in target.items()
    ]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), leaves), step


def hyperparams_fill(hp) -> dict:
    """`restore_state`'s fill for a TrainState's per-run hyperparameters (`hp` as the state
    holds them, runs axis first): a checkpoint of an older version without a field gets the
    config's value, which is what the run trained with."""
    return {f"{RUNS_PREFIX}.hp{jax.tree_util.keystr(path)}": np.asarray(leaf)
            for path, leaf in jax.tree_util.tree_leaves_with_path(hp)}


def _read_metadata(mngr, step, directory: Path) -> dict:
    try:
        meta = mngr.item_metadata(step)
    except Exception as err:
        raise CheckpointError(f"checkpoint {directory / str(step)} is unreadable: {err}") from None
    if meta is None:
        raise CheckpointError(f"checkpoint {directory / str(step)} has no metadata (corrupt?)")
    return dict(meta)


def _stored_runs_shapes(meta: dict, expected: dict, num_runs: int | None) -> dict:
    """`expected` with each runs leaf's leading size as stored, when that holds all runs."""
    if num_runs is None:
        return expected
    out = dict(expected)
    for key, want in expected.items():
        have = tuple(getattr(meta.get(key), "shape", ()) or ())
        if _is_runs_leaf(key, num_runs) and have and have[0] >= num_runs and have[1:] == tuple(want.shape[1:]):
            out[key] = jax.ShapeDtypeStruct(have, want.dtype, sharding=want.sharding)
    return out


def _fit_runs(array: np.ndarray, num_padded: int, num_runs: int) -> np.ndarray:
    """The first `num_runs` runs, padded to `num_padded` by repeating the last one."""
    real = array[:num_runs]
    extra = num_padded - num_runs
    return real if extra == 0 else np.concatenate([real, np.repeat(real[-1:], extra, axis=0)])


def _check_metadata(meta: dict, expected: dict, where: Path) -> None:
    missing = sorted(set(expected) - set(meta))
    extra = sorted(set(meta) - set(expected))
    if missing or extra:
        name = (missing or extra)[0]
        raise CheckpointError(
            f"checkpoint {where} does not match this configuration: entry {name} is "
            f"{'missing' if missing else 'unexpected'} (another env or network layout?)"
        )
    for key, want in expected.items():
        have = tuple(getattr(meta[key], "shape", ()))
        if have != tuple(want.shape):
            raise CheckpointError(
                f"checkpoint {where} does not match this configuration: {key} has "
                f"shape {have}, expected {tuple(want.shape)} (other sizes, runs or buffer?)"
            )
