"""experiments.lie_signs on hand-made LV arrays: exact ties, the negative share of the rest."""

import json

import numpy as np
import pytest

from experiments.lie_signs import main, sign_split


def test_sign_split_counts_ties_and_the_negative_share_of_the_rest():
    lie = np.array([
        [0.0, 0.0, -1e-8, 2e-8, -3.0, np.nan],  # 2 ties of 5 finite; 2 of the other 3 negative
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # all tied: the rest is empty
    ])
    split = sign_split(lie)
    np.testing.assert_allclose(split["ties"], [40.0, 100.0])
    np.testing.assert_allclose(split["negative_of_rest"][0], 200.0 / 3)
    assert np.isnan(split["negative_of_rest"][1])


def test_cli_reads_both_boxes_and_names_a_missing_file(tmp_path, capsys):
    (tmp_path / "runs.json").write_text(json.dumps([{"method": "sac", "seed": 0}]))
    np.savez(tmp_path / "roa_points.npz", lie_true=np.array([[0.0, -1.0, 1.0, -2.0]]),
             lie_true_goalbox=np.zeros((1, 3)))
    assert main([str(tmp_path), "--per-run"]) == 0
    out = capsys.readouterr().out
    assert "main     ties 25.0 / 25.0 / 25.0   negative of the rest 66.7 / 66.7 / 66.7" in out
    assert "goalbox  ties 100.0 / 100.0 / 100.0   negative of the rest -" in out
    assert "run  0 sac        seed 0: ties  25.0" in out
    with pytest.raises(SystemExit):
        main([str(tmp_path), "--estimator", "wm_mean"])
    assert "no 'lie_wm_mean'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(tmp_path / "nowhere")])
    assert "roa_points.npz: missing" in capsys.readouterr().err


def test_a_cut_short_roa_points_npz_is_named(tmp_path, capsys):
    from experiments.paper import _true_sign_splits

    (tmp_path / "runs.json").write_text(json.dumps([{"method": "sac", "seed": 0}]))
    np.savez(tmp_path / "roa_points.npz", lie_true=np.zeros((1, 1000)))
    data = (tmp_path / "roa_points.npz").read_bytes()
    (tmp_path / "roa_points.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(SystemExit):
        main([str(tmp_path)])
    assert "roa_points.npz: unreadable" in capsys.readouterr().err
    assert _true_sign_splits(tmp_path) == {}  # the report goes on without the ties, and says so
    assert "roa_points.npz: unreadable" in capsys.readouterr().err
