"""experiments.eval_drift on hand-made rows: the final in-training evaluation minus roa.json's, per run."""

import json

import numpy as np
import pytest

from experiments.eval_drift import drift, main


def _roa(step=20):
    return {"step": step, "runs": [{"run": 0, "roa_wm_mean": 40.0, "roa_true": 30.0},
                                   {"run": 1, "roa_wm_mean": 50.0, "roa_true": 35.0}]}


def test_drift_pairs_each_run_at_roa_step_and_skips_keys_training_lacks():
    metrics = [{"step": 10, "run": 0, "roa_wm_mean": 0.0}, {"step": 20, "run": 0, "roa_wm_mean": 41.5},
               {"step": 20, "run": 1, "roa_wm_mean": 47.0}, {"step": 20, "run": 1, "critic_loss": 1.0}]
    diffs = drift(metrics, _roa())
    assert list(diffs) == ["roa_wm_mean"]  # the true estimator does not run in training
    np.testing.assert_allclose(diffs["roa_wm_mean"], [1.5, -3.0])
    with pytest.raises(ValueError, match="no evaluation at step 30"):
        drift(metrics, _roa(step=30))
    with pytest.raises(ValueError, match="no runs"):
        drift(metrics, {"step": 20, "runs": []})


def test_cli_prints_the_spread_and_names_a_missing_roa_json(tmp_path, capsys):
    (tmp_path / "roa.json").write_text(json.dumps(_roa()))
    (tmp_path / "metrics.jsonl").write_text(
        "".join(json.dumps({"step": 20, "run": r, "roa_wm_mean": v}) + "\n" for r, v in ((0, 40.0), (1, 54.0))))
    assert main([str(tmp_path)]) == 0
    assert "roa_wm_mean              mean   2.00   median |d|  2.00   max |d|  4.00" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([str(tmp_path / "none")])
    assert "roa.json: unreadable" in capsys.readouterr().err
