"""Do two XLA settings train bit for bit alike? Each process trains the bench config from
the same keys and saves its final training state; `--compare` checks two such files.

  XLA_FLAGS=--xla_gpu_command_buffer_scheduling_mode=LHS python -m experiments.same_results --out a.npz
  python -m experiments.same_results --out b.npz       # the trainer's own options
  python -m experiments.same_results --compare a.npz b.npz

For the CONCURRENT command-buffer scheduling the trainer uses on a GPU (sacla_jax/settings.py):
the kernels are the same, only their order in the graph changes, so the states must be equal.
Add --xla_gpu_autotune_level=0 to both processes' XLA_FLAGS: otherwise each compilation's
GEMM autotuning may choose other algorithms, and even two LHS processes differ (measured on
an H100: LHS vs LHS differ; with autotune level 0, LHS vs CONCURRENT are bitwise equal).
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

import sacla_jax
from sacla_jax.bench import bench_config
from sacla_jax.core.trainer import make_train, run_keys


def train_state_arrays(num_runs: int, steps: int, chunk: int) -> dict[str, np.ndarray]:
    config = bench_config("pendulum", num_runs, chunk, max(1, steps // chunk))
    trainer = make_train(config)
    state = trainer.init(run_keys(config))
    for _ in range(max(1, steps // chunk)):
        state, _ = trainer.run_chunk(state, chunk)
    leaves = jax.tree_util.tree_leaves_with_path(jax.device_get(state))
    return {jax.tree_util.keystr(path): np.asarray(x) for path, x in leaves}


def differences(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> list[str]:
    """The leaves that are not bitwise equal (or missing on one side), with their largest gap."""
    out = [f"{name}: only in one file" for name in sorted(set(a) ^ set(b))]
    for name in sorted(set(a) & set(b)):
        x, y = a[name], b[name]
        if x.shape != y.shape or x.dtype != y.dtype:
            out.append(f"{name}: {x.dtype}{list(x.shape)} against {y.dtype}{list(y.shape)}")
        elif not np.array_equal(x, y, equal_nan=True):
            gap = np.nanmax(np.abs(x.astype(np.float64) - y.astype(np.float64)))
            out.append(f"{name}: differs, largest gap {gap:.3g}")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--steps", type=int, default=400, help="training steps (past learning_starts = 100)")
    parser.add_argument("--chunk", type=int, default=200)
    parser.add_argument("--precision", default="default", choices=("default", "high", "highest"))
    parser.add_argument("--out", help="write the final state's arrays here (.npz)")
    parser.add_argument("--compare", nargs=2, metavar="NPZ", help="compare two saved states")
    args = parser.parse_args(argv)
    sacla_jax.configure(compile_cache=False)
    if args.compare:
        a, b = (dict(np.load(p)) for p in args.compare)
        diffs = differences(a, b)
        print("\n".join(diffs) if diffs else f"bitwise equal: {len(a)} arrays")
        return 1 if diffs else 0
    jax.config.update("jax_default_matmul_precision", args.precision)
    np.savez(args.out, **train_state_arrays(args.runs, args.steps, args.chunk))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
