"""experiments.compare on hand-made metrics rows: common steps only, right means, clear refusal."""

import pytest

from experiments.compare import compare, markdown


def _rows(method_values: dict, steps, ret=1000.0):
    rows = []
    for run, (method, offset) in enumerate(method_values.items()):
        for step in steps:
            row = {"step": step, "run": run, "method": method, "episode_return": ret + offset}
            if step % 10 == 0:
                row.update(roa_wm_sample=step + offset, roa_wm_mean=2.0 * offset, roa_true=offset)
            rows.append(row)
    return rows


def test_compare_uses_common_steps_and_averages_per_run():
    a = _rows({"sac": 0.0, "sacla:0.5": 1.0}, range(5, 45, 5))  # evals at 10, 20, 30, 40
    b = _rows({"sac": 3.0, "sacla:0.5": 4.0}, range(5, 25, 5))  # evals at 10, 20
    result = compare(a, b, return_window=10)
    assert result["common_steps"] == [10, 20] and result["last_step"] == 20
    sac_a = result["methods"]["sac"]["a"]
    assert sac_a["roa_wm_sample"]["all_evals"]["mean"] == pytest.approx(15.0)  # steps 10 and 20 only
    assert sac_a["roa_wm_sample"]["last"]["mean"] == pytest.approx(20.0)
    assert result["methods"]["sacla:0.5"]["b"]["roa_wm_mean"]["all_evals"]["mean"] == pytest.approx(8.0)
    assert result["methods"]["sac"]["b"]["return"]["mean"] == pytest.approx(1003.0)
    text = markdown(result, ("highest", "tf32"))
    assert "| sac | wm_sample | 15.0 +- 0.0 | 18.0 +- 0.0 | 20.0 +- 0.0 | 23.0 +- 0.0 |" in text


def test_compare_refuses_grids_without_a_common_evaluation():
    with pytest.raises(ValueError, match="no evaluation step"):
        compare(_rows({"sac": 0.0}, [10]), _rows({"sac": 0.0}, [20]))


def test_compare_std_is_the_sample_std_over_seeds_like_roa_json():
    # two seeds of one method, ROA 10 and 14 at the one common step: sample std 2.83, not 2.0
    rows = [{"step": 10, "run": run, "method": "sac", "episode_return": 0.0, "roa_wm_sample": value,
             "roa_wm_mean": value, "roa_true": value} for run, value in enumerate([10.0, 14.0])]
    cell = compare(rows, rows, return_window=10)["methods"]["sac"]["a"]["roa_wm_sample"]["last"]
    assert cell == {"mean": pytest.approx(12.0), "std": pytest.approx(2.0 * 2**0.5), "n": 2}


def test_compare_adds_the_goal_box_and_leaves_out_estimators_neither_grid_has():
    # Fetch-like rows: WM estimators on both boxes, no true estimator
    rows = [{"step": 10, "run": run, "method": "sac", "episode_return": 0.0, "roa_wm_sample": 40.0 + run,
             "roa_wm_mean": 41.0, "roa_wm_sample_goalbox": 90.0 + 2 * run} for run in range(2)]
    result = compare(rows, rows, return_window=10)
    assert result["methods"]["sac"]["b"]["roa_wm_sample_goalbox"]["last"]["mean"] == pytest.approx(91.0)
    text = markdown(result, ("abs", "quadratic"))
    assert "| sac | wm_sample, goal box | 91.0 +- 1.4 | 91.0 +- 1.4 |" in text
    assert "| sac | true |" not in text and "wm_mean, goal box" not in text


def _roa(step, values):
    """A roa.json with one run per (method, roa_true, v_spread) triple."""
    runs = [{"run": i, "method": m, "seed": i, "roa_true": t, "roa_true_goalbox": t / 2, "v_spread": v}
            for i, (m, t, v) in enumerate(values)]
    return {"step": step, "runs": runs}


def test_compare_final_reads_each_runs_evaluation():
    from experiments.compare import compare_final, markdown_final

    a = _roa(60_000, [("sac", 40.0, 1e-4), ("sac", 44.0, 3e-4)])
    b = _roa(60_000, [("sac", 90.0, 0.5), ("sac", 96.0, 0.7)])
    result = compare_final(a, b)
    assert result["methods"]["sac"]["b"]["roa_true"]["mean"] == pytest.approx(93.0)
    assert result["methods"]["sac"]["a"]["roa_true_goalbox"]["mean"] == pytest.approx(21.0)
    assert "roa_wm_sample" not in result["methods"]["sac"]["a"]  # not in these files: no row
    text = markdown_final(result, ("abs", "quadratic"))
    assert "| sac | true | 42.0 +- 2.8 | 93.0 +- 4.2 |" in text
    assert "| sac | true, goal box | 21.0 +- 1.4 | 46.5 +- 2.1 |" in text
    assert "| sac | v_spread | 0.0002 +- 0.00014 | 0.6 +- 0.14 |" in text
    assert "wm_sample" not in text


def test_compare_cli_names_a_corrupt_roa_json(tmp_path, capsys):
    from experiments.compare import main

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.jsonl").write_text(
            '{"step": 10, "run": 0, "method": "sac", "episode_return": 0.0, "roa_wm_sample": 5.0}\n')
        (tmp_path / name / "roa.json").write_text('{"step": 10, "runs": []}')
    (tmp_path / "b" / "roa.json").write_text('{"step": 1')  # cut short
    with pytest.raises(SystemExit):
        main([str(tmp_path / "a"), str(tmp_path / "b")])
    assert "b/roa.json: unreadable" in capsys.readouterr().err


def test_compare_cli_writes_out_into_a_new_folder(tmp_path):
    import json

    from experiments.compare import main

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.jsonl").write_text(
            '{"step": 10, "run": 0, "method": "sac", "episode_return": 0.0, "roa_wm_sample": 5.0}\n')
    out = tmp_path / "new" / "cmp.md"
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    assert "| sac |" in out.read_text()
    assert "sac" in json.loads(out.with_suffix(".json").read_text())["methods"]
