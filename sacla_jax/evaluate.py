"""`sacla-jax evaluate RUN`: the ROA three ways -> roa.json and roa_points.npz.

roa.json holds, per run, the ROA % of every estimator (and the sublevel-set share) on
every point set, and per method the mean and std over seeds (sample std, ddof=1; 0 for
one seed); roa_points.npz the per-point arrays the figures are drawn from
(eval/schema.py). The numbers are made again from the checkpoints (or the export) each
time, with the same numbers for the same settings.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np

from sacla_jax import settings
from sacla_jax.core.config import ConfigError
from sacla_jax.eval import basin, certificate, roa, stability
from sacla_jax.eval import certify as certify_core
from sacla_jax.eval.schema import (
    POINTS_PREFIX,
    SCALAR_PREFIXES,
    STD_NOTE,
    SURFACE_PREFIX,
    WM_DRAWS,
    scalar_keys,
    summarize,
    summary_keys,
)
from sacla_jax.rundir.export import load_run_params
from sacla_jax.rundir.files import file_sha256, read_json, write_json_atomic, write_npz_atomic
from sacla_jax.rundir.layout import RunDirError, merged_note
from sacla_jax.rundir.lock import hold


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """What `sacla-jax evaluate` takes besides RUN (None: the run's or the env's default)."""

    points_per_axis: int | None = None
    box: float | None = None
    estimators: tuple[str, ...] = roa.ESTIMATORS
    checkpoint: int | None = None
    num_samples: int | None = None  # WM draws per point (default: the run's lie_samples)
    seed: int = 0  # key of the WM draws and of the value-surface episode
    eq_radius: float | None = None  # sublevel estimate: points this close to g left out (default roa.EQ_TOL)
    surface: bool = True
    surface_samples: int = 100
    surface_steps: int | None = None  # default: the episode length, at most 100
    stability: bool = False  # the true basin by rollouts and the stability numbers (docs/stability.md)
    horizon: int | None = None  # the basin rollouts' T (default the env's basin_horizon)
    certificate: bool = True  # with stability: certify each run's V_set sublevel set (eval/certificate.py)
    cert_cells: int | None = None  # the certificate's refinement budget in cells (None: its default)

    def validate(self, run: Path) -> EvalSettings:
        """Check every value before anything is loaded; the message names the flag."""
        _positive_int("--points", self.points_per_axis, 2)
        if self.box is not None and not (math.isfinite(self.box) and self.box > 0):
            raise ConfigError(f"--box: half width must be a positive finite number, got {self.box}")
        try:
            estimators = roa.check_estimators(self.estimators)
        except ConfigError:
            raise ConfigError(f"--estimators: {self.estimators!r}; give a comma list of "
                              f"{', '.join(roa.ESTIMATORS)}") from None
        _positive_int("--samples", self.num_samples)
        if self.eq_radius is not None and not (math.isfinite(self.eq_radius) and self.eq_radius >= 0):
            raise ConfigError(f"--eq-radius: must be a finite distance >= 0, got {self.eq_radius}")
        _positive_int("--surface-samples", self.surface_samples)
        _positive_int("--surface-steps", self.surface_steps)
        _positive_int("--horizon", self.horizon)
        _positive_int("--cert-cells", self.cert_cells)
        if self.checkpoint is not None:
            steps = checkpoint_steps(run)
            if self.checkpoint not in steps:
                have = ", ".join(map(str, steps)) or "none"
                raise ConfigError(f"--checkpoint: no checkpoint at step {self.checkpoint} in {run}; have: {have}")
        return dataclasses.replace(self, estimators=estimators)


def _positive_int(flag: str, value, low: int = 1) -> None:
    if value is not None and value < low:
        raise ConfigError(f"{flag}: must be an integer >= {low}, got {value}")


def check_run_dir(run: Path) -> None:
    """RUN must be a run directory that holds parameters (not a merge's output)."""
    if not (Path(run) / "config.json").is_file():
        raise ConfigError(f"RUN: {run} has no config.json, so it is not a run directory")
    if merged_note(run):
        raise ConfigError(f"RUN: {merged_note(run)}")


def check_out_dir(run: Path, where: Path) -> None:
    """`evaluate --out` other than RUN itself must not be a run directory: an evaluation of
    one run's policies written into another's would pass for that run's."""
    if where.exists() and not where.is_dir():
        raise ConfigError(f"--out: {where} is a file, not a folder")
    if where.resolve() != run.resolve() and (where / "config.json").exists():
        raise ConfigError(f"--out: {where} is another run directory (it has config.json); give a folder "
                          f"of its own for this evaluation of {run}, or leave out --out")


def check_evaluation_of(run: Path, where: Path) -> None:
    """roa.json in `where` evaluated RUN's runs (the rows of runs.json), not another grid's."""
    runs = read_json(run / "runs.json", ConfigError, "RUN: ")
    rows = read_json(where / "roa.json", ConfigError, "--evaluation: ").get("runs", [])
    same = len(rows) == len(runs) and all(
        {k: row.get(k) for k in mine} == mine for row, mine in zip(rows, runs, strict=True))
    if not same:
        raise ConfigError(f"--evaluation: {where / 'roa.json'} evaluated other runs than {run / 'runs.json'} "
                          f"lists (it names {len(rows)} run(s), RUN has {len(runs)}); plot it with the run "
                          "directory it was made from")


def checkpoint_steps(run: Path) -> list[int]:
    """Steps `evaluate --checkpoint` can take: the checkpoints, or the export's one step
    where a run directory has no checkpoints (trained elsewhere, see export.load_run_params)."""
    folder = Path(run) / "checkpoints"
    if not folder.is_dir():
        meta = Path(run) / "export" / "export.json"
        try:
            return [int(json.loads(meta.read_text())["step"])] if meta.is_file() else []
        except (ValueError, KeyError, TypeError):
            return []
    return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit())


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _warn_unreached(rows: list[dict], sfx: str, name: str, log) -> None:
    """One line when the simulator cannot put the state at many test points (Fetch's +-2 m
    box): there the true estimator measures other states than the WM estimators."""
    worst = max(rows, key=lambda row: row[f"unreached{sfx}"])
    median = worst[f"reach_error_median{sfx}"]
    if worst[f"unreached{sfx}"] >= 1.0:
        log(
            f"note: {name} points: in up to {worst[f'unreached{sfx}']:.1f}% of them the start settles more than "
            f"{roa.REACH_TOL} from the requested state (median {median if median is None else round(median, 2)}) "
            f"and {worst[f'setup_failed{sfx}']:.1f}% could not be set up at all (non-finite state); the true "
            "estimator is measured from where the simulator really starts"
        )


