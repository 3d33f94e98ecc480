"""`sacla-jax merge`: fake run directories in the real layout (no training, no compile)."""

import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from sacla_jax.core.config import Config, ConfigError, preset
from sacla_jax.eval.schema import STD_NOTE, summarize
from sacla_jax.rundir.files import file_sha256, write_json_atomic
from sacla_jax.rundir.merge import merge_dirs

METHODS = ("sac", "sacla:0.5", "sacla:1", "polyc:0.5")
SMALL = dict(total_steps=300, learning_starts=100, batch_size=32, log_every=100)
STEPS = (100, 200, 300)
# What evaluate_run summarizes per method (reach_error_max is a per-run row value only).
KEYS = ["roa_wm_sample", "roa_true", "sublevel_true", "level_true"]
N_POINTS = 25


def _rng(*key):
    """Data depend on (method, seed, ...) only, as a run's do: the same run in any program."""
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


def fake_run(path, methods=METHODS, seeds=2, evaluated=True, finished=True, metrics=True, **overrides):
    """A run directory as train + evaluate write it: config.json, runs.json, metrics.jsonl,
    roa.json, roa_points.npz (pendulum layout, 25 points) and summary.json."""
    config = preset(overrides.pop("env", "pendulum"), methods=tuple(methods), seeds=seeds, **{**SMALL, **overrides})
    runs = config.runs()
    path.mkdir(parents=True)
    write_json_atomic(path / "config.json", config.to_dict())
    write_json_atomic(path / "runs.json", runs)
    if metrics:
        with (path / "metrics.jsonl").open("w") as fh:
            for step in STEPS:
                for info in runs:
                    g = _rng(info["method"], info["seed"], step)
                    row = {"step": step, **info, "critic_loss": float(g.normal()), "episode_return": float(g.uniform()),
                           "roa_true": float(100 * g.uniform()), "failed": False}
                    fh.write(json.dumps(row) + "\n")
    if evaluated:
        ax = np.linspace(-2, 2, 5)
        th, td = np.meshgrid(ax, ax, indexing="ij")
        points = np.stack([0 * th.ravel(), th.ravel(), 0 * th.ravel(), td.ravel()], -1).astype(np.float32)
        per_run = {k: [] for k in ("lie_wm_sample", "lie_true", "v", "action", "reach_error")}
        rows = []
        for info in runs:
            g = _rng(info["method"], info["seed"])
            arr = {"lie_wm_sample": g.normal(size=N_POINTS), "lie_true": g.normal(size=N_POINTS),
                   "v": g.uniform(size=N_POINTS), "action": g.uniform(-1, 1, (N_POINTS, 1)),
                   "reach_error": g.uniform(size=N_POINTS)}
            for k, v in arr.items():
                per_run[k].append(v.astype(np.float32))
            rows.append({**info, "roa_wm_sample": float(100 * np.mean(arr["lie_wm_sample"] < 0)),
                         "roa_true": float(100 * np.mean(arr["lie_true"] < 0)), "sublevel_true": float(g.uniform()),
                         "level_true": None if info["seed"] == 0 else float(g.uniform()),
                         "reach_error_max": float(arr["reach_error"].max())})
        first = {}
        for info in runs:
            first.setdefault(info["method"], info)
        surf = {k: [] for k in ("v_samples", "log_density", "v_true", "alive")}
        for info in first.values():
            g = _rng(info["method"], info["seed"], "surface")
            surf["v_samples"].append(g.uniform(size=(7, 10)))
            surf["log_density"].append(g.normal(size=(7, 10)))
            surf["v_true"].append(g.uniform(size=7))
            surf["alive"].append(np.array([1, 1, 1, 1, 1, 0, 0], float))
        arrays = {"points": points, **{k: np.stack(v) for k, v in per_run.items()},
                  **{f"surface_{k}": np.stack(v).astype(np.float32) for k, v in surf.items()},
                  "surface_run": np.array([i["run"] for i in first.values()]),
                  "surface_method": np.array(list(first)),
                  "run_method": np.array([r["method"] for r in runs]), "run_seed": np.array([r["seed"] for r in runs])}
        np.savez_compressed(path / "roa_points.npz", **arrays)
        write_json_atomic(path / "roa.json", {
            "run_dir": str(path), "env": config.env, "step": STEPS[-1], "estimators": ["wm_sample", "true"],
            "num_samples": 4, "seed": 0, "point_sets": {"main": {"box": 2.0, "points_per_axis": 5, "n": N_POINTS}},
            "units": "roa_* in %", "std": STD_NOTE, "runs": rows, "methods": summarize(rows, KEYS),
        })
    if finished:
        final = [{**info, "episode_return": float(_rng(info["method"], info["seed"], "final").uniform())}
                 for info in runs]
        write_json_atomic(path / "summary.json", {"failed_runs": [], "steps": STEPS[-1], "runs": len(runs),
                                                  "wall_s": 60.0 * len(methods), "final": final})
    return path


