"""experiments/stability.py's tables on hand-made rows: the means, the tau and the difference."""

import math

import pytest

from experiments import stability


def _row(method, seed, basin, p_wm, cert=0.0):
    return {"method": method, "seed": seed, "label": f"{method} [quadratic]", "stab_basin_feasible": basin,
            "stab_p_wm_sample_feasible": p_wm, "stab_cert_feasible": cert}


ROWS = [_row("sac", 0, 10.0, 50.0), _row("sac", 1, 20.0, 60.0), _row("sacla:0.5", 0, 30.0, 70.0),
        _row("sacla:0.5", 1, 50.0, 80.0)]


def test_shares_table_gives_mean_and_sample_std_per_method():
    lines = stability.shares_table(ROWS, "feasible")
    sac = next(line for line in lines if line.startswith("| sac [quadratic]"))
    # B: mean 15, sample std of (10, 20) = 7.07
    assert "| 15.0 +- 7.1 |" in sac
    assert "n/a" in sac  # columns the rows lack (D, S_grid, ...)


def test_tau_and_the_difference_of_means():
    tau_lines = stability.tau_lines(ROWS)
    assert "Kendall tau(P_wm, B) over 4 runs: +1.00" in tau_lines[0]  # same order
    assert "undefined" in tau_lines[1]  # S_cert is constant
    (diff,) = stability.difference_lines(ROWS)
    se = math.sqrt(50.0 / 2 + 200.0 / 2)  # var(10, 20) = 50, var(30, 50) = 200
    assert f"+25.0 +- {se:.1f} points" in diff


def test_load_refuses_an_evaluation_without_stability(tmp_path):
    (tmp_path / "roa.json").write_text('{"runs": [{"method": "sac", "seed": 0, "roa_true": 1.0}]}')
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(SystemExit, match="--stability"):
        stability.load(tmp_path)


def test_the_ablation_sets_each_cert_variant_against_the_full_method_and_states_the_goal():
    rows = [_row("cert:0.5", 0, 40.0, 90.0, cert=30.0), _row("cert:0.5", 1, 60.0, 90.0, cert=30.0),
            _row("cert:0.5:no-cex", 0, 20.0, 90.0), _row("cert:0.5:no-cex", 1, 30.0, 90.0), *ROWS]
    for r in rows:
        r["stab_cert_of_basin_feasible"] = 100.0 * r["stab_cert_feasible"] / r["stab_basin_feasible"]
    lines = stability.ablation_lines(rows)
    variant = next(line for line in lines if line.startswith("| cert:0.5:no-cex"))
    se = math.sqrt(50.0 / 2 + 200.0 / 2)  # var(20, 30) = 50, var(40, 60) = 200
    assert "| no-cex | 2 |" in variant and variant.endswith(f"| -25.0 +- {se:.1f} |")
    # S_cert/B of the full method: 75 and 50 -> 62.5 >= 50; the variant certifies nothing
    goals = [line for line in lines if line.startswith("- Goal")]
    assert "cert:0.5 [quadratic]: 62.5 %: met" in goals[0]
    assert "cert:0.5:no-cex [quadratic]: 0.0 %: not met" in goals[1]
    assert not stability.ablation_lines(ROWS)  # no cert method, no section


def test_the_report_keeps_only_the_methods_asked_for(tmp_path):
    import json

    import numpy as np

    runs = [{"method": m, "seed": 0, "run": i, "stab_basin_feasible": b, "stab_p_wm_sample_feasible": 50.0}
            for i, (m, b) in enumerate((("sac", 10.0), ("cert:0.5", 20.0)))]
    (tmp_path / "roa.json").write_text(json.dumps({"env": "pendulum", "step": 10, "runs": runs}))
    (tmp_path / "config.json").write_text(json.dumps({"nlf_form": "quadratic"}))
    np.savez(tmp_path / "roa_points.npz", points=np.zeros((4, 4)))
    text = stability.report([tmp_path], "cmd", "hw", None, methods=("cert:0.5",))
    assert "| cert:0.5 [quadratic] | 1 |" in text and "| sac [quadratic]" not in text
