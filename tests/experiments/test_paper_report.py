"""experiments.paper's ordering verdict: by the means, and whether seed noise resolves it."""

from experiments.paper import PAPER, _ordering

PAPER_ORDER = sorted(PAPER["pendulum"], key=lambda m: PAPER["pendulum"][m][0], reverse=True)


def _roa(means, std, seeds=5):
    return {"methods": {m: {"seeds": list(range(seeds)), "roa_wm_sample": {"mean": mean, "std": std}}
                        for m, mean in zip(PAPER_ORDER, means, strict=True)}}


def test_ordering_in_the_means_within_seed_noise_says_so():
    # the committed pendulum grid: 61.5, 54.3, 50.0, 46.6 with stds 10-18 over 5 seeds
    (line,) = [s for s in _ordering("pendulum", _roa([61.5, 54.3, 50.0, 46.6], 15.0)) if s]
    assert "reproduces in the means, but within seed noise" in line
    assert "sacla:0.5 - sacla:1 = 7.2 points (standard error 9.5)" in line


def test_ordering_resolved_by_the_seeds_says_each_gap_is_beyond_two_standard_errors():
    (line,) = [s for s in _ordering("pendulum", _roa([85.0, 75.0, 65.0, 55.0], 1.0)) if s]
    assert "reproduces in the means, each gap beyond two standard errors" in line


def test_other_ordering_or_one_seed_or_a_missing_method():
    (line,) = [s for s in _ordering("pendulum", _roa([40.0, 50.0, 60.0, 70.0], 1.0)) if s]
    assert "does NOT reproduce" in line and "Nor is" not in line
    (line,) = [s for s in _ordering("pendulum", _roa([85.0, 75.0, 65.0, 55.0], 0.0, seeds=1)) if s]
    assert "within seed noise" in line and "(one seed, no standard error)" in line  # one seed resolves nothing
    roa = _roa([85.0, 75.0, 65.0, 55.0], 1.0)
    roa["methods"][PAPER_ORDER[-1]]["roa_wm_sample"]["mean"] = None
    (line,) = [s for s in _ordering("pendulum", roa) if s]
    assert line.startswith("Ordering: not compared") and PAPER_ORDER[-1] in line


def test_make_paper_refuses_to_continue_another_grid(tmp_path, capsys):
    # `make paper STEPS=2000` over a run directory of a 1000-step grid would silently resume
    # (or report) that one under this grid's name
    import json

    import pytest

    from experiments.paper import grid_config, main

    out = tmp_path / "paper-pendulum"
    out.mkdir()
    (out / "config.json").write_text(json.dumps(grid_config("pendulum", 1000).to_dict()))
    with pytest.raises(SystemExit) as stop:
        main(["--env", "pendulum", "--steps", "2000", "--out", str(out)])
    assert stop.value.code == 2
    assert "holds another grid (total_steps: 1000, this one 2000)" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["config.json"]


def test_a_method_of_one_seed_shows_no_spread_in_the_tables():
    from experiments.paper import _tables

    roa = _roa([85.0, 75.0, 65.0, 55.0], 0.0, seeds=1)
    roa["point_sets"] = {"main": {}}
    rows = [line for line in _tables("pendulum", roa) if line.startswith(f"| {PAPER_ORDER[0]} |")]
    assert rows == [f"| {PAPER_ORDER[0]} | 85.00 (1 seed) | n/a | n/a | n/a | "
                    f"{PAPER['pendulum'][PAPER_ORDER[0]][0]:.2f} +- {PAPER['pendulum'][PAPER_ORDER[0]][1]:.2f} |"]
    roa = _roa([85.0, 75.0, 65.0, 55.0], 2.5, seeds=2)
    roa["point_sets"] = {"main": {}}
    assert "| 85.00 +- 2.50 |" in "\n".join(_tables("pendulum", roa))


def test_over_training_table_from_the_in_training_evaluations():
    from experiments.paper import _over_training

    # two seeds, three evaluations; sacla:0.5 leads at the first two, sac at the last; a step
    # only one run logged (30k, sacla:1 seed 0) is left out, as are rows without an ROA
    values = {"sacla:0.5": [[60, 70, 50], [62, 72, 52]], "sacla:1": [[40, 40, 40], [44, 44, 44]],
              "polyc:0.5": [[10, 20, 30], [10, 20, 30]], "sac": [[50, 50, 80], [50, 50, 90]]}
    metrics = [{"method": m, "seed": seed, "step": 10_000 * (10 + i), "roa_wm_sample": float(v)}
               for m, seeds in values.items() for seed, curve in enumerate(seeds) for i, v in enumerate(curve)]
    metrics += [{"method": "sacla:1", "seed": 0, "step": 30_000, "roa_wm_sample": 99.0},
                {"method": "sac", "seed": 0, "step": 5_000, "critic_loss": 1.0}]
    lines = _over_training("pendulum", metrics)
    assert "of the 3 evaluations from step 100,000 to 120,000" in lines[1]
    rows = {line.split(" | ")[0][2:]: line for line in lines if line.startswith("| ") and "---" not in line}
    # sacla:0.5: mean of 61, 71, 51 is 61; std within seed 0 (60, 70, 50) and seed 1 is 10 each
    assert rows["sacla:0.5"] == "| sacla:0.5 | 61.00 | 10.00 | 1.00 | 2 of 3 |"
    assert rows["sacla:1"] == "| sacla:1 | 42.00 | 0.00 | 0.82 | 0 of 3 |"
    assert rows["sac"].endswith(" | 1 of 3 |") and rows["sac"].startswith("| sac | 61.67 | ")
    assert _over_training("pendulum", metrics[:1]) == []  # one evaluation: no spread to show


def test_rounding_level_note_says_how_many_lvs_are_exact_ties(tmp_path):
    import numpy as np

    from experiments.paper import _rounding_level_note, _true_sign_splits

    # two runs on one box, both mostly rounding-level; run 0: 2 ties of 4, the rest 1 of 2
    # negative; run 1: 1 tie of 4, the rest 2 of 3 negative
    roa = {"runs": [{"tiny_lv_true": 90.0, "tiny_lv_wm_mean": 50.0}, {"tiny_lv_true": 95.0, "tiny_lv_wm_mean": 60.0}]}
    np.savez(tmp_path / "roa_points.npz", lie_true=np.array([[0.0, 0.0, -1e-9, 1e-9], [0.0, -1e-9, -2e-9, 3e-9]]))
    (note,) = [line for line in _rounding_level_note(roa, _true_sign_splits(tmp_path)) if line]
    assert "in 90-95% of the points per run" in note
    assert "A median 38% (25-50%) of the true LVs per run are exact ties" in note
    assert "of the rest a median 58% are negative" in note
    # without roa_points.npz (a report of roa.json alone) the paragraph stays as it was
    (plain,) = [line for line in _rounding_level_note(roa, _true_sign_splits(tmp_path / "none")) if line]
    assert note.startswith(plain) and "exact ties" not in plain


def test_the_stability_grid_is_the_papers_methods_and_cert_with_the_structural_v(capsys):
    import pytest

    from experiments.paper import grid_config, main

    paper, structural = grid_config("pendulum", 1000), grid_config("pendulum", 1000, "pendulum_structural")
    assert structural.methods == (*paper.methods, "cert:0.5") and structural.nlf_form == "quadratic"
    assert (structural.seeds, structural.total_steps) == (paper.seeds, 1000)
    with pytest.raises(SystemExit) as stop:
        main(["--env", "fetch_reach", "--stability", "--steps", "10"])
    assert stop.value.code == 2 and "--stability" in capsys.readouterr().err