def split_run(src: Path, dst: Path, methods) -> Path:
    """The runs of `methods` of the run directory `src`, as a program that trained only them
    (same seeds) would have written them. Also used by hand on a real directory."""
    src, dst = Path(src), Path(dst)
    raw = json.loads((src / "config.json").read_text())
    raw["methods"] = list(methods)
    runs = Config.from_dict(raw).runs()
    old = {(r["method"], r["seed"]): r["run"] for r in json.loads((src / "runs.json").read_text())}
    index = [old[(r["method"], r["seed"])] for r in runs]  # new index -> old index
    new_of = {o: n for n, o in enumerate(index)}
    dst.mkdir(parents=True)
    write_json_atomic(dst / "config.json", raw)
    write_json_atomic(dst / "runs.json", runs)
    if (src / "metrics.jsonl").is_file():
        lines = [json.loads(line) for line in (src / "metrics.jsonl").read_text().splitlines() if line]
        (dst / "metrics.jsonl").write_text("".join(
            json.dumps({**r, "run": new_of[r["run"]]}) + "\n" for r in lines if r["run"] in new_of))
    if (src / "roa.json").is_file():
        roa = json.loads((src / "roa.json").read_text())
        rows = [{**roa["runs"][o], "run": n} for n, o in enumerate(index)]
        labels = dict.fromkeys(r["method"] for r in runs)
        roa.pop("points_sha256", None)  # names src's npz; set again below for dst's
        write_json_atomic(dst / "roa.json", {**roa, "run_dir": str(dst), "runs": rows,
                                             "methods": {m: roa["methods"][m] for m in labels}})
    if (src / "roa_points.npz").is_file():
        with np.load(src / "roa_points.npz") as data:
            src_arrays = {k: data[k] for k in data.files}
        keep = [i for i, r in enumerate(src_arrays.get("surface_run", [])) if int(r) in new_of]
        arrays = {}
        for name, arr in src_arrays.items():
            if name.startswith("points"):
                arrays[name] = arr
            elif name == "surface_run":
                arrays[name] = np.array([new_of[int(arr[i])] for i in keep])
            elif name.startswith("surface_"):
                arrays[name] = arr[keep]
            else:
                arrays[name] = arr[index]
        np.savez_compressed(dst / "roa_points.npz", **arrays)
        if (dst / "roa.json").is_file():
            roa = json.loads((dst / "roa.json").read_text())
            write_json_atomic(dst / "roa.json", {**roa, "points_sha256": file_sha256(dst / "roa_points.npz")})
    if (src / "summary.json").is_file():
        summary = json.loads((src / "summary.json").read_text())
        pick = lambda rows: [{**r, "run": new_of[r["run"]]} for r in rows if r["run"] in new_of]
        write_json_atomic(dst / "summary.json", {
            **summary, "runs": len(runs), "wall_s": summary["wall_s"] * len(runs) / summary["runs"],
            "final": pick(summary["final"]), "failed_runs": pick(summary["failed_runs"])})
    return dst


