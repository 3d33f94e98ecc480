"""`sacla-jax merge OUT RUN1 RUN2 ...`: join run directories trained as separate programs.

The paper's grid is split by method or by seed over several device calls (one call may run
10 minutes) or sessions, and sweeps are trained on different machines. A run's PRNG key
depends only on its seed (trainer.run_keys), so the parts hold the runs of the seeds one
program would have trained (bit for bit on a CPU with the default runs_block; elsewhere
under other rounding: docs/reliability.md); joining their small result files gives a run
directory that `sacla-jax plot` and `python -m experiments.paper --report-only` read
exactly as one. Only `methods`,
`seeds` and `seed_offset` may differ between the parts, and together they must make a full
grid: every method (in the order the parts first name them) with every seed of one
contiguous range, each run in exactly one part. The merged config.json is that grid and
each run takes its index in the grid's runs(), so the merged files are laid out as one
program's.
The ROA evaluation (in training and `evaluate`) keys each run's WM draws by its seed
(roa.run_eval_keys), so a part evaluates its runs as the one program would. Checkpoints
are not merged (too large): the merged directory cannot be evaluated again, resumed or
exported; its parts can.
"""

from __future__ import annotations

import dataclasses
import json
import secrets
import shutil
import zipfile
from pathlib import Path

import numpy as np

from sacla_jax.core.config import Config, ConfigError
from sacla_jax.eval.schema import npz_kind, summarize, summary_keys
from sacla_jax.rundir.files import (
    file_sha256,
    points_mismatch,
    read_json,
    read_metrics,
    write_json_atomic,
    write_npz_atomic,
    write_text_atomic,
)
from sacla_jax.rundir.layout import MERGED_FROM
from sacla_jax.rundir.lock import hold

OPTIONAL = ("metrics.jsonl", "roa.json", "roa_points.npz")
# roa.json fields that belong to the merged directory, not to an evaluation setting
ROA_OWN = ("run_dir", "runs", "methods", "points_sha256")


@dataclasses.dataclass
class Part:
    """One input run directory, read into memory (all its files are small)."""

    path: Path
    raw_config: dict
    config: Config
    runs: list[dict]
    metrics: list[dict] | None = None
    roa: dict | None = None
    points: dict[str, np.ndarray] | None = None
    summary: dict | None = None

    @property
    def has(self) -> dict[str, bool]:
        return {"metrics.jsonl": self.metrics is not None, "roa.json": self.roa is not None,
                "roa_points.npz": self.points is not None}


def _read_json(path: Path):
    return read_json(path, ConfigError, "RUN: ")


