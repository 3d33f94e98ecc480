"""The paper's figures (headless matplotlib), from a run directory's roa.json, roa_points.npz
and metrics.jsonl (written by `sacla-jax evaluate` and `sacla-jax train`).

1. Fetch 3-D action arrows at 512 points, coloured by the sign of LV (paper Fig. 1)
2. pendulum phase plot theta vs theta_dot coloured by sign and size of LV (paper Fig. 2)
3. ROA % against training steps, mean and std over seeds, a line per method (Fig. 3)
4. Lyapunov value surface M over one episode, N WM samples per step (Fig. 4)
5. WM-estimated against true Lie derivative per test point (new)

Figures 1 and 2 show the first seed of each method; their titles name that seed and carry
the ROA % mean +- std over all seeds, and a caption under them says so. Figures 4 and 5 say
on their face when V is flat or the true LV rounding-level there (roa.flatness), so that a
reader does not take noise for a result. Sizes are for a paper column (3.4 in wide), 7 pt.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import FuncFormatter, MaxNLocator  # noqa: E402

import envs  # noqa: E402
from sacla_jax.core.config import ConfigError  # noqa: E402
from sacla_jax.eval.roa import FLAT_V_SPREAD, REACH_TOL, TINY_LV, TINY_LV_WARN, flatness  # noqa: E402
from sacla_jax.rundir.files import points_mismatch, read_json  # noqa: E402
from sacla_jax.rundir.files import read_metrics as _read_metrics  # noqa: E402

COLUMN_WIDTH = 3.4  # inches
DPI = 200
BLUE, RED = "#1f4fbf", "#c8261e"
RC = {
    "font.size": 7,
    "axes.titlesize": 7,
    "axes.labelsize": 7,
    "xtick.labelsize": 6,
    "ytick.labelsize": 6,
    "legend.fontsize": 6,
    "axes.linewidth": 0.6,
    "lines.linewidth": 1.0,
}


def method_label(method: str) -> str:
    name, _, beta = method.partition(":")
    return name.upper() if not beta else f"{name.upper()} ($\\beta$={beta})"


def _fname(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-." else "_" for c in text)


def _title(method: str, stats: dict | None, key: str, seed=None) -> str:
    """"SACLA (beta=0.5), seed 0: ROA 61.50 +- 16.38%": the seed the panel shows, and the
    mean and std over all the method's seeds (the caption says how many)."""
    stat = (stats or {}).get(method, {}).get(key)
    label = method_label(method) if seed is None else f"{method_label(method)}, seed {seed}"
    if not stat or stat.get("mean") is None:
        return label
    return f"{label}: ROA {stat['mean']:.2f} $\\pm$ {stat['std']:.2f}%"


def _seed_count(stats: dict) -> str:
    """"5 seeds", or "2-5 seeds" when the methods have different numbers."""
    counts = sorted({len(entry.get("seeds", [])) for entry in stats.values()})
    if not counts:
        return "its seeds"
    low, high = counts[0], counts[-1]
    return f"{low} seed{'s' * (high > 1)}" if low == high else f"{low}-{high} seeds"


def _span(low: float, high: float, fmt: str = ".0f") -> str:
    """"95" or "86-98": one number when the runs agree to the shown digits."""
    a, b = format(low, fmt), format(high, fmt)
    return a if a == b else f"{a}-{b}"


def _caption(fig, text: str) -> None:
    """A note under everything drawn (what the panels show, what the titles average)."""
    bottom = fig.get_tightbbox(fig.canvas.get_renderer()).y0 / fig.get_figheight()
    fig.text(0.5, bottom - 0.01, text, ha="center", va="top", fontsize=5.5, wrap=True)


def _grid(n: int) -> tuple[int, int]:
    cols = min(n, 2)
    return math.ceil(n / cols), cols


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def _first_runs(methods: np.ndarray) -> dict[str, int]:
    """{method: index of its first run} in order of appearance."""
    first: dict[str, int] = {}
    for i, m in enumerate(methods):
        first.setdefault(str(m), i)
    return first


# --------------------------------------------------------------------------------------
# Figures from arrays


