"""Learning: SAC alone reaches a mean episode return of 950 on pendulum within 20k steps
for at least 2 of 3 seeds, with float32 SAC networks and with bfloat16 ones (sac_dtype)
(slow: about 7-9 minutes each on 2 CPU cores; `make test-slow`)."""

import json

import numpy as np
import pytest

from sacla_jax.config import preset
from sacla_jax.run import train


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
