"""Figures: headless, from a small fake run directory (no training, no MJX)."""

import json

import matplotlib
import numpy as np
import pytest

from sacla_jax import plots
from sacla_jax.eval.schema import summarize

PNG = b"\x89PNG\r\n\x1a\n"
RUNS = [
    {"run": 0, "method": "sac", "beta": 0.0, "seed": 0},
    {"run": 1, "method": "sac", "beta": 0.0, "seed": 1},
    {"run": 2, "method": "sacla:0.5", "beta": 0.5, "seed": 0},
    {"run": 3, "method": "sacla:0.5", "beta": 0.5, "seed": 1},
]


def fake_run(path, env="pendulum", with_metrics=True):
    rng = np.random.default_rng(0)
    path.mkdir(parents=True, exist_ok=True)
    (path / "runs.json").write_text(json.dumps(RUNS))
    if env == "pendulum":
        ax = np.linspace(-2, 2, 11)
        th, td = np.meshgrid(ax, ax, indexing="ij")
        points = np.stack([0 * th.ravel(), th.ravel(), 0 * th.ravel(), td.ravel()], -1)
        n, a_dim, extra = 121, 1, {}
    else:
        ax = np.linspace(-2, 2, 3)
        goal = np.array([1.34, 0.75, 0.53])
        gx, gy, gz = np.meshgrid(ax, ax, ax, indexing="ij")
        grip = goal + np.stack([gx.ravel(), gy.ravel(), gz.ravel()], -1)
        n = 27
        points = np.concatenate([grip, np.broadcast_to(goal, (n, 3)), grip, np.zeros((n, 7))], -1)
        a_dim = 4
        extra = {"points_arrows": points, "lie_wm_sample_arrows": rng.normal(size=(4, n)),
                 "action_arrows": rng.uniform(-1, 1, (4, n, 4))}
    lie_true = rng.normal(size=(4, n))
    arrays = {
        "points": points,
        "lie_wm_sample": lie_true + 0.3 * rng.normal(size=(4, n)),
        "lie_wm_mean": lie_true + 0.1 * rng.normal(size=(4, n)),
        "lie_true": lie_true,
        "v": rng.uniform(size=(4, n)),
        "action": rng.uniform(-1, 1, (4, n, a_dim)),
        "run_method": np.array([r["method"] for r in RUNS]),
        "run_seed": np.array([r["seed"] for r in RUNS]),
        "surface_v_samples": rng.uniform(size=(2, 7, 10)),
        "surface_log_density": rng.normal(size=(2, 7, 10)),
        "surface_v_true": rng.uniform(size=(2, 7)),
        "surface_log_density_true": rng.normal(size=(2, 7)),
        "surface_alive": np.array([[1, 1, 1, 1, 1, 0, 0]] * 2, float),
        "surface_method": np.array(["sac", "sacla:0.5"]),
        "surface_run": np.array([0, 2]),
        **extra,
    }
    np.savez(path / "roa_points.npz", **arrays)
    rows = [{**r, "roa_wm_sample": float(100 * np.mean(arrays["lie_wm_sample"][r["run"]] < 0))} for r in RUNS]
    roa_json = {
        "env": env,
        "step": 300,
        "estimators": ["wm_sample", "wm_mean", "true"],
        "point_sets": {"main": {"box": 2.0, "points_per_axis": 11, "n": n}},
        "runs": rows,
        "methods": summarize(rows, ["roa_wm_sample"]),
    }
    (path / "roa.json").write_text(json.dumps(roa_json))
    if with_metrics:
        with (path / "metrics.jsonl").open("w") as fh:
            for step in (100, 200, 300):
                for r in RUNS:
                    fh.write(json.dumps({"step": step, **r, "roa_true": step / 10 + r["seed"],
                                         "critic_loss": 1.0}) + "\n")
    return path


def check_pngs(paths):
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == PNG and len(data) > 2000, p


def test_backend_is_headless():
    assert matplotlib.get_backend().lower() == "agg"


def test_plot_run_pendulum_writes_every_figure(tmp_path):
    run = fake_run(tmp_path / "run")
    paths = plots.plot_run(run)
    names = sorted(p.name for p in paths)
    assert names == sorted([
        "fig2_pendulum_phase.png",
        "fig3_curve_roa_true.png",
        "fig4_value_surface_sac.png",
        "fig4_value_surface_sacla_0.5.png",
        "fig5_lie_wm_sample_vs_true.png",
        "fig5_lie_wm_mean_vs_true.png",
    ])
    assert all(p.parent == run / "figures" for p in paths)
    check_pngs(paths)