def read_npz(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def assert_same_dirs(merged: Path, original: Path):
    """Every merged file equals the one-program directory's (roa.json's run_dir aside, and
    its digest of roa_points.npz, whose zip entries carry their write times)."""
    for name in ("config.json", "runs.json"):
        assert json.loads((merged / name).read_text()) == json.loads((original / name).read_text()), name
    assert (merged / "metrics.jsonl").read_bytes() == (original / "metrics.jsonl").read_bytes()
    roa_m, roa_o = (json.loads((d / "roa.json").read_text()) for d in (merged, original))
    assert roa_m.pop("run_dir") == str(merged)
    roa_o.pop("run_dir")
    assert roa_m.pop("points_sha256") == file_sha256(merged / "roa_points.npz")
    roa_o.pop("points_sha256", None)
    assert roa_m == roa_o
    npz_m, npz_o = read_npz(merged / "roa_points.npz"), read_npz(original / "roa_points.npz")
    assert sorted(npz_m) == sorted(npz_o)
    for name in npz_o:
        assert npz_m[name].dtype == npz_o[name].dtype, name
        np.testing.assert_array_equal(npz_m[name], npz_o[name], err_msg=name)


# --------------------------------------------------------------------------------------


def test_merged_halves_equal_the_one_program_directory(tmp_path):
    original = fake_run(tmp_path / "grid")
    a = split_run(original, tmp_path / "a", METHODS[:2])
    b = split_run(original, tmp_path / "b", METHODS[2:])
    assert json.loads((b / "runs.json").read_text())[0]["run"] == 0  # the halves count from 0
    merge_dirs(tmp_path / "merged", [a, b])
    assert_same_dirs(tmp_path / "merged", original)
    summary = json.loads((tmp_path / "merged" / "summary.json").read_text())
    want = json.loads((original / "summary.json").read_text())
    assert summary["final"] == want["final"] and summary["runs"] == 8 and summary["steps"] == 300
    assert summary["wall_s"] == pytest.approx(want["wall_s"])
    assert [p["path"] for p in summary["parts"]] == [str(a), str(b)]


def test_three_parts_are_joined_in_input_order_and_reindexed(tmp_path):
    groups = [("polyc:0.5",), ("sac",), ("sacla:0.5", "sacla:1")]
    parts = [fake_run(tmp_path / f"p{i}", g, seeds=3) for i, g in enumerate(groups)]
    out = tmp_path / "out"
    merge_dirs(out, parts)
    config = json.loads((out / "config.json").read_text())
    assert config["methods"] == ["polyc:0.5", "sac", "sacla:0.5", "sacla:1"]
    runs = json.loads((out / "runs.json").read_text())
    assert [r["run"] for r in runs] == list(range(12))
    assert [(r["method"], r["seed"]) for r in runs] == [(m, s) for g in groups for m in g for s in range(3)]
    assert Config.from_dict(config).runs() == runs  # the config loads and reproduces runs.json

    offsets = [0, 3, 6]
    part_metrics = [[json.loads(x) for x in (p / "metrics.jsonl").read_text().splitlines()] for p in parts]
    want = sorted(({**r, "run": r["run"] + off} for rows, off in zip(part_metrics, offsets, strict=True)
                   for r in rows),
                  key=lambda r: (r["step"], r["run"]))
    got = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert got == want and len(got) == 12 * len(STEPS)
    assert [r["run"] for r in got[:12]] == list(range(12)) and got[0]["step"] == 100

    npz, pieces = read_npz(out / "roa_points.npz"), [read_npz(p / "roa_points.npz") for p in parts]
    np.testing.assert_array_equal(npz["points"], pieces[0]["points"])
    for name in ("lie_true", "action", "run_seed", "surface_v_samples"):
        np.testing.assert_array_equal(npz[name], np.concatenate([p[name] for p in pieces]))
    assert npz["surface_run"].tolist() == [0, 3, 6, 9]
    assert npz["surface_method"].tolist() == config["methods"]
    assert npz["run_method"].tolist() == [r["method"] for r in runs]


def test_roa_json_rows_reindexed_and_methods_resummarized(tmp_path):
    a = fake_run(tmp_path / "a", ("sac",), seeds=3)
    b = fake_run(tmp_path / "b", ("sacla:0.5", "polyc:0.5"), seeds=3)
    out = tmp_path / "out"
    merge_dirs(out, [a, b])
    roa = json.loads((out / "roa.json").read_text())
    rows_a, rows_b = (json.loads((p / "roa.json").read_text())["runs"] for p in (a, b))
    want_rows = rows_a + [{**r, "run": r["run"] + 3} for r in rows_b]
    assert roa["runs"] == want_rows
    assert roa["methods"] == json.loads(json.dumps(summarize(want_rows, KEYS)))
    assert "reach_error_max" not in roa["methods"]["sac"] and roa["methods"]["sac"]["seeds"] == [0, 1, 2]
    assert roa["run_dir"] == str(out)
    first = json.loads((a / "roa.json").read_text())
    own = ("run_dir", "runs", "methods", "points_sha256")  # the merged directory's own
    assert {k: v for k, v in roa.items() if k not in own} == {k: v for k, v in first.items() if k not in own}


def test_summary_only_when_every_part_finished_and_provenance(tmp_path, capsys):
    from sacla_jax.cli import main

    a = fake_run(tmp_path / "a", METHODS[:2])
    b = fake_run(tmp_path / "b", METHODS[2:], finished=False)
    assert main(["merge", str(tmp_path / "out"), str(a), str(b)]) == 0
    text = capsys.readouterr().out
    assert "sacla:1" in text and "2 run(s), seeds 0, 1" in text and "roa_points.npz" in text
    assert "no summary.json" in text and "not merged" in text
    out = tmp_path / "out"
    assert not (out / "summary.json").exists() and not (out / "checkpoints").exists()
    prov = json.loads((out / "merged_from.json").read_text())
    assert [(i["path"], i["methods"], i["seeds"], i["merged_runs"]) for i in prov["inputs"]] == [
        (str(a.resolve()), list(METHODS[:2]), [0, 1], [0, 1, 2, 3]),
        (str(b.resolve()), list(METHODS[2:]), [0, 1], [4, 5, 6, 7])]
    assert "summary.json" not in prov["files"] and "roa.json" in prov["files"]


def test_merge_without_evaluation_joins_config_runs_and_metrics(tmp_path):
    a = fake_run(tmp_path / "a", METHODS[:1], evaluated=False)
    b = fake_run(tmp_path / "b", METHODS[1:], evaluated=False)
    merge_dirs(tmp_path / "out", [a, b])
    out = tmp_path / "out"
    names = sorted(p.name for p in out.iterdir())
    # no roa.json or roa_points.npz made up for parts that were never evaluated
    assert names == ["config.json", "merged_from.json", "metrics.jsonl", "runs.json", "summary.json"]
    config = json.loads((out / "config.json").read_text())
    runs = json.loads((out / "runs.json").read_text())
    assert config["methods"] == list(METHODS) and Config.from_dict(config).runs() == runs
    part_rows = [[json.loads(x) for x in (p / "metrics.jsonl").read_text().splitlines()] for p in (a, b)]
    want = sorted(part_rows[0] + [{**r, "run": r["run"] + 2} for r in part_rows[1]],
                  key=lambda r: (r["step"], r["run"]))
    got = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert got == want and len(got) == 8 * len(STEPS)
    assert [r["run"] for r in got[:8]] == list(range(8))


@pytest.mark.parametrize(
    "field, value",
    [("env", "fetch_reach"), ("nlf_lr", 1e-3), ("total_steps", 400), ("sweep", (("nlf_lr", (1e-4, 1e-3)),))],
)
def test_refuses_a_config_field_that_differs(tmp_path, field, value):
    a = fake_run(tmp_path / "a", METHODS[:2], evaluated=False, metrics=False)
    b = fake_run(tmp_path / "b", METHODS[2:], evaluated=False, metrics=False, **{field: value})
    with pytest.raises(ConfigError) as err:
        merge_dirs(tmp_path / "out", [a, b])
    msg = str(err.value)
    assert msg.startswith(f"{field}:") and str(a) in msg and str(b) in msg
    mine = json.loads((a / "config.json").read_text())[field]
    assert repr(tuple(mine) if isinstance(mine, list) else mine) in msg
    assert not (tmp_path / "out").exists()


def test_seed_split_parts_equal_the_one_program_directory(tmp_path):
    """Parts split by seed (and by method and seed at once), given in any order, join into
    the one program's files: runs placed by their index in the merged grid, and only each
    method's first run keeps its value-surface episode."""
    original = fake_run(tmp_path / "grid", seeds=5)
    low = fake_run(tmp_path / "low", seeds=2)
    high = fake_run(tmp_path / "high", seeds=3, seed_offset=2)
    merge_dirs(tmp_path / "merged", [high, low])
    assert_same_dirs(tmp_path / "merged", original)
    assert read_npz(high / "roa_points.npz")["surface_run"].size == 4  # its seed-2 surfaces are dropped
    summary = json.loads((tmp_path / "merged" / "summary.json").read_text())
    assert summary["final"] == json.loads((original / "summary.json").read_text())["final"]

    first = fake_run(tmp_path / "first", METHODS[:2], seeds=5)
    rest_low = fake_run(tmp_path / "rest_low", METHODS[2:], seeds=2)
    rest_high = fake_run(tmp_path / "rest_high", METHODS[2:], seeds=3, seed_offset=2)
    merge_dirs(tmp_path / "mixed", [first, rest_high, rest_low])
    assert_same_dirs(tmp_path / "mixed", original)


def test_method_names_are_not_cut_to_the_first_parts_string_width(tmp_path):
    a = fake_run(tmp_path / "a", ("sac",), seeds=2)  # run_method is <U3 here
    b = fake_run(tmp_path / "b", ("polyc:0.5",), seeds=2)
    merge_dirs(tmp_path / "out", [a, b])
    npz = read_npz(tmp_path / "out" / "roa_points.npz")
    assert npz["run_method"].tolist() == ["sac", "sac", "polyc:0.5", "polyc:0.5"]
    assert npz["surface_method"].tolist() == ["sac", "polyc:0.5"]


def test_refuses_seeds_with_a_gap_or_a_grid_with_a_missing_run(tmp_path):
    a = fake_run(tmp_path / "a", seeds=2, evaluated=False, metrics=False)
    gap = fake_run(tmp_path / "gap", seeds=2, seed_offset=3, evaluated=False, metrics=False)
    gap_msg = r"^seeds: the parts' seeds are not one contiguous range \(.*a 0-1, .*gap 3-4\)"
    with pytest.raises(ConfigError, match=gap_msg):
        merge_dirs(tmp_path / "out", [a, gap])
    half = fake_run(tmp_path / "half", METHODS[:2], seeds=2, evaluated=False, metrics=False)
    more = fake_run(tmp_path / "more", METHODS[2:], seeds=3, evaluated=False, metrics=False)
    with pytest.raises(ConfigError, match=r"^runs: method 'sac' seed 2 is in no input"):
        merge_dirs(tmp_path / "out", [half, more])
    assert not (tmp_path / "out").exists()


def test_refuses_a_run_in_two_inputs(tmp_path):
    a = fake_run(tmp_path / "a", ("sac", "sacla:0.5"))
    b = fake_run(tmp_path / "b", ("sacla:0.5", "polyc:0.5"))
    with pytest.raises(ConfigError, match=r"'sacla:0.5' seed 0 is in both .*a and .*b"):
        merge_dirs(tmp_path / "out", [a, b])


def _edit_json(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    write_json_atomic(path, data)


@pytest.mark.parametrize(
    "field, value",
    [("step", 200), ("estimators", ["wm_sample"]), ("num_samples", 8),
     ("point_sets", {"main": {"box": 1.0, "n": N_POINTS, "points_per_axis": 5}})],
)
def test_refuses_roa_json_of_other_evaluation_settings(tmp_path, field, value):
    a = fake_run(tmp_path / "a", METHODS[:2])
    b = fake_run(tmp_path / "b", METHODS[2:])
    _edit_json(b / "roa.json", lambda d: d.update({field: value}))
    with pytest.raises(ConfigError, match=f"roa.json {field}: .*a has .*b has {value!r}".replace("[", r"\[")):
        merge_dirs(tmp_path / "out", [a, b])


@pytest.mark.parametrize("name", ["roa.json", "roa_points.npz", "metrics.jsonl"])
def test_refuses_a_result_file_present_in_only_some_inputs(tmp_path, name):
    a = fake_run(tmp_path / "a", METHODS[:2])
    b = fake_run(tmp_path / "b", METHODS[2:])
    (b / name).unlink()
    with pytest.raises(ConfigError, match=f"{name}: .*a has one, .*b has none"):
        merge_dirs(tmp_path / "out", [a, b])


def test_refuses_other_test_points_or_missing_arrays(tmp_path):
    a = fake_run(tmp_path / "a", METHODS[:2])
    b = fake_run(tmp_path / "b", METHODS[2:])
    arrays = read_npz(b / "roa_points.npz")
    np.savez_compressed(b / "roa_points.npz", **{**arrays, "points": arrays["points"] * 0.5})
    with pytest.raises(ConfigError, match="roa_points.npz points: the test points of .*a and .*b differ"):
        merge_dirs(tmp_path / "out", [a, b])
    np.savez_compressed(b / "roa_points.npz", **{k: v for k, v in arrays.items() if not k.startswith("surface_")})
    with pytest.raises(ConfigError, match="roa_points.npz surface_alive: in .*a but not in .*b"):
        merge_dirs(tmp_path / "out", [a, b])
    np.savez_compressed(b / "roa_points.npz", **{**arrays, "lie_true": arrays["lie_true"][:3]})
    with pytest.raises(ConfigError, match="roa_points.npz lie_true: .*b: leading axis"):
        merge_dirs(tmp_path / "out", [a, b])


def test_refuses_value_surfaces_or_per_run_arrays_of_another_shape(tmp_path):
    """--surface-samples and --surface-steps are not in roa.json: a part evaluated with other
    values is named by its array and the flags, not left to fail inside numpy's stack."""
    a = fake_run(tmp_path / "a", METHODS[:2])
    b = fake_run(tmp_path / "b", METHODS[2:])
    arrays = read_npz(b / "roa_points.npz")
    np.savez_compressed(b / "roa_points.npz", **{**arrays, "surface_v_samples": arrays["surface_v_samples"][:, :, :5]})
    with pytest.raises(ConfigError, match=r"surface_v_samples: .*a has shape \(7, 10\) per row, .*b has \(7, 5\)"
                                          r".*--surface-samples, --surface-steps"):
        merge_dirs(tmp_path / "out", [a, b])
    np.savez_compressed(b / "roa_points.npz", **{**arrays, "action": np.repeat(arrays["action"], 2, axis=-1)})
    with pytest.raises(ConfigError, match=r"roa_points.npz action: .*b has \(25, 2\).*--points"):
        merge_dirs(tmp_path / "out", [a, b])
    assert not (tmp_path / "out").exists()


def test_refuses_metrics_of_an_unknown_run_or_of_another_length(tmp_path):
    a = fake_run(tmp_path / "a", METHODS[:2], evaluated=False)
    b = fake_run(tmp_path / "b", METHODS[2:], evaluated=False)
    good = (b / "metrics.jsonl").read_text()
    (b / "metrics.jsonl").write_text(good + json.dumps({"step": 300, "run": 4, "method": "sac", "seed": 0}) + "\n")
    with pytest.raises(ConfigError, match=r"metrics.jsonl: .*b: run 4 is not in its runs.json \(4 runs\)"):
        merge_dirs(tmp_path / "out", [a, b])
    (b / "metrics.jsonl").write_text("".join(line + "\n" for line in good.splitlines() if '"step": 300' not in line))
    with pytest.raises(ConfigError, match="metrics.jsonl: .*b reaches step 200, .*a step 300"):
        merge_dirs(tmp_path / "out", [a, b])


def test_a_cut_short_or_corrupt_result_file_is_named(tmp_path):
    a = fake_run(tmp_path / "a", METHODS[:2], evaluated=True)
    b = fake_run(tmp_path / "b", METHODS[2:], evaluated=True)
    good = (b / "metrics.jsonl").read_text()
    (b / "metrics.jsonl").write_text(good + '{"step": 400, "run": 0, "crit')  # killed inside a write
    lines = len(good.splitlines())
    with pytest.raises(ConfigError, match=f"b/metrics.jsonl: line {lines + 1} is not a metrics row"):
        merge_dirs(tmp_path / "out", [a, b])
    (b / "metrics.jsonl").write_text(good)
    for name, text in (("roa.json", '{"env": "pend'), ("runs.json", "[{"), ("roa_points.npz", "PK\x03")):
        saved = (b / name).read_bytes()
        (b / name).write_text(text)
        with pytest.raises(ConfigError, match=f"b/{name}: unreadable"):
            merge_dirs(tmp_path / "out", [a, b])
        (b / name).write_bytes(saved)
    assert not (tmp_path / "out").exists()


def test_roa_json_and_its_npz_must_be_one_evaluation(tmp_path, capsys):
    # evaluate names the npz in roa.json by its digest; a kill between the two renames
    # leaves a new npz beside an old roa.json: merge and plot refuse the pair
    from sacla_jax.cli import main

    a = fake_run(tmp_path / "a", METHODS[:2], evaluated=True)
    b = fake_run(tmp_path / "b", METHODS[2:], evaluated=True)
    for part in (a, b):
        roa = json.loads((part / "roa.json").read_text())
        write_json_atomic(part / "roa.json", {**roa, "points_sha256": file_sha256(part / "roa_points.npz")})
    merge_dirs(tmp_path / "out", [a, b])  # the pairs agree: fine, and the merged pair agrees too
    merged = json.loads((tmp_path / "out" / "roa.json").read_text())
    assert merged["points_sha256"] == file_sha256(tmp_path / "out" / "roa_points.npz")
    data = read_npz(b / "roa_points.npz")
    np.savez_compressed(b / "roa_points.npz", **{**data, "v": data["v"] + 1.0})  # "the next evaluation"
    with pytest.raises(ConfigError, match="b/roa_points.npz is not the one .*b/roa.json was written with"):
        merge_dirs(tmp_path / "out2", [a, b])
    assert main(["plot", str(b)]) == 2
    assert "is not the one" in capsys.readouterr().err and not (b / "figures").exists()


def test_refuses_bad_paths(tmp_path):
    a = fake_run(tmp_path / "a", METHODS[:2], evaluated=False, metrics=False)
    b = fake_run(tmp_path / "b", METHODS[2:], evaluated=False, metrics=False)
    with pytest.raises(ConfigError, match="at least two"):
        merge_dirs(tmp_path / "out", [a])
    with pytest.raises(ConfigError, match=f"RUN: {tmp_path / 'nowhere'} does not exist"):
        merge_dirs(tmp_path / "out", [a, tmp_path / "nowhere"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="empty has no config.json"):
        merge_dirs(tmp_path / "out", [a, tmp_path / "empty"])
    with pytest.raises(ConfigError, match="given twice"):
        merge_dirs(tmp_path / "out", [a, tmp_path / "a" / ".." / "a"])
    with pytest.raises(ConfigError, match="OUT: .* is \\(or holds\\) the input"):
        merge_dirs(a, [a, b], overwrite=True)
    with pytest.raises(ConfigError, match="OUT: .* is \\(or holds\\) the input"):
        merge_dirs(tmp_path, [a, b], overwrite=True)
    assert (a / "config.json").is_file()


def test_out_must_be_empty_unless_overwrite(tmp_path):
    a = fake_run(tmp_path / "a", METHODS[:2], evaluated=False, metrics=False)
    b = fake_run(tmp_path / "b", METHODS[2:], evaluated=False, metrics=False)
    out = tmp_path / "out"
    out.mkdir()
    merge_dirs(out, [a, b])  # an empty folder is fine
    with pytest.raises(ConfigError, match="OUT: .*out exists and is not empty; use --overwrite"):
        merge_dirs(out, [b, a])
    merge_dirs(out, [b, a], overwrite=True)
    assert json.loads((out / "config.json").read_text())["methods"] == list(METHODS[2:] + METHODS[:2])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "out"]  # no tmp or old folder left


def test_overwrite_never_replaces_a_folder_that_holds_no_run(tmp_path):
    a = fake_run(tmp_path / "a", METHODS[:2], evaluated=False, metrics=False)
    b = fake_run(tmp_path / "b", METHODS[2:], evaluated=False, metrics=False)
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    with pytest.raises(ConfigError, match="OUT: .*precious is not empty and holds no run"):
        merge_dirs(precious, [a, b], overwrite=True)
    assert (precious / "thesis.tex").read_text() == "years of work"


def test_a_failed_write_leaves_no_half_written_out(tmp_path, monkeypatch):
    import sacla_jax.rundir.merge as merge

    a = fake_run(tmp_path / "a", METHODS[:2])
    b = fake_run(tmp_path / "b", METHODS[2:])
    out = tmp_path / "out"
    merge_dirs(out, [a, b])
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(merge.np, "savez_compressed", boom)
    with pytest.raises(OSError, match="disk full"):
        merge_dirs(tmp_path / "new", [a, b])
    with pytest.raises(OSError, match="disk full"):
        merge_dirs(out, [a, b], overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "out"]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the old OUT is untouched


def test_merged_dir_cannot_be_resumed_evaluated_or_exported(tmp_path, capsys):
    from sacla_jax.cli import main
    from sacla_jax.rundir.checkpoint import CheckpointError
    from sacla_jax.rundir.export import load_run_state
    from sacla_jax.rundir.layout import RunDirError, prepare_run_dir

    a = fake_run(tmp_path / "a", METHODS[:2], evaluated=False)
    b = fake_run(tmp_path / "b", METHODS[2:], evaluated=False)
    out = tmp_path / "out"
    merge_dirs(out, [a, b])
    with pytest.raises(RunDirError, match="joined by `sacla-jax merge` and holds no checkpoints.*a, .*b"):
        prepare_run_dir(out, None, resume=True, overwrite=False)
    with pytest.raises(CheckpointError, match="holds no checkpoints"):
        load_run_state(out)
    assert main(["evaluate", str(out)]) == 2
    assert "holds no checkpoints; evaluate, resume or export its parts" in capsys.readouterr().err
    assert (out / "metrics.jsonl").read_text().count("\n") == 8 * len(STEPS)  # nothing appended


def test_plot_on_the_merged_directory(tmp_path, capsys):
    from sacla_jax.cli import main

    a = fake_run(tmp_path / "a", METHODS[:2])
    b = fake_run(tmp_path / "b", METHODS[2:])
    out = tmp_path / "out"
    assert main(["merge", str(out), str(a), str(b)]) == 0
    assert main(["plot", str(out)]) == 0
    pngs = sorted((out / "figures").glob("*.png"))
    names = [p.name for p in pngs]
    assert "fig2_pendulum_phase.png" in names and "fig3_curve_roa_true.png" in names
    assert sum(n.startswith("fig4_value_surface_") for n in names) == 4
    for p in pngs:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000, p
    assert main(["merge", str(out), str(a), str(b)]) == 2
    assert "not empty" in capsys.readouterr().err


def test_paper_report_names_the_programs_of_a_merged_grid(tmp_path):
    from experiments.paper import write_report

    original = fake_run(tmp_path / "grid")
    halves = [fake_run(tmp_path / "a", METHODS[:2]), fake_run(tmp_path / "b", METHODS[2:])]
    merge_dirs(tmp_path / "merged", halves)
    report = lambda run: write_report("pendulum", run, tmp_path / "r.md", "cmd", "cpu")
    text = report(tmp_path / "merged")
    assert "training wall time 4.0 min summed for 8 runs in 2 programs (split by method, same seeds; " \
           "joined with sacla-jax merge)" in text and "one program" not in text
    assert "runs in one program" in report(original)
    (tmp_path / "merged" / "summary.json").unlink()
    text = report(tmp_path / "merged")
    assert "training reached step 300 of 300" in text and "8 runs in 2 programs" in text
    assert "one program" not in text
    # the parts of experiments.parts: a seed of two methods each
    parts = [fake_run(tmp_path / f"{g}{s}", METHODS[2 * i:2 * i + 2], seeds=1, seed_offset=s)
             for s in range(2) for i, g in enumerate("ab")]
    merge_dirs(tmp_path / "by_both", parts)
    assert "in 4 programs (split by method and by seed; " in report(tmp_path / "by_both")
    by_seed = [fake_run(tmp_path / "s0", seeds=1), fake_run(tmp_path / "s1", seeds=1, seed_offset=1)]
    merge_dirs(tmp_path / "by_seed", by_seed)
    assert "in 2 programs (split by seed, same methods; " in report(tmp_path / "by_seed")


def test_paper_report_names_a_part_whose_time_is_not_all_on_record(tmp_path):
    from experiments.paper import write_report

    seg = lambda a, b: {"from_step": a, "to_step": b, "wall_s": 60.0, "finished": b == STEPS[-1]}
    halves = [fake_run(tmp_path / "a", METHODS[:2]), fake_run(tmp_path / "b", METHODS[2:])]
    for half, segments in zip(halves, ([seg(0, STEPS[-1])], [seg(100, STEPS[-1])]), strict=True):
        summary = json.loads((half / "summary.json").read_text())
        write_json_atomic(half / "summary.json", {**summary, "segments": segments})
    merge_dirs(tmp_path / "merged", halves)
    text = write_report("pendulum", tmp_path / "merged", tmp_path / "r.md", "cmd", "cpu")
    assert "joined with sacla-jax merge), a lower bound: b's steps 0-100 have no timing record" in text
    assert "a's steps" not in text


def test_paper_report_says_where_the_arm_does_not_reach(tmp_path):
    from experiments.paper import write_report

    run = fake_run(tmp_path / "grid")
    report = lambda: write_report("pendulum", run, tmp_path / "r.md", "cmd", "cpu")
    assert "does not get where the grid asks" not in report()
    roa_path = run / "roa.json"
    roa = json.loads(roa_path.read_text())
    for i, row in enumerate(roa["runs"]):
        row.update(unreached=90.0 + i, setup_failed=1.2, reach_error_median=1.4 + 0.01 * i)
    roa_path.write_text(json.dumps(roa))
    text = report()
    n = len(roa["runs"])
    assert (f"On the main points the arm does not get where the grid asks: 90.0-{90.0 + n - 1:.1f}% of them "
            f"settle more than 5 cm away (median distance up to {1.4 + 0.01 * (n - 1):.2f} m), and up to 1.2% "
            "cannot be set up at all") in text
    for row in roa["runs"]:
        row["unreached"] = 95.2
    roa_path.write_text(json.dumps(roa))
    assert "asks: 95.2% of them settle" in report()


def test_paper_report_says_where_the_lie_derivatives_are_rounding_level(tmp_path):
    from experiments.paper import write_report

    run = fake_run(tmp_path / "grid")
    report = lambda: write_report("pendulum", run, tmp_path / "r.md", "cmd", "cpu")
    roa_path = run / "roa.json"
    roa = json.loads(roa_path.read_text())
    n = len(roa["runs"])
    for i, row in enumerate(roa["runs"]):  # a minority of runs above 50 %: no note
        row.update(tiny_lv_true=60.0 if i < n // 2 else 10.0, tiny_lv_wm_mean=5.0, tiny_lv_wm_sample=1.0)
    roa_path.write_text(json.dumps(roa))
    assert "rounding-level" not in report()
    for i, row in enumerate(roa["runs"]):
        row.update(tiny_lv_true=86.0 + i, tiny_lv_wm_mean=43.0, tiny_lv_wm_sample=11.0 + i)
    roa_path.write_text(json.dumps(roa))
    assert (f"On the main points most true Lie derivatives are rounding-level: in 86-{86 + n - 1}% of the points "
            f"per run |LV| < 0.0002 x median V (wm-mean: 43%; wm-sample: 11-{11 + n - 1}%)") in report()


def test_refuses_parts_whose_wm_draws_were_keyed_differently(tmp_path):
    # A part evaluated before the draws were keyed by seed has no wm_draws field.
    from sacla_jax.eval.schema import WM_DRAWS

    a = fake_run(tmp_path / "a", METHODS[:2])
    b = fake_run(tmp_path / "b", METHODS[2:])
    _edit_json(a / "roa.json", lambda d: d.update(wm_draws=WM_DRAWS))
    with pytest.raises(ConfigError, match="roa.json wm_draws: .*a has .*seed.*b has None"):
        merge_dirs(tmp_path / "out", [a, b])
    _edit_json(b / "roa.json", lambda d: d.update(wm_draws=WM_DRAWS))
    merge_dirs(tmp_path / "out", [a, b])
    assert json.loads((tmp_path / "out" / "roa.json").read_text())["wm_draws"] == WM_DRAWS


def test_paper_report_gives_the_training_time_of_every_segment(tmp_path):
    # A run trained over two processes (stopped by a time limit, then resumed): the report
    # states the whole training time and the last rate, from segments.jsonl or summary.json.
    from experiments.paper import write_report
    from sacla_jax.rundir.segments import append_segment

    run = fake_run(tmp_path / "grid")
    report = lambda: write_report("pendulum", run, tmp_path / "r.md", "cmd", "cpu")
    (run / "summary.json").unlink()
    base = {"runs": 8, "platform": "gpu", "device_kind": "H200", "devices": 1, "ended": "2026-12-15T16:00:00Z"}
    rate = lambda r: {"steps_per_s_after_first_chunk": r / 8, "run_steps_per_s_after_first_chunk": r}
    append_segment(run, {**base, "from_step": 0, "to_step": 100, "wall_s": 90.0, "finished": False, **rate(16.0)})
    assert ("(no summary.json), after 1.5 min (16 run-steps/s after compile) of training; "
            "all 8 runs in one program") in report()
    segments = append_segment(run, {**base, "from_step": 100, "to_step": 300, "wall_s": 60.0, "finished": True,
                                    **rate(4208.0)})
    assert ("after 2.5 min in 2 training processes (resumed from checkpoints; the last at 4,208 run-steps/s "
            "after compile) of training") in report()
    (run / "summary.json").write_text(json.dumps({"runs": 8, "wall_s": 150.0, "segments": segments, "steps": 300}))
    assert ("training wall time 2.5 min in 2 training processes (resumed from checkpoints; the last at 4,208 "
            "run-steps/s after compile); all 8 runs in one program") in report()
    segments[-1]["run_steps_per_s_after_first_chunk"] = None  # its process ran one chunk only
    (run / "summary.json").write_text(json.dumps({"runs": 8, "wall_s": 150.0, "segments": segments, "steps": 300}))
    assert "training wall time 2.5 min in 2 training processes (resumed from checkpoints); all 8" in report()


def test_paper_report_copies_figures_as_small_palette_pngs(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from experiments.paper import copy_figures

    src = tmp_path / "figures"
    src.mkdir()
    fig, ax = plt.subplots(figsize=(3.2, 2.4), dpi=200)
    t = np.linspace(0, 6, 400)
    for k in range(4):
        ax.plot(t, np.sin(t + k), label=f"run {k}")
        ax.fill_between(t, np.sin(t + k) - 0.2, np.sin(t + k) + 0.2, alpha=0.2)
    ax.legend()
    fig.savefig(src / "curve.png")
    plt.close(fig)
    (src / "notes.txt").write_text("kept as is")
    copy_figures(src, tmp_path / "out")
    original = np.asarray(Image.open(src / "curve.png").convert("RGB"), dtype=float)
    copied = Image.open(tmp_path / "out" / "curve.png")
    assert copied.mode == "P" and copied.size == Image.open(src / "curve.png").size
    diff = np.abs(np.asarray(copied.convert("RGB"), dtype=float) - original)
    assert diff.mean() < 1.0 and np.quantile(diff, 0.999) < 24  # alike to the eye, pixel by pixel
    assert (tmp_path / "out" / "curve.png").stat().st_size < 0.6 * (src / "curve.png").stat().st_size
    assert (tmp_path / "out" / "notes.txt").read_text() == "kept as is"


def test_paper_report_only_takes_the_env_of_the_run(tmp_path, capsys):
    from experiments.paper import main

    run = fake_run(tmp_path / "fetch", env="fetch_reach", evaluated=False, metrics=False)
    with pytest.raises(SystemExit):
        main(["--env", "pendulum", "--report-only", str(run), "--results", str(tmp_path / "r.md")])
    err = capsys.readouterr().err
    assert "--env pendulum: --report-only" in err and "is a fetch_reach run" in err
    with pytest.raises(SystemExit):
        main(["--report-only", str(tmp_path / "nothing")])
    assert "not a run directory" in capsys.readouterr().err
    assert not (tmp_path / "r.md").exists()


def test_overwrite_never_replaces_a_trained_run_nor_one_in_use(tmp_path, lock_holder):
    # --overwrite replaces an earlier merge only: a trained run's checkpoints exist nowhere
    # else, and a directory a trainer holds is refused, empty or not
    a = fake_run(tmp_path / "a", METHODS[:2], evaluated=False, metrics=False)
    b = fake_run(tmp_path / "b", METHODS[2:], evaluated=False, metrics=False)
    trained = fake_run(tmp_path / "trained", METHODS[:2], evaluated=False, metrics=False)
    (trained / "checkpoints" / "200").mkdir(parents=True)
    with pytest.raises(ConfigError, match="OUT: .*trained is a trained run directory, not an earlier merge's"):
        merge_dirs(trained, [a, b], overwrite=True)
    assert (trained / "checkpoints" / "200").is_dir()
    out = tmp_path / "out"
    merge_dirs(out, [a, b])
    merge_dirs(out, [b, a], overwrite=True)  # an earlier merge: replaced
    trainer = lock_holder(tmp_path / "new")
    with pytest.raises(ConfigError, match=f"new is in use by process {trainer.pid} \\(train"):
        merge_dirs(tmp_path / "new", [a, b])
    assert not (tmp_path / "new").exists()


def test_paper_report_names_the_runs_that_failed_in_training(tmp_path):
    from experiments.paper import write_report

    run = fake_run(tmp_path / "grid")
    report = lambda: write_report("pendulum", run, tmp_path / "r.md", "cmd", "cpu")
    assert "- runs failed in training: none" in report()
    summary = json.loads((run / "summary.json").read_text())
    failed = {"run": 3, "method": "polyc:0.5", "seed": 1, "step": 150, "quantity": "nlf_loss"}
    (run / "summary.json").write_text(json.dumps({**summary, "failed_runs": [failed]}))
    assert "- runs failed in training: run 3 (polyc:0.5, seed 1): nlf_loss non-finite at step 150" in report()
    (run / "summary.json").unlink()
    assert "runs failed in training" not in report()  # nothing to tell from
