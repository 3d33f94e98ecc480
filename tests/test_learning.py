"""Learning: SAC alone reaches a mean episode return of 950 on pendulum within 20k steps
for at least 2 of 3 seeds, with float32 SAC networks and with bfloat16 ones (sac_dtype)
(slow: about 7-9 minutes each on 2 CPU cores; `make test-slow`); SACLA(0.5) learns its NLF
and WM inside the trainer and still balances the pole (about 3 minutes)."""

import json

import numpy as np
import pytest

from sacla_jax.core.config import preset
from sacla_jax.train import train


@pytest.mark.slow
@pytest.mark.parametrize("sac_dtype", ["float32", "bfloat16"])
def test_sac_solves_pendulum_within_20k_steps(tmp_path, sac_dtype):
    config = preset(
        "pendulum",
        sac_dtype=sac_dtype,
        methods=("sac",),
        seeds=3,
        total_steps=20_000,
        log_every=1_000,
        checkpoint_every=20_000,
        eval_every=20_000,
    )
    train(config, tmp_path / "sac", progress=False, log=lambda *a: None)
    rows = [json.loads(line) for line in (tmp_path / "sac" / "metrics.jsonl").read_text().splitlines()]
    best = {}
    for row in rows:
        # mean return of the episodes that finished in the last 3 log intervals, per seed
        best.setdefault(row["seed"], []).append(row["episode_return"])
    solved = [np.mean(returns[-3:]) >= 950 for returns in best.values()]
    assert sum(solved) >= 2, {seed: returns[-5:] for seed, returns in best.items()}


def _rows_by_seed(path):
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    by_seed = {}
    for row in rows:
        by_seed.setdefault(row["seed"], []).append(row)
    return by_seed


@pytest.mark.slow
def test_sacla_learns_its_nlf_and_wm_and_balances_the_pole(tmp_path):
    # Session 22, 2 seeds: NLF loss 0.0101 -> 0.0007 and 0.0036 -> 0.0005 from 1k to 20k
    # steps, WM NLL -5.7 -> -17.6 and -5.5 -> -17.8, returns 1000 over the last 3k steps.
    config = preset("pendulum", methods=("sacla:0.5",), seeds=2, total_steps=20_000, log_every=1_000,
                    checkpoint_every=20_000, eval_every=20_000, eval_estimators=())
    train(config, tmp_path / "sacla", progress=False, log=lambda *a: None)
    by_seed = _rows_by_seed(tmp_path / "sacla" / "metrics.jsonl")
    for seed, rows in by_seed.items():
        first, last = rows[0], rows[-1]
        assert (first["step"], last["step"]) == (1_000, 20_000)
        assert last["nlf_loss"] < 0.3 * first["nlf_loss"], (seed, first["nlf_loss"], last["nlf_loss"])
        assert last["wm_loss"] < first["wm_loss"] - 5.0, (seed, first["wm_loss"], last["wm_loss"])
    solved = [np.mean([r["episode_return"] for r in rows[-3:]]) >= 950 for rows in by_seed.values()]
    assert any(solved), {seed: [r["episode_return"] for r in rows[-5:]] for seed, rows in by_seed.items()}