def _warn_flat(row: dict, flat: dict, estimators, label: str, log) -> None:
    """A warning for a run whose ROA % on a point set counts rounding-level signs."""
    who = f"run {row['run']} ({row['method']}, seed {row['seed']})"
    if flat["v_spread"] < roa.FLAT_V_SPREAD:
        log(f"warning: {who}: V is flat on the {label} box (max - min = {flat['v_spread']:.1e} of its "
            f"median), so its LV values are rounding-level and its ROA % there is not a stability estimate")
        return
    tiny = {e: flat[f"tiny_lv_{e}"] for e in estimators if flat[f"tiny_lv_{e}"] >= roa.TINY_LV_WARN}
    if tiny:
        shares = ", ".join(f"{e} {share:.0f}%" for e, share in tiny.items())
        log(f"warning: {who}: on the {label} box most |LV| are below {roa.TINY_LV:g} x median V "
            f"({shares} of the points), where a recompiled program can flip their signs: that ROA % "
            f"counts rounding-level signs")


def _record_point_set(rows: list[dict], res: dict, estimators, sfx: str, label: str, log) -> None:
    """One point set's per-run scalars (ROA %, reach, flatness) into `rows`, with a warning
    for each run whose ROA % there counts rounding-level signs rather than stability."""
    for name in scalar_keys(res):
        for r, row in enumerate(rows):
            row[f"{name}{sfx}"] = _finite_or_none(res[name][r])
    if "reach_error" in res:
        for r, row in enumerate(rows):
            reach = roa.reach_summary(res["reach_error"][r])
            row.update({f"{k}{sfx}": _finite_or_none(val) for k, val in reach.items()})
        _warn_unreached(rows, sfx, label, log)
    for r, row in enumerate(rows):
        flat = roa.flatness(res["v"][r], {e: res[f"lie_{e}"][r] for e in estimators})
        row.update({f"{k}{sfx}": _finite_or_none(val) for k, val in flat.items()})
        _warn_flat(row, flat, estimators, label, log)