def phase_plot(points, lies: dict, titles: dict, path: Path, estimator: str = "wm_sample",
               caption: str | None = None) -> Path:
    """Fig. 2: theta vs theta_dot, blue LV < 0, red LV > 0, intensity by |LV|.

    points (n, 4) = [x, theta, x_dot, theta_dot]; lies {method: (n,)}. One colour scale
    for all panels (|LV| clipped at its 95th percentile), so panels compare; a LV that is
    not finite is drawn red, as eq. 10 counts it (not decreasing).
    """
    points = np.asarray(points)
    all_abs = np.concatenate([np.abs(np.asarray(v)[np.isfinite(v)]) for v in lies.values()] + [[0.0]])
    scale = float(np.percentile(all_abs, 95)) or 1.0
    rows, cols = _grid(len(lies))
    with plt.rc_context(RC):
        fig, axes = plt.subplots(
            rows, cols, figsize=(COLUMN_WIDTH, 1.75 * rows + 0.3), squeeze=False, sharex=True, sharey=True
        )
        fig.subplots_adjust(hspace=0.45)  # two-line titles must clear the panel above
        th, td = points[:, 1], points[:, 3]
        ux, uy = np.unique(th), np.unique(td)
        regular = len(ux) * len(uy) == len(points) and len(ux) > 1 and len(uy) > 1
        norm = Normalize(-scale, scale)
        for ax, (method, lie) in zip(axes.flat, lies.items(), strict=False):
            lie = np.nan_to_num(np.asarray(lie), nan=scale, posinf=scale, neginf=-scale)
            if regular:  # a grid: one cell per point
                img = np.full((len(uy), len(ux)), np.nan)
                img[np.searchsorted(uy, td), np.searchsorted(ux, th)] = lie
                dx, dy = (ux[1] - ux[0]) / 2, (uy[1] - uy[0]) / 2
                sc = ax.imshow(img, origin="lower", cmap="bwr", norm=norm, aspect="auto",
                               extent=(ux[0] - dx, ux[-1] + dx, uy[0] - dy, uy[-1] + dy),
                               interpolation="nearest")
            else:
                sc = ax.scatter(th, td, c=lie, cmap="bwr", norm=norm, s=2, linewidths=0, rasterized=True)
            ax.plot(0, 0, marker="+", color="k", ms=4, mew=0.8)
            ax.set_title(titles.get(method, method_label(method)).replace(": ", "\n"))
        for ax in axes.flat[len(lies):]:
            ax.axis("off")
        for ax in axes[-1]:
            ax.set_xlabel(r"$\theta$ (rad)")
        for ax in axes[:, 0]:
            ax.set_ylabel(r"$\dot\theta$ (rad/s)")
        cbar = fig.colorbar(sc, ax=axes.ravel().tolist(), shrink=0.8, pad=0.02)
        cbar.set_label(f"LV ({estimator}), clipped at $\\pm${scale:.2g}")
        if caption:
            _caption(fig, caption)
        return _save(fig, path)