def read_part(path: Path) -> Part:
    path = Path(path)
    for name in ("config.json", "runs.json"):
        if not (path / name).is_file():
            raise ConfigError(f"RUN: {path} has no {name}, so it is not a run directory")
    raw = _read_json(path / "config.json")
    try:
        config = Config.from_dict(raw)
    except ConfigError as err:
        raise ConfigError(f"config.json: {path}: {err}") from None
    part = Part(path, raw, config, _read_json(path / "runs.json"))
    if (path / "metrics.jsonl").is_file():
        part.metrics = read_metrics(path / "metrics.jsonl", ConfigError, "RUN: ")
    if (path / "roa.json").is_file():
        part.roa = _read_json(path / "roa.json")
        if why := points_mismatch(path, part.roa):
            raise ConfigError(f"RUN: {why}")
    if (path / "roa_points.npz").is_file():
        try:
            with np.load(path / "roa_points.npz") as data:
                part.points = {name: data[name] for name in data.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise ConfigError(f"RUN: {path / 'roa_points.npz'}: unreadable ({err})") from None
    if (path / "summary.json").is_file():
        part.summary = _read_json(path / "summary.json")
    return part


# --------------------------------------------------------------------------------------
# Pure joins: parts in, merged content out (ConfigError naming the field and the folders)


def merge_config(parts: list[Part]) -> dict:
    """The first part's config.json with every part's methods (in first-named order) and the
    union of their seeds, which must be one contiguous range."""
    first = parts[0]
    mine = first.config.to_dict()
    free = ("env", "methods", "seeds", "seed_offset")
    names = ["env"] + [f.name for f in dataclasses.fields(Config) if f.name not in free]
    for part in parts[1:]:
        theirs = part.config.to_dict()
        for name in names:
            if mine[name] != theirs[name]:
                why = ("runs of different envs cannot be joined" if name == "env" else
                       "only methods and seeds may differ between merged runs, so that the merged config's "
                       "runs() are the joined runs")
                raise ConfigError(f"{name}: {first.path} has {mine[name]!r}, {part.path} has {theirs[name]!r}; {why}")
    seeds = sorted({s for p in parts for s in range(p.config.seed_offset, p.config.seed_offset + p.config.seeds)})
    if seeds != list(range(seeds[0], seeds[-1] + 1)):
        ranges = ", ".join(f"{p.path} {p.config.seed_offset}-{p.config.seed_offset + p.config.seeds - 1}"
                           for p in parts)
        raise ConfigError(f"seeds: the parts' seeds are not one contiguous range ({ranges}), "
                          "which the merged config's seed_offset and seeds must name")
    merged = dict(first.raw_config)
    merged["methods"] = list(dict.fromkeys(m for part in parts for m in part.raw_config["methods"]))
    merged["seeds"], merged["seed_offset"] = len(seeds), seeds[0]
    return merged


def _run_key(row: dict) -> str:
    """What names a run apart from its index: method, beta, seed and any sweep values."""
    return json.dumps({k: v for k, v in row.items() if k != "run"}, sort_keys=True)


def merge_runs(parts: list[Part], merged_config: dict) -> list[dict]:
    """runs.json of the merged grid; refuses a run held twice, or a run of the grid that no
    part holds."""
    seen: dict[str, Path] = {}
    for part in parts:
        if part.runs != part.config.runs():
            raise ConfigError(f"runs.json: {part.path}: the rows do not match its config.json's runs()")
        for row in part.runs:
            key = _run_key(row)
            if key in seen:
                raise ConfigError(
                    f"runs: method {row['method']!r} seed {row['seed']} is in both {seen[key]} and {part.path}; "
                    "a run may be merged once"
                )
            seen[key] = part.path
    rows = Config.from_dict(merged_config).runs()
    for row in rows:
        if _run_key(row) not in seen:
            raise ConfigError(
                f"runs: method {row['method']!r} seed {row['seed']} is in no input; the merged grid needs every "
                "method with every seed (train the missing runs, or merge fewer parts)"
            )
    return rows


def run_maps(parts: list[Part], merged_runs: list[dict]) -> list[list[int]]:
    """Per part, the merged index of each of its runs, in its runs.json order."""
    index = {_run_key(row): row["run"] for row in merged_runs}
    return [[index[_run_key(row)] for row in part.runs] for part in parts]


def _check_row(part: Part, row: dict, where: str) -> None:
    """`row` (metrics or roa.json) belongs to a run of `part`: index, method and seed agree."""
    run = row.get("run")
    if not isinstance(run, int) or not 0 <= run < len(part.runs):
        raise ConfigError(f"{where}: {part.path}: run {run!r} is not in its runs.json ({len(part.runs)} runs)")
    info = part.runs[run]
    if (row.get("method"), row.get("seed")) != (info["method"], info["seed"]):
        raise ConfigError(
            f"{where}: {part.path}: run {run} is {row.get('method')!r} seed {row.get('seed')}, but "
            f"runs.json has {info['method']!r} seed {info['seed']}"
        )


def merge_metrics(parts: list[Part], maps: list[list[int]]) -> list[dict]:
    """metrics.jsonl rows with the merged run index, sorted by (step, run) as one program logs them."""
    last = {}
    rows = []
    for part, index in zip(parts, maps, strict=True):
        for row in part.metrics:
            _check_row(part, row, "metrics.jsonl")
            rows.append({**row, "run": index[row["run"]]})  # same key order: lines stay identical
        last[part.path] = max((r["step"] for r in part.metrics), default=0)
    # Parts that stopped at different steps would give curves that end at different steps.
    if len(set(last.values())) > 1:
        (a, sa), (b, sb) = min(last.items(), key=lambda kv: kv[1]), max(last.items(), key=lambda kv: kv[1])
        raise ConfigError(
            f"metrics.jsonl: {a} reaches step {sa}, {b} step {sb}; train (--resume) every part to the same step"
        )
    rows.sort(key=lambda r: (r["step"], r["run"]))
    return rows


def merge_roa(parts: list[Part], maps: list[list[int]], out: Path) -> dict:
    """roa.json: the evaluation settings (checked equal), every run's row, methods re-summarized."""
    first = parts[0].roa
    for part in parts[1:]:
        for name in sorted((set(first) | set(part.roa)) - set(ROA_OWN)):
            if first.get(name) != part.roa.get(name):
                raise ConfigError(
                    f"roa.json {name}: {parts[0].path} has {first.get(name)!r}, {part.path} has "
                    f"{part.roa.get(name)!r}; evaluate every part with the same settings"
                )
    rows = []
    for part, index in zip(parts, maps, strict=True):
        if [r.get("run") for r in part.roa["runs"]] != list(range(len(part.runs))):
            raise ConfigError(f"roa.json runs: {part.path}: the rows are not the runs of its runs.json")
        for row in part.roa["runs"]:
            _check_row(part, row, "roa.json runs")
            rows.append({**row, "run": index[row["run"]]})
    rows.sort(key=lambda r: r["run"])
    settings = {k: v for k, v in first.items() if k != "points_sha256"}  # set for the merged npz on writing
    return {**settings, "run_dir": str(out), "runs": rows, "methods": summarize(rows, summary_keys(rows))}


def _check_points_alike(parts: list[Part]) -> None:
    first = parts[0].points
    for part in parts[1:]:
        if set(part.points) != set(first):
            name = sorted(set(part.points) ^ set(first))[0]
            have, lack = (parts[0], part) if name in first else (part, parts[0])
            raise ConfigError(
                f"roa_points.npz {name}: in {have.path} but not in {lack.path}; "
                "evaluate every part with the same settings (--no-surface, --box, --estimators)"
            )
        for name in (n for n in first if npz_kind(n) == "points"):
            a, b = first[name], part.points[name]
            if a.shape != b.shape or a.dtype != b.dtype or not np.array_equal(a, b):
                raise ConfigError(
                    f"roa_points.npz {name}: the test points of {parts[0].path} and {part.path} differ; "
                    "evaluate every part on the same points (--points, --box)"
                )


def _leading(part: Part, name: str, rows: int, what: str) -> np.ndarray:
    arr = part.points[name]
    if arr.ndim == 0 or arr.shape[0] != rows:
        raise ConfigError(
            f"roa_points.npz {name}: {part.path}: leading axis {arr.shape[:1]}, expected {rows} ({what})"
        )
    return arr


def _trailing_alike(parts: list[Part], name: str, pieces: list[np.ndarray]) -> None:
    """The parts' arrays `name` stack only with equal shapes past the leading axis. roa.json
    does not record every setting that sets them (the value surface's --surface-samples and
    --surface-steps), so a difference is named here rather than failing inside numpy."""
    for part, arr in zip(parts[1:], pieces[1:], strict=True):
        if arr.shape[1:] != pieces[0].shape[1:]:
            hint = ("--surface-samples, --surface-steps" if name.startswith("surface_")
                    else "--points, --box, --estimators")
            raise ConfigError(
                f"roa_points.npz {name}: {parts[0].path} has shape {pieces[0].shape[1:]} per row, "
                f"{part.path} has {arr.shape[1:]}; evaluate every part with the same settings ({hint})"
            )


def merge_points(parts: list[Part], maps: list[list[int]], merged_runs: list[dict]) -> dict[str, np.ndarray]:
    """roa_points.npz: points* kept once (checked equal); per-run arrays placed at the merged
    run index; surface_* (one row per method, from its first run) kept for the runs that are
    their method's first run in the merged grid, surface_run moved to the merged index."""
    _check_points_alike(parts)
    first_of_method = {}
    for row in merged_runs:
        first_of_method.setdefault(row["method"], row["run"])
    surface_keep = []  # (merged run, part, row in the part's surface arrays)
    for part, index in zip(parts, maps, strict=True):
        if "surface_run" in part.points:
            local = _leading(part, "surface_run", len(part.points["surface_run"]), "surface runs")
            surface_keep += [(index[int(r)], part, i) for i, r in enumerate(local)
                             if index[int(r)] in first_of_method.values()]
    surface_keep.sort(key=lambda item: item[0])
    out = {}
    for name in parts[0].points:
        kind = npz_kind(name)
        if kind == "points":
            out[name] = parts[0].points[name]
        elif kind == "run":
            pieces = [_leading(part, name, len(part.runs), "runs") for part in parts]
            _trailing_alike(parts, name, pieces)
            # result_type: the widest of the parts' dtypes (string lengths differ by method)
            merged = np.empty((len(merged_runs), *pieces[0].shape[1:]), np.result_type(*pieces))
            for arr, index in zip(pieces, maps, strict=True):
                merged[index] = arr
            out[name] = merged
        elif name == "surface_run":
            out[name] = np.array([run for run, _, _ in surface_keep], parts[0].points[name].dtype)
        else:
            _trailing_alike(parts, name, [_leading(part, name, len(part.points["surface_run"]), "surface runs")
                                          for part in parts])
            rows = [part.points[name][i] for _, part, i in surface_keep]
            out[name] = np.stack(rows) if rows else parts[0].points[name][:0]
    return out


def merge_summary(parts: list[Part], maps: list[list[int]]) -> dict | None:
    """summary.json when every part finished: wall times summed, per-run rows re-indexed, the
    parts' own summaries kept. None otherwise (experiments.paper then reports the step reached)."""
    if any(p.summary is None for p in parts):
        return None
    steps = {p.summary.get("steps") for p in parts}
    if len(steps) > 1:
        raise ConfigError(f"summary.json steps: the parts finished at different steps {sorted(steps)}")
    pairs = list(zip(parts, maps, strict=True))
    joined = lambda key: sorted(({**r, "run": index[r["run"]]} for p, index in pairs for r in p.summary.get(key, [])),
                                key=lambda r: r["run"])
    return {
        "steps": steps.pop(),
        "runs": sum(len(p.runs) for p in parts),
        "wall_s": float(sum(p.summary["wall_s"] for p in parts)),
        "failed_runs": joined("failed_runs"),
        "final": joined("final"),
        "parts": [{"path": str(p.path), "summary": p.summary} for p in parts],
    }


# --------------------------------------------------------------------------------------
# The merged directory: built beside OUT, renamed into place when complete


def _check_paths(out: Path, inputs: list[Path], overwrite: bool) -> None:
    if len(inputs) < 2:
        raise ConfigError("RUN: give at least two run directories to merge")
    resolved = [p.resolve() for p in inputs]
    for i, path in enumerate(inputs):
        if not path.is_dir():
            raise ConfigError(f"RUN: {path} does not exist or is not a folder")
        if resolved[i] in resolved[:i]:
            raise ConfigError(f"RUN: {path} is given twice")
        if resolved[i] == out.resolve() or out.resolve() in resolved[i].parents:
            raise ConfigError(f"OUT: {out} is (or holds) the input {path}; choose another OUT")
    if out.exists():
        if not out.is_dir():
            raise ConfigError(f"OUT: {out} exists and is not a folder")
        if any(out.iterdir()) and not (out / "config.json").is_file():  # not a run: never replaced
            raise ConfigError(f"OUT: {out} is not empty and holds no run (no config.json); choose another OUT")
        if any(out.iterdir()) and not overwrite:
            raise ConfigError(f"OUT: {out} exists and is not empty; use --overwrite to replace it, or another OUT")
        if any(out.iterdir()) and not (out / MERGED_FROM).is_file():  # its checkpoints exist nowhere else
            raise ConfigError(f"OUT: {out} is a trained run directory, not an earlier merge's (no {MERGED_FROM}); "
                              "--overwrite replaces only those: choose another OUT")


def merge_dirs(out: Path, inputs: list[Path], overwrite: bool = False) -> dict:
    """Join `inputs` into the run directory `out`; return what was merged (see describe)."""
    out, inputs = Path(out), [Path(p) for p in inputs]
    _check_paths(out, inputs, overwrite)
    parts = [read_part(p) for p in inputs]
    for name in OPTIONAL:
        have = [p for p in parts if p.has[name]]
        if have and len(have) < len(parts):
            lack = next(p for p in parts if not p.has[name])
            raise ConfigError(f"{name}: {have[0].path} has one, {lack.path} has none; every part needs it, or none")

    # Everything is joined (and checked) in memory before anything is written.
    config = merge_config(parts)
    runs = merge_runs(parts, config)
    maps = run_maps(parts, runs)
    files = {"config.json": config, "runs.json": runs}
    if parts[0].metrics is not None:
        files["metrics.jsonl"] = "".join(json.dumps(r) + "\n" for r in merge_metrics(parts, maps))
    if parts[0].roa is not None:
        files["roa.json"] = merge_roa(parts, maps, out)
    if parts[0].points is not None:
        files["roa_points.npz"] = merge_points(parts, maps, runs)
    summary = merge_summary(parts, maps)
    if summary is not None:
        files["summary.json"] = summary
    files[MERGED_FROM] = {
        "inputs": [
            {"path": str(p.path.resolve()), "methods": list(p.raw_config["methods"]),
             "seeds": [p.config.seed_offset + s for s in range(p.config.seeds)], "runs": len(p.runs),
             "merged_runs": index, "finished": p.summary is not None}
            for p, index in zip(parts, maps, strict=True)
        ],
        "files": sorted(files) + [MERGED_FROM],
        "checkpoints": "not merged (too large): evaluate, resume or export the inputs",
    }

    out.parent.mkdir(parents=True, exist_ok=True)
    with hold(out, ConfigError, what="merge"):  # no trainer, and no other merge, on OUT meanwhile
        _check_paths(out, inputs, overwrite)  # again, now that nothing else can change OUT
        _write_merged(out, files)
    return {"out": out, "runs": files["runs.json"], "files": list(files), "parts": files[MERGED_FROM]["inputs"]}


def _write_merged(out: Path, files: dict) -> None:
    """`files` (name -> content) into a folder beside `out`, renamed into place when complete."""
    tmp = out.with_name(f"{out.name}.tmp-{secrets.token_hex(4)}")
    tmp.mkdir()
    try:
        # the npz first: the merged roa.json names it by its digest, as evaluate's does
        for name in sorted(files, key=lambda n: not n.endswith(".npz")):
            content = files[name]
            if name == "roa.json" and "roa_points.npz" in files:
                content = {**content, "points_sha256": file_sha256(tmp / "roa_points.npz")}
            if name.endswith(".npz"):
                write_npz_atomic(tmp / name, content)
            elif name.endswith(".jsonl"):
                write_text_atomic(tmp / name, content)
            else:
                write_json_atomic(tmp / name, content)
        _install(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # gone already unless a write failed


def _install(tmp: Path, out: Path) -> None:
    """Rename the complete `tmp` to `out`; an old `out` (checked replaceable) is moved aside first."""
    if not out.exists():
        tmp.rename(out)
        return
    old = out.with_name(f"{out.name}.old-{secrets.token_hex(4)}")
    out.rename(old)
    tmp.rename(out)
    shutil.rmtree(old)


def describe(info: dict) -> str:
    """A few lines: runs per method and where they came from, the files written."""
    lines = [f"merged {len(info['parts'])} run directories into {info['out']}: {len(info['runs'])} runs"]
    for part in info["parts"]:
        mine = [info["runs"][i] for i in part["merged_runs"]]
        for method in dict.fromkeys(r["method"] for r in mine):
            seeds = [r["seed"] for r in mine if r["method"] == method]
            lines.append(f"  {method:<14} {len(seeds)} run(s), seeds {', '.join(map(str, seeds))}  from {part['path']}")
    lines.append(f"files: {', '.join(info['files'])}")
    if "summary.json" not in info["files"]:
        lines.append("no summary.json: not every part has one (a part stopped before total_steps)")
    lines.append("checkpoints are not merged: evaluate, resume or export the inputs")
    return "\n".join(lines)
