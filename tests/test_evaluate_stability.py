"""`evaluate --stability`: the basin rollouts, the certificate and the stab_* numbers in
roa.json, checked against the per-point arrays the same evaluation writes."""

import json

import numpy as np
import pytest

from sacla_jax.core.config import ConfigError
from sacla_jax.evaluate import EvalSettings, evaluate_run

SMALL = dict(points_per_axis=7, estimators=("true",), num_samples=2, surface=False,
             stability=True, horizon=120)


@pytest.fixture(scope="module")
def stability_eval(tiny_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("stab")
    result = evaluate_run(tiny_run, EvalSettings(**SMALL), out_dir=out, log=lambda *a: None)
    return result, np.load(out / "roa_points.npz"), out


def test_shares_match_the_per_point_arrays(stability_eval):
    result, arrays, _ = stability_eval
    converged = arrays["basin_converged"]  # (runs, points)
    decrease = arrays["basin_decrease"]
    lie_true = arrays["lie_true"]
    assert converged.shape == (len(result["runs"]), 49)
    for r, row in enumerate(result["runs"]):
        for subset in ("all", "feasible", "train_band"):
            mask = arrays[f"subset_{subset}"]
            assert row[f"stab_n_{subset}"] == int(mask.sum())
            want = 100.0 * np.mean(converged[r][mask])
            assert row[f"stab_basin_{subset}"] == pytest.approx(want)
            assert row[f"stab_decrease_{subset}"] == pytest.approx(100.0 * np.mean((converged[r] & decrease[r])[mask]))
            assert row[f"stab_p_true_{subset}"] == pytest.approx(100.0 * np.mean(lie_true[r][mask] < 0))
        # the feasible subset leaves out the grid's points past the hinge's stop (|theta| > pi/2)
        assert row["stab_n_feasible"] < row["stab_n_all"]


def test_the_paper_form_certifies_nothing_and_says_why(stability_eval):
    result, _, _ = stability_eval
    certificates = result["certificates"]
    assert len(certificates) == len(result["runs"])
    for row, cert in zip(result["runs"], certificates, strict=True):
        assert (cert["method"], cert["seed"]) == (row["method"], row["seed"])
        assert cert["c_cert"] == 0.0 and "abs form" in cert["zero_reason"]
        assert cert["audit"]["violations"] == 0 and row["stab_cert_violations"] == 0
        assert row["stab_cert_all"] == 0.0
        assert row["stab_cert_seconds"] > 0


def test_roa_json_is_json_and_keeps_the_one_step_numbers(stability_eval):
    result, _, out = stability_eval
    on_disk = json.loads((out / "roa.json").read_text())
    assert on_disk["runs"][0]["stab_basin_all"] == result["runs"][0]["stab_basin_all"]
    assert "roa_true" in on_disk["runs"][0]  # the paper's metric stays beside the new numbers


@pytest.mark.slow
def test_without_certificate_no_cert_numbers(tiny_run, tmp_path):
    result = evaluate_run(tiny_run, EvalSettings(**{**SMALL, "certificate": False}), out_dir=tmp_path,
                          log=lambda *a: None)
    assert "certificates" not in result
    assert not any(k.startswith("stab_cert") for k in result["runs"][0])
    assert "stab_basin_all" in result["runs"][0]


def test_horizon_is_validated(tiny_run, tmp_path):
    with pytest.raises(ConfigError, match="--horizon"):
        evaluate_run(tiny_run, EvalSettings(**{**SMALL, "horizon": 0}), out_dir=tmp_path, log=lambda *a: None)