def arrow_plot_3d(points, actions, lies: dict, titles: dict, path: Path, goal=None,
                  caption: str | None = None) -> Path:
    """Fig. 1: Fetch action arrows at the grid points, blue LV < 0, red LV >= 0.

    points (n, 16) (grip_pos = columns 6:9), actions {method: (n, 4)}, lies {method: (n,)}.
    Axes are the gripper position relative to the goal, in metres.
    """
    points = np.asarray(points)
    goal = points[0, 3:6] if goal is None else np.asarray(goal)
    pos = points[:, 6:9] - goal
    span = float(np.max(np.abs(pos))) or 1.0
    rows, cols = _grid(len(lies))
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(COLUMN_WIDTH, 1.9 * rows + 0.4))
        for i, (method, lie) in enumerate(lies.items()):
            ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
            act = np.asarray(actions[method])[:, :3]
            neg = np.asarray(lie) < 0
            rgba = matplotlib.colors.to_rgba_array
            colors = np.where(neg[:, None], rgba(BLUE), rgba(RED))
            ax.quiver(
                pos[:, 0], pos[:, 1], pos[:, 2], act[:, 0], act[:, 1], act[:, 2],
                length=0.25 * span, colors=colors, linewidths=0.5, arrow_length_ratio=0.3,
            )
            ax.scatter([0], [0], [0], color="k", s=8, marker="*")
            ax.set_title(titles.get(method, method_label(method)).replace(": ", "\n"), pad=0)
            for setter in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
                setter(-1.1 * span, 1.1 * span)
            ax.set_xlabel("x (m)", labelpad=-8)
            ax.set_ylabel("y (m)", labelpad=-8)
            ax.set_zlabel("z (m)", labelpad=-9)
            ax.tick_params(pad=-3)
        # 3-D panels overlap their neighbours' axis labels at column width without the gaps
        fig.subplots_adjust(wspace=0.25, hspace=0.35)
        fig.legend(
            handles=[
                Line2D([], [], color=BLUE, lw=1.2, label="LV < 0"),
                Line2D([], [], color=RED, lw=1.2, label=r"LV $\geq$ 0"),
                Line2D([], [], color="k", marker="*", lw=0, ms=4, label="goal"),
            ],
            loc="lower center", ncol=3, frameon=False, bbox_to_anchor=(0.5, 1.0),
        )
        if caption:
            _caption(fig, caption)
        return _save(fig, path)


def roa_curves(rows: list[dict], key: str, path: Path, ylabel: str | None = None) -> Path | None:
    """Fig. 3: `key` (e.g. roa_wm_sample) against steps: mean line, +-std band per method
    (the sample std over the seeds evaluated at that step; the legend says so)."""
    by_method: dict[str, dict[int, list[float]]] = {}
    for row in rows:
        if row.get(key) is None or not np.isfinite(row[key]):
            continue
        by_method.setdefault(row["method"], {}).setdefault(int(row["step"]), []).append(float(row[key]))
    if not by_method:
        return None
    with plt.rc_context(RC):
        fig, ax = plt.subplots(figsize=(COLUMN_WIDTH, 2.2))
        seeds = max(len(v) for per_step in by_method.values() for v in per_step.values())
        for method, per_step in by_method.items():
            steps = np.array(sorted(per_step))
            vals = [np.array(per_step[s]) for s in steps]
            mean = np.array([v.mean() for v in vals])
            std = np.array([v.std(ddof=1) if v.size > 1 else 0.0 for v in vals])
            (line,) = ax.plot(steps, mean, label=method_label(method), marker="o", ms=2)
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)
        ax.set_xlabel("training steps")
        # "175k", not "175000": long tick labels run into each other at column width
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1000:g}k" if v else "0"))
        if ylabel is None and key.startswith("sublevel_"):
            ylabel = f"certified sublevel set, % of box ({key.removeprefix('sublevel_')})"
        ax.set_ylabel(ylabel or f"% negative LV ({key.removeprefix('roa_')})")
        ax.grid(alpha=0.3, lw=0.4)
        band = f"mean, band $\\pm$1 s.d. over {seeds} seeds" if seeds > 1 else "1 seed"
        ax.legend(frameon=False, title=band, title_fontsize=6)
        return _save(fig, path)