def _surface_arrays(env, nets, params, runs, key, settings_: EvalSettings) -> dict:
    """Fig. 4's value surface for the first run of each method, as roa_points.npz arrays."""
    first: dict[str, int] = {}
    for row in runs:
        first.setdefault(row["method"], row["run"])
    idx = np.array(list(first.values()))
    steps = settings_.surface_steps or min(int(getattr(env, "max_episode_steps", 100)), 100)
    surf = roa.make_value_surface(env, nets, num_samples=settings_.surface_samples, steps=steps)
    sub = jax.tree_util.tree_map(lambda x: x[idx], params)
    keys = roa.run_eval_keys(key, [runs[r]["seed"] for r in idx], len(idx))
    out = jax.device_get(jax.jit(jax.vmap(surf))(sub, keys))
    arrays = {f"{SURFACE_PREFIX}{name}": np.asarray(val) for name, val in out.items()}
    arrays[f"{SURFACE_PREFIX}run"] = idx
    arrays[f"{SURFACE_PREFIX}method"] = np.array(list(first))
    return arrays


@dataclasses.dataclass
class _Loaded:
    """One evaluation's inputs: the run's config, env and networks, its parameters."""

    config: object
    env: object
    nets: object
    params: object
    step: int
    runs: list[dict]

    @property
    def num_params(self) -> int:  # the parameters' runs axis (padded to the mesh, or not)
        return jax.tree_util.tree_leaves(self.params)[0].shape[0]


def _evaluate_point_sets(run: _Loaded, rows, key, sets: dict, figure_only: dict, opts: EvalSettings,
                         num_samples: int, eq_radius: float, log):
    """Evaluate every point set: per-point arrays for roa_points.npz, and (except for the
    figure-only sets) each set's description and its per-run numbers, recorded into rows."""
    seeds = [row["seed"] for row in run.runs]
    arrays: dict[str, np.ndarray] = {}
    described, results = {}, {}
    for i, ps in enumerate([*sets.values(), *figure_only.values()]):
        fn = roa.make_batched_evaluator(run.env, run.nets, ps.points, estimators=opts.estimators,
                                        num_samples=num_samples, eq_tol=eq_radius)
        keys = roa.run_eval_keys(jax.random.fold_in(key, i), seeds, run.num_params)
        res = jax.device_get(fn(run.params, keys))
        arrays[f"{POINTS_PREFIX}{ps.suffix}"] = np.asarray(ps.points)
        arrays.update({f"{name}{ps.suffix}": np.asarray(val) for name, val in res.items()
                       if not name.startswith(SCALAR_PREFIXES)})
        if ps.name in figure_only:
            continue
        described[ps.name], results[ps.name] = ps.info(), res
        _record_point_set(rows, res, opts.estimators, ps.suffix, ps.name, log)
    return arrays, described, results


def _stability(run: _Loaded, rows, sets: dict, results: dict, opts: EvalSettings, log) -> tuple[dict, list]:
    """The basin rollouts from the env's basin point set, each run's certificate (unless
    opts.certificate is off) and its soundness audit, and each run's stability numbers
    (eval/stability.py) into rows. Returns (per-point arrays for roa_points.npz, one
    certificate summary per run for roa.json; [] without certificates)."""
    name = run.env.basin_point_set
    if name not in sets:
        raise ConfigError(f"--stability: the rollouts start from the {name!r} points, which this evaluation "
                          f"does not have (leave out --box)")
    ps, res = sets[name], results[name]
    horizon = opts.horizon or run.env.basin_horizon
    log(f"stability: rolling out {ps.points.shape[0]} starts x {len(run.runs)} run(s) for 2 x {horizon} steps...")
    start = time.perf_counter()
    per_point = jax.device_get(basin.make_batched_basin_evaluator(run.env, run.nets, ps.points, horizon)(run.params))
    log(f"stability: rollouts took {time.perf_counter() - start:.0f} s")
    subsets = run.env.point_subsets(np.asarray(ps.points))
    lies = {e: res[f"lie_{e}"] for e in opts.estimators}
    summaries, certify, missing = [], opts.certificate, certificate.missing_attributes(run.env)
    if certify and missing:
        log(f"certificate: skipped, {type(run.env).__name__} does not describe a certificate domain "
            f"(lacks {', '.join(missing)})")
        certify = False
    per_run = [{k: v[r] for k, v in per_point.items()} for r in range(len(rows))]
    certs = [None] * len(rows)
    if certify:
        # the search is host-side numpy around batched MJX steps: runs in threads use more cores
        with ThreadPoolExecutor(_certificate_workers(len(rows))) as pool:
            certs = list(pool.map(lambda r: _certify_one(run, r, ps.points, subsets, per_run[r], opts.cert_cells, log),
                                  range(len(rows))))
    for r, row in enumerate(rows):
        one = per_run[r]
        cert = cert_v = None
        if certs[r] is not None:
            cert, cert_v, summary = certs[r]
            summaries.append(summary)
            row.update(stab_cert_level=cert.c_cert, stab_cert_hole_level=cert.hole_level,
                       stab_cert_violations=summary["audit"]["violations"],
                       stab_cert_seconds=cert.timings["total"])
        numbers = stability.run_stability(one, res["v"][r], {e: lie[r] for e, lie in lies.items()}, subsets,
                                          None if cert is None else cert.c_cert, cert_v)
        row.update({k: _finite_or_none(v) for k, v in numbers.items()})
    arrays = {f"basin_{k}{ps.suffix}": np.asarray(v) for k, v in per_point.items()}
    arrays.update({f"subset_{k}{ps.suffix}": np.asarray(v) for k, v in subsets.items()})
    return arrays, summaries


