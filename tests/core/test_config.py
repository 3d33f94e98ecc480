"""Config: presets, serialisation, and hyperparameter sweeps as per-run pytree leaves."""

import json

import numpy as np
import pytest

from sacla_jax.core.config import Config, ConfigError, preset, run_hyperparams


def test_sweep_is_a_grid_of_runs_with_per_run_leaves():
    config = preset(
        "pendulum", methods=("sac", "sacla:0.5"), seeds=2, sweep=(("nlf_lr", (1e-4, 1e-3)), ("tau", (0.005, 0.02)))
    )
    rows = config.runs()
    assert config.num_runs == len(rows) == 2 * 4 * 2
    assert rows[0]["method"] == "sac nlf_lr=0.0001 tau=0.005"
    assert rows[-1]["method"] == "sacla:0.5 nlf_lr=0.001 tau=0.02"
    hp = run_hyperparams(config)
    for r, row in enumerate(rows):
        assert hp.nlf_lr[r] == pytest.approx(row["nlf_lr"]) and hp.tau[r] == pytest.approx(row["tau"])
        assert hp.w_L[r] == (0.5 if row["method"].startswith("sacla") else 0.0)
    np.testing.assert_allclose(hp.critic_lr, config.critic_lr)  # not swept: the config value
    assert Config.from_dict(json.loads(config.to_json())) == config


@pytest.mark.parametrize(
    "sweep, message",
    [
        ((("beta", (0.1,)),), "'beta' cannot be swept"),
        ((("tau", (0.0,)),), "sweep tau: must lie in"),
        ((("nlf_lr", ()),), "has no values"),
        ((("nlf_lr", (1e-3,)), ("nlf_lr", (1e-4,))), "given twice"),
        ("nlf_lr=1e-3", "sweep: need"),
    ],
)
def test_bad_sweeps_name_the_field(sweep, message):
    with pytest.raises(ConfigError, match=message):
        preset("pendulum", sweep=sweep)


def test_presets():
    assert preset("pendulum").total_steps == 200_000
    assert preset("fetch_reach").total_steps == 320_000
    assert preset("pendulum", total_steps=1000).buffer_capacity == 1000