def value_surface(surface: dict, title: str, path: Path) -> Path:
    """Fig. 4: M = {(t, V(x~'_i), P(x~'_i))}: N WM draws per step, side and top views.

    surface: v_samples (T, N), log_density (T, N), alive (T,), v_true (T,) and optionally
    log_density_true (T,). The density axis is log P (the raw product of normals spans
    tens of orders of magnitude).
    """
    v = np.asarray(surface["v_samples"])
    logp = np.asarray(surface["log_density"])
    alive = np.asarray(surface.get("alive", np.ones(v.shape[0]))) > 0
    t = np.broadcast_to(np.arange(v.shape[0])[:, None], v.shape)
    v, logp, t = v[alive], logp[alive], t[alive]
    v_true = np.asarray(surface["v_true"])[alive]
    t_true = np.arange(len(alive))[alive]
    z_true = np.asarray(surface.get("log_density_true", np.full(len(alive), np.nan)))[alive]
    true_label = "true trajectory"
    if not np.all(np.isfinite(z_true)):  # no density to place it by: drawn along the top
        z_true = np.full_like(v_true, np.nanmax(logp) if logp.size else 0.0)
        true_label = "true trajectory (side view: at the top, its density not finite)"
    flat = _flat_note(np.concatenate([v.ravel(), v_true]))
    v_label, v_short = r"$V(\tilde x_{t+1})$", "V"
    if flat:  # drawn about its median, scaled: matplotlib's offset text would cover the axis label
        title = f"{title}\n{flat}"
        v_ref = float(np.median(v_true)) if v_true.size else 0.0
        dev = float(np.max(np.abs(np.concatenate([v.ravel(), v_true]) - v_ref))) or 1.0
        unit = 10.0 ** math.floor(math.log10(dev))
        v, v_true = (v - v_ref) / unit, (v_true - v_ref) / unit
        v_short = f"(V - {v_ref:.4g}) / {unit:.0e}"
        v_label = rf"$(V(\tilde x_{{t+1}})$ - {v_ref:.6g}) / {unit:.0e}"
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(COLUMN_WIDTH, 4.2))
        norm = Normalize(*np.percentile(logp, [2, 100])) if logp.size else None
        ax = fig.add_subplot(2, 1, 1, projection="3d")
        ax.scatter(t.ravel(), v.ravel(), logp.ravel(), c=logp.ravel(), cmap="viridis", norm=norm, s=0.6,
                   linewidths=0, rasterized=True)
        ax.plot(t_true, v_true, z_true, color=RED, lw=0.9)
        ax.view_init(elev=12, azim=-60)
        ax.set_title("side view", pad=0)
        ax.set_xlabel("t", labelpad=-6)
        ax.set_ylabel(v_short, labelpad=-6)
        ax.set_zlabel("log P", labelpad=-6)
        ax.tick_params(pad=-2)
        ax = fig.add_subplot(2, 1, 2)
        order = np.argsort(logp.ravel())
        sc = ax.scatter(t.ravel()[order], v.ravel()[order], c=logp.ravel()[order], cmap="viridis", norm=norm,
                        s=1.0, linewidths=0, rasterized=True)
        ax.plot(t_true, v_true, color=RED, lw=0.9, label=true_label)
        ax.set_title("top view")
        ax.set_xlabel("t (steps)")
        ax.set_ylabel(v_label)
        ax.legend(loc="upper right", framealpha=0.8)
        fig.colorbar(sc, ax=ax, pad=0.02).set_label(r"log $P(\tilde x_{t+1} \mid x_t, u_t)$")
        fig.suptitle(title, y=1.02 if flat else 0.99)
        fig.subplots_adjust(hspace=0.3)
        return _save(fig, path)


def _flat_note(v) -> str:
    """"V flat: ..." when V's spread is below roa.FLAT_V_SPREAD of its median, else ""."""
    spread = flatness(v, {})["v_spread"]
    if np.isfinite(spread) and spread < FLAT_V_SPREAD:
        return f"V flat: max - min = {spread:.1e} of its median, its LV rounding-level"
    return ""