def _certificate_workers(num_runs: int) -> int:
    """Certificates computed at once: one per two cores (a search keeps about two busy)."""
    return max(1, min(num_runs, (os.cpu_count() or 1) // 2))


# V along a rollout is computed in float32 by the network; the audit allows its rounding
# (relative) before it calls a certified path one that left its level set.
AUDIT_V_ROUNDING = 1e-6


def _certify_one(run: _Loaded, r: int, points, subsets: dict, one: dict, cells, log):
    """(certificate, V_set at the points in float64, summary) of run r, the certificate
    audited against the rollouts `one` (basin_core's keys):
    every certified start must converge, keep V_set below max(c_cert, c_hole), and keep
    the state in D (the certificate's stated assumption on the free axes)."""
    params = jax.tree_util.tree_map(lambda a: a[r], run.params)
    label = f"{run.runs[r]['method']} seed {run.runs[r]['seed']}"
    log(f"certificate: {label}...")
    cert_settings = certificate.Settings() if cells is None else certificate.Settings(max_evaluations=cells)
    cert = certificate.certify_run(run.env, run.nets, params, points=points, masks=subsets, settings=cert_settings)
    v0 = certificate.v_set_fn(run.env, run.nets, params)(points)
    max_v = np.asarray(one["max_v"], float)
    v_paths = np.stack([v0, max_v * (1 - AUDIT_V_ROUNDING)], 1)
    max_abs = np.asarray(one["max_abs"], float)
    in_domain = np.all((max_abs <= -cert.lo) & (max_abs <= cert.hi), -1)
    audit = certify_core.audit(v_paths, cert.c_cert, np.asarray(one["converged"], bool) & in_domain,
                               cert.hole_level)
    summary = {"method": run.runs[r]["method"], "seed": run.runs[r]["seed"], **cert.summary(),
               "audit": {"certified": int(audit.certified.sum()), "violations": len(audit.violations),
                         "left_level_set": len(audit.left), "not_converged_or_left_domain": len(audit.not_converged),
                         "violating_points": np.asarray(points)[audit.violations[:20]].tolist()}}
    verdict = "sound" if audit.ok else f"{len(audit.violations)} SOUNDNESS VIOLATION(S)"
    log(f"certificate: {label}: c_cert {cert.c_cert:.4g} (hole {cert.hole_level:.3g}), "
        f"{int(audit.certified.sum())} test points certified, audit {verdict}, {cert.timings['total']:.0f} s"
        + (f"; {cert.zero_reason}" if cert.zero_reason else ""))
    return cert, v0, summary


def _roa_json(run_dir, run: _Loaded, opts: EvalSettings, num_samples, eq_radius, described, rows,
              certificates=()) -> dict:
    """roa.json: the evaluation's settings, every run's numbers and the per-method summary."""
    out = {
        "run_dir": str(run_dir),
        "env": run.config.env,
        "step": int(run.step),
        "estimators": list(opts.estimators),
        "num_samples": int(num_samples),
        "seed": int(opts.seed),
        "eq_radius": float(eq_radius),  # sublevel_*: points within it of the equilibrium left out
        "wm_draws": WM_DRAWS,
        "point_sets": described,
        "units": "roa_*, sublevel_* and undecided_* (LV exactly 0 or not finite) in % of the test "
        "points; level_* is the sublevel value c (null: every point decreases); v_spread = "
        "(max V - min V) / median V (below 1e-3: V is flat and the ROA % there means little); "
        "tiny_lv_* = % of the finite-LV points with |LV| < 2e-4 x median V, rounding-level signs",
        "std": STD_NOTE,
        "runs": rows,
        "methods": summarize(rows, summary_keys(rows)),
    }
    if certificates:
        out["certificates"] = list(certificates)  # one per run, in the order of runs
    return out


def evaluate_run(run_dir: Path, opts: EvalSettings = EvalSettings(), out_dir: Path | None = None,
                 log=print) -> dict:
    """Evaluate every run of `run_dir`; write roa.json and roa_points.npz into `out_dir`
    (default `run_dir`); return roa.json. One evaluation of a directory at a time (its
    evaluate lock), whatever its `out_dir`; training may go on."""
    run_dir = Path(run_dir)
    check_run_dir(run_dir)
    opts = opts.validate(run_dir)
    if out_dir is not None:
        check_out_dir(run_dir, Path(out_dir))
    with hold(run_dir, RunDirError, role="evaluate"):
        return _evaluate_locked(run_dir, opts, out_dir, log)


def _load(run_dir: Path, checkpoint) -> _Loaded:
    config, trainer, params, step = load_run_params(run_dir, checkpoint)
    return _Loaded(config, trainer.env.unwrapped, trainer.nets, params, step, config.runs())


def _evaluate_locked(run_dir: Path, opts: EvalSettings, out_dir, log) -> dict:
    settings.enable_compile_cache()
    run = _load(run_dir, opts.checkpoint)
    jax.config.update("jax_default_matmul_precision", run.config.matmul_precision)
    # WM draws keyed by each run's seed (roa.run_eval_keys): a run gets the same draws
    # whichever runs its program held.
    num_samples = run.config.lie_samples if opts.num_samples is None else opts.num_samples
    eq_radius = roa.EQ_TOL if opts.eq_radius is None else opts.eq_radius
    key = jax.random.PRNGKey(opts.seed)
    sets = roa.point_sets(run.env, opts.box, opts.points_per_axis)
    figure_only = roa.figure_point_sets(run.env, opts.box)
    log(f"evaluating {len(run.runs)} run(s) of {run_dir} at step {run.step}: "
        f"{', '.join(opts.estimators)}, K={num_samples} (compiling first)...")
    rows = [dict(r) for r in run.runs]
    arrays, described, results = _evaluate_point_sets(run, rows, key, sets, figure_only, opts, num_samples,
                                                       eq_radius, log)
    certificates = []
    if opts.stability:
        stability_arrays, certificates = _stability(run, rows, sets, results, opts, log)
        arrays.update(stability_arrays)
    if opts.surface:
        arrays.update(_surface_arrays(run.env, run.nets, run.params, run.runs, jax.random.fold_in(key, 1000), opts))
    arrays["run_method"] = np.array([r["method"] for r in run.runs])
    arrays["run_seed"] = np.array([r["seed"] for r in run.runs])
    result = _roa_json(run_dir, run, opts, num_samples, eq_radius, described, rows, certificates)
    out = run_dir if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_npz_atomic(out / "roa_points.npz", arrays)
    result["points_sha256"] = file_sha256(out / "roa_points.npz")  # the pair is one evaluation
    write_json_atomic(out / "roa.json", result)
    return result


def format_table(result: dict) -> str:
    """One table per point set: method, seeds, ROA % of each estimator, sublevel true."""
    lines = []
    for set_name, info in result["point_sets"].items():
        sfx = "" if set_name == "main" else f"_{set_name}"
        cols = [f"roa_{e}{sfx}" for e in result["estimators"]]
        if "true" in result["estimators"]:
            cols.append(f"sublevel_true{sfx}")
        lines.append(f"{result['env']} step {result['step']}, {set_name} box +-{info['box']:g} ({info['n']} points)")
        widths = [14, 6] + [17] * len(cols)
        names = ["method", "seeds"] + [c.removesuffix(sfx) for c in cols]
        lines.append("".join(n.ljust(w) for n, w in zip(names, widths, strict=True)))
        for method, entry in result["methods"].items():
            cells = [method, str(len(entry["seeds"]))]
            for c in cols:
                stat = entry.get(c, {"mean": None})
                cells.append("-" if stat["mean"] is None else f"{stat['mean']:.2f} +- {stat['std']:.2f}")
            lines.append("".join(s.ljust(w) for s, w in zip(cells, widths, strict=True)))
        lines.append("")
    return "\n".join(lines)