def test_plot_run_fetch_draws_arrows(tmp_path):
    run = fake_run(tmp_path / "run", env="fetch_reach", with_metrics=False)
    paths = plots.plot_run(run, tmp_path / "out")
    names = {p.name for p in paths}
    assert "fig1_fetch_arrows.png" in names and "fig2_pendulum_phase.png" not in names
    assert not any(n.startswith("fig3") for n in names)  # no metrics rows
    check_pngs(paths)


def test_titles_carry_roa_mean_and_std():
    stats = {"sacla:0.5": {"roa_wm_sample": {"mean": 85.6, "std": 1.0}}}
    title = plots._title("sacla:0.5", stats, "roa_wm_sample")
    assert "85.60" in title and "1.00" in title and "SACLA" in title and "0.5" in title
    assert plots._title("sac", stats, "roa_wm_sample") == "SAC"
    # a panel shows one seed: its title names it, the caption counts the seeds averaged
    assert plots._title("sacla:0.5", stats, "roa_wm_sample", seed=3).startswith("SACLA ($\\beta$=0.5), seed 3: ")
    assert plots._seed_count({"sac": {"seeds": [0, 1, 2]}, "polyc:0.5": {"seeds": [0, 1, 2]}}) == "3 seeds"
    assert plots._seed_count({"sac": {"seeds": [0]}, "polyc:0.5": {"seeds": [0, 1]}}) == "1-2 seeds"


def test_flat_v_is_stamped_and_a_varied_one_is_not():
    # Fetch's learned V: 1.5047e-3 +- 3e-8 over an episode (fetch_reach_cpu.md's Fig. 4)
    flat = 1.5047e-3 + 3e-8 * np.random.default_rng(0).uniform(size=200)
    assert "V flat" in plots._flat_note(flat) and "2.0e-05" in plots._flat_note(flat)
    assert plots._flat_note(np.linspace(0.1, 2.0, 200)) == ""


def test_fig5_caption_warns_of_rounding_level_and_unreached_points():
    def result(tiny, unreached):
        return {"runs": [{"tiny_lv_true": t, "unreached": u} for t, u in zip(tiny, unreached, strict=True)]}

    text = plots._true_lie_caption(result([86.0, 98.4], [95.2, 95.2]))
    assert "86-98% of the true LVs" in text and "95% of the points settle" in text
    assert plots._true_lie_caption(result([3.0, 10.0], [0.0, 0.0])) == ""  # the pendulum: nothing to say
    assert plots._true_lie_caption({"runs": [{"run": 0}]}) == ""  # older roa.json rows


def test_roa_curves_need_data(tmp_path):
    assert plots.roa_curves([{"step": 1, "method": "sac", "critic_loss": 1.0}], "roa_true",
                            tmp_path / "x.png") is None
    assert not (tmp_path / "x.png").exists()


def test_summarize_mean_and_sample_std():
    rows = [{"method": "sac", "seed": s, "roa_true": v} for s, v in enumerate([60.0, 62.0, 64.0])]
    rows.append({"method": "polyc:0.5", "seed": 0, "roa_true": 70.0})
    out = summarize(rows, ["roa_true"])
    assert out["sac"]["roa_true"] == {"mean": pytest.approx(62.0), "std": pytest.approx(2.0)}
    assert out["polyc:0.5"]["roa_true"] == {"mean": 70.0, "std": 0.0}
    assert list(out) == ["sac", "polyc:0.5"]


def test_plot_cli_on_an_empty_folder_fails_clearly(tmp_path, capsys):
    from sacla_jax.cli import main

    (tmp_path / "runs.json").write_text(json.dumps(RUNS))
    assert main(["plot", str(tmp_path)]) == 2
    assert "evaluate" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "nowhere")]) == 2
    assert "not a run directory" in capsys.readouterr().err


@pytest.mark.parametrize("scale", [1e-4, 1e-2, 3.0])
def test_fig5_tick_labels_do_not_overlap(tmp_path, monkeypatch, scale):
    # Fetch LVs are ~1e-4: at column width, default ticks ("-0.0005", "0.0000", ...) ran
    # into each other. Every tick label's box must stay clear of its neighbours'.
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figures.append(fig) or path)
    g = np.random.default_rng(0)
    lies = {m: scale * g.normal(size=500) for m in ("sac", "sacla:0.5")}
    plots.lie_scatter(lies, {m: 0.1 * v for m, v in lies.items()}, {}, tmp_path / "f.png", "wm_sample")
    (fig,) = figures
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        for labels in (ax.get_xticklabels(), ax.get_yticklabels()):
            boxes = [t.get_window_extent(renderer) for t in labels if t.get_text() and t.get_visible()]
            assert len(boxes) >= 2
            for a, b in zip(boxes, boxes[1:], strict=False):
                assert not a.overlaps(b), [t.get_text() for t in labels]
    matplotlib.pyplot.close(fig)