def lie_scatter(wm_lies: dict, true_lies: dict, titles: dict, path: Path, estimator: str,
                caption: str | None = None) -> Path:
    """Fig. 5: WM-estimated against true LV per test point (all seeds), y = x line.

    Points off the diagonal are where the WM misleads the metric; the quadrants where the
    signs disagree are shaded, and the title gives the sign agreement. `caption` says where
    the true LVs are rounding-level or measured from other states (plot_run builds it).
    """
    rows, cols = _grid(len(wm_lies))
    with plt.rc_context(RC):
        fig, axes = plt.subplots(rows, cols, figsize=(COLUMN_WIDTH, 1.6 * rows + 0.3), squeeze=False)
        for ax, method in zip(axes.flat, wm_lies, strict=False):
            a = np.asarray(wm_lies[method]).ravel()
            b = np.asarray(true_lies[method]).ravel()
            ok = np.isfinite(a) & np.isfinite(b)
            a, b = a[ok], b[ok]
            lim = float(np.percentile(np.abs(np.concatenate([a, b, [0.0]])), 99.5)) or 1.0
            lim *= 1.05
            ax.fill_between([-lim, 0], 0, lim, color=RED, alpha=0.08, lw=0)
            ax.fill_between([0, lim], -lim, 0, color=RED, alpha=0.08, lw=0)
            ax.scatter(b, a, s=0.8, alpha=0.4, color=BLUE, linewidths=0, rasterized=True)
            ax.plot([-lim, lim], [-lim, lim], color="k", lw=0.6)
            ax.axhline(0, color="0.5", lw=0.4)
            ax.axvline(0, color="0.5", lw=0.4)
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            for axis in (ax.xaxis, ax.yaxis):  # Fetch LVs are ~1e-4: five long labels would overlap
                axis.set_major_locator(MaxNLocator(nbins=3, symmetric=True))
            ax.ticklabel_format(style="sci", scilimits=(-2, 3))
            agree = 100.0 * np.mean((a < 0) == (b < 0)) if a.size else float("nan")
            ax.set_title(f"{titles.get(method, method_label(method))}\nsign agrees {agree:.1f}%")
            ax.set_xlabel("true LV")
            ax.set_ylabel(f"LV ({estimator})")
        for ax in axes.flat[len(wm_lies):]:
            ax.axis("off")
        fig.tight_layout()
        if caption:
            _caption(fig, caption)
        return _save(fig, path)


# --------------------------------------------------------------------------------------
# A run directory


def _true_lie_caption(result: dict) -> str:
    """Fig. 5's warnings from roa.json's per-run rows (main point set): how many true LVs
    are rounding-level (tiny_lv_true) and how many points the arm does not reach."""

    def span(key):
        vals = [row[key] for row in result.get("runs", []) if row.get(key) is not None]
        return (min(vals), max(vals)) if vals else None

    notes = []
    tiny = span("tiny_lv_true")
    if tiny and tiny[1] >= TINY_LV_WARN:
        notes.append(f"{_span(*tiny)}% of the true LVs per run are rounding-level "
                     f"(|LV| < {TINY_LV:g} x median V): their signs are noise.")
    unreached = span("unreached")
    if unreached and unreached[1] >= 1.0:
        notes.append(f"{_span(*unreached)}% of the points settle more than "
                     f"{REACH_TOL * 100:.0f} cm from where the grid asks: there the true LV is of another state.")
    return " ".join(notes)


def read_metrics(path: Path) -> list[dict]:
    return _read_metrics(path, ConfigError, "RUN: ")


def plot_run(
    run_dir: Path, out_dir: Path | None = None, estimator: str = "wm_sample", log=None,
    evaluation_dir: Path | None = None,
) -> list[Path]:
    """Draw every figure the run directory has data for; return the PNG paths. The point
    figures come from `evaluation_dir`'s roa.json and roa_points.npz (default `run_dir`),
    the training curves from `run_dir`'s metrics.jsonl; `out_dir` defaults to
    `evaluation_dir`/figures."""
    run_dir = Path(run_dir)
    ev = run_dir if evaluation_dir is None else Path(evaluation_dir)
    label = "RUN: " if evaluation_dir is None else "--evaluation: "
    out = Path(out_dir) if out_dir is not None else ev / "figures"
    result = read_json(ev / "roa.json", ConfigError, label) if (ev / "roa.json").is_file() else None
    again = None if evaluation_dir is None else f"sacla-jax evaluate {run_dir} --out {ev}"
    if result is not None and (why := points_mismatch(ev, result, again=again)):
        raise ConfigError(f"{label}{why}")  # titles from one evaluation over points of another: refuse
    data = dict(np.load(ev / "roa_points.npz")) if (ev / "roa_points.npz").is_file() else None
    written: list[Path] = []
    if result is not None and data is not None:
        written += _point_figures(result, data, out, estimator)
        written += _surface_figures(data, out)
        written += _lie_figures(result, data, out)
    written += _curve_figures(read_metrics(run_dir / "metrics.jsonl"), out)
    for path in written:
        (log or (lambda *a: None))(f"wrote {path}")
    return written


