"""eval/stability.py on hand-built per-point arrays: each share counted by hand."""

import numpy as np
import pytest

from sacla_jax.eval.stability import grid_sublevel_level, run_stability


def _basin(converged, decrease=None):
    converged = np.asarray(converged, bool)
    n = len(converged)
    return {"converged": converged, "converged_2t": converged.copy(),
            "decrease": np.ones(n, bool) if decrease is None else np.asarray(decrease, bool),
            "task": converged.copy(), "limit_contact": np.zeros(n, bool)}


def test_grid_sublevel_level_is_the_lowest_v_that_does_not_decrease():
    v = np.array([0.1, 0.5, 0.3, 0.9])
    lie = np.array([-1.0, 0.2, np.nan, -0.5])  # NaN counts as not decreasing
    assert grid_sublevel_level(v, lie) == 0.3
    assert grid_sublevel_level(v, -np.ones(4)) == float("inf")


def test_shares_per_subset_and_the_sign_classifier():
    v = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    converged = [1, 1, 1, 0, 0, 0]
    lie = np.array([-1.0, -1.0, 1.0, -1.0, 1.0, 1.0])  # 3 negative; TP 2, FN 1, FP 1, TN 2
    subsets = {"all": np.ones(6, bool), "first": np.array([1, 1, 0, 0, 0, 0], bool)}
    out = run_stability(_basin(converged, decrease=[1, 0, 1, 1, 1, 1]), v, {"true": lie}, subsets,
                        cert_level=0.25)
    assert out["stab_n_all"] == 6 and out["stab_n_first"] == 2
    assert out["stab_basin_all"] == pytest.approx(50.0)
    assert out["stab_decrease_all"] == pytest.approx(100 * 2 / 6)  # converged and decreasing: 0, 2
    assert out["stab_p_true_all"] == pytest.approx(50.0)
    assert out["stab_sign_true_precision_all"] == pytest.approx(100 * 2 / 3)
    assert out["stab_sign_true_recall_all"] == pytest.approx(100 * 2 / 3)
    assert out["stab_sign_true_balanced_accuracy_all"] == pytest.approx(100 * (2 / 3 + 2 / 3) / 2)
    # c_grid = 0.3 (the first point with LV >= 0): points 0, 1 lie below it
    assert out["stab_grid_sublevel_all"] == pytest.approx(100 * 2 / 6)
    assert out["stab_cert_all"] == pytest.approx(100 * 2 / 6)  # V < 0.25: points 0, 1
    assert out["stab_cert_of_basin_all"] == pytest.approx(100 * 2 / 3)
    assert out["stab_basin_first"] == 100.0 and out["stab_cert_of_basin_first"] == 100.0


def test_no_certificate_no_cert_keys_and_empty_subsets_are_nan():
    out = run_stability(_basin([1, 0]), np.array([0.1, 0.2]), {"true": np.array([-1.0, 1.0])},
                        {"all": np.ones(2, bool), "none": np.zeros(2, bool)})
    assert not any("cert" in k for k in out)
    assert np.isnan(out["stab_basin_none"])


def test_oracle_share_is_the_basin_below_the_cheapest_failure():
    basin = _basin([1, 1, 1, 0, 0])
    basin["cost"] = np.array([1.0, 5.0, 9.0, 7.0, np.inf])  # cheapest non-converged: 7
    out = run_stability(basin, np.zeros(5), {}, {"all": np.ones(5, bool)})
    assert out["stab_oracle_of_basin_all"] == pytest.approx(100 * 2 / 3)  # costs 1 and 5 of 1, 5, 9


def test_the_certified_share_counts_by_the_certificates_own_v():
    # v (float32 from the network) and cert_v (the certificate's float64 V) may differ at
    # the level: S_cert follows cert_v, as the audit does
    basin = _basin([1, 1])
    out = run_stability(basin, np.array([0.1, 0.3]), {}, {"all": np.ones(2, bool)}, cert_level=0.2,
                        cert_v=np.array([0.25, 0.1]))
    assert out["stab_cert_all"] == pytest.approx(50.0)
    assert out["stab_cert_of_basin_all"] == pytest.approx(50.0)