def _point_figures(result: dict, data: dict, out: Path, estimator: str) -> list[Path]:
    """Fig. 2 (a phase plot: the pendulum) or Fig. 1 (3-D action arrows: Fetch), as the env
    says (its roa_figure), by the first seed of each method; the requested estimator's LV,
    else the first one the evaluation has."""
    first = _first_runs(data["run_method"])
    est = estimator if f"lie_{estimator}" in data else next(
        (e for e in ("wm_sample", "wm_mean", "true") if f"lie_{e}" in data), None
    )
    if est is None:
        return []
    stats = result["methods"]
    seeds = data["run_seed"] if "run_seed" in data else None
    titles = {m: _title(m, stats, f"roa_{est}", None if seeds is None else int(seeds[r])) for m, r in first.items()}
    main_n = result["point_sets"].get("main", {}).get("n", len(data["points"]))
    caption = (f"Each panel: the first seed of its method. Titles: ROA % ({est}) on the "
               f"{main_n:,} test points, mean $\\pm$ s.d. over {_seed_count(stats)}.")
    figure = envs.env_class(result["env"]).roa_figure
    if figure == "phase":
        lies = {m: data[f"lie_{est}"][r] for m, r in first.items()}
        return [phase_plot(data["points"], lies, titles, out / "fig2_pendulum_phase.png", est, caption)]
    if figure == "arrows":
        sfx = "_arrows" if f"lie_{est}_arrows" in data else ""
        lies = {m: data[f"lie_{est}{sfx}"][r] for m, r in first.items()}
        acts = {m: data[f"action{sfx}"][r] for m, r in first.items()}
        goal = result["point_sets"].get("main", {}).get("goal")
        caption = (f"Arrows: the action (x, y, z) at {len(data[f'points{sfx}']):,} points around the "
                   f"goal, coloured by the sign of LV ({est}). " + caption)
        return [arrow_plot_3d(data[f"points{sfx}"], acts, lies, titles, out / "fig1_fetch_arrows.png", goal,
                              caption)]
    return []


def _surface_figures(data: dict, out: Path) -> list[Path]:
    """Fig. 4, one per evaluated episode (a method's first seed)."""
    if "surface_v_samples" not in data:
        return []
    written = []
    for i, method in enumerate(data["surface_method"]):
        surf = {k.removeprefix("surface_"): v[i] for k, v in data.items()
                if k.startswith("surface_") and k not in ("surface_method", "surface_run")}
        title = f"{method_label(str(method))}, N={surf['v_samples'].shape[1]}"
        written.append(value_surface(surf, title, out / f"fig4_value_surface_{_fname(str(method))}.png"))
    return written


def _lie_figures(result: dict, data: dict, out: Path) -> list[Path]:
    """Fig. 5: each WM estimator's LV against the true one, every run of each method."""
    if "lie_true" not in data:
        return []
    methods = list(_first_runs(data["run_method"]))
    runs_of = {m: [i for i, mm in enumerate(data["run_method"]) if mm == m] for m in methods}
    titles = {m: method_label(m) for m in methods}
    written = []
    for wm_est in ("wm_sample", "wm_mean"):
        if f"lie_{wm_est}" not in data:
            continue
        wm_l = {m: data[f"lie_{wm_est}"][runs_of[m]] for m in methods}
        tr_l = {m: data["lie_true"][runs_of[m]] for m in methods}
        path = out / f"fig5_lie_{wm_est}_vs_true.png"
        written.append(lie_scatter(wm_l, tr_l, titles, path, wm_est, _true_lie_caption(result)))
    return written


def _curve_figures(rows: list[dict], out: Path) -> list[Path]:
    """Fig. 3, one per ROA or sublevel key logged in training (metrics.jsonl)."""
    keys = sorted({k for r in rows for k in r if k.startswith(("roa_", "sublevel_"))})
    paths = [roa_curves(rows, key, out / f"fig3_curve_{_fname(key)}.png") for key in keys]
    return [p for p in paths if p is not None]
