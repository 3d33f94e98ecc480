"""The SACLA authors' code and sacla-jax timed side by side on this machine, alternating,
as the table of docs/performance.md (CPU, side by side).

  python -m experiments.side_by_side --authors-python AUTHORS_VENV/bin/python \\
      --authors-src AUTHORS_CHECKOUT [--rounds 3] [--chunk 500 --chunks 3]

(or set SACLA_AUTHORS_PYTHON and SACLA_AUTHORS_SRC; docs/performance.md says how to set the
authors' code up). Each round times, per env, in this order: the authors' code in 1
process, sacla-jax with 1 run, the authors' code in 2 processes at once (their rates
summed), sacla-jax with 20 runs; each in a fresh process. The authors' side is
experiments/authors_timer.py under their Python (steady state, `--authors-steps` env steps,
the first 600 untimed), ours `python -m sacla_jax.bench --skip-env --envs ENV --runs N
--chunk C --chunks K`. It prints the medians over the rounds (with the range) and the
ratio of ours to the authors' best of 1 or 2 processes, in env steps per second summed
over runs. A machine shared with other work makes any one figure noisy: compare medians.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

AUTHORS_ENV_IDS = {"pendulum": "InvertedPendulum-v4", "fetch_reach": "FetchReach-v4"}
TIMER = Path(__file__).with_name("authors_timer.py")


def authors_rate(python: str, src: str, env: str, steps: int, processes: int) -> float:
    """The authors' env steps/s, summed over `processes` processes run at once."""
    cmd = [python, str(TIMER), "--authors-src", src, "--env", AUTHORS_ENV_IDS[env], "--steps", str(steps)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
             for _ in range(processes)]
    rates = []
    for proc in procs:
        out, _ = proc.communicate()
        if proc.returncode:
            raise SystemExit(f"{' '.join(cmd)} failed (exit {proc.returncode})")
        rates.append(parse_authors_line(out))
    return sum(rates)


def parse_authors_line(out: str) -> float:
    """steps_per_s of experiments/authors_timer.py's one stdout line."""
    for line in out.splitlines():
        if line.startswith("AUTHORS "):
            fields = dict(part.split("=", 1) for part in line.split()[1:])
            return float(fields["steps_per_s"])
    raise SystemExit(f"no AUTHORS line in the timer's output: {out!r}")


def ours_rate(env: str, runs: int, chunk: int, chunks: int) -> float:
    """sacla-jax's run-steps/s (median of the bench's timed chunks), in a fresh process."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "bench.json")
        cmd = [sys.executable, "-m", "sacla_jax.bench", "--skip-env", "--envs", env, "--runs", str(runs),
               "--chunk", str(chunk), "--chunks", str(chunks), "--json", out]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with open(out) as f:
            return float(json.load(f)["train"][0]["run_steps_per_s"])


RUN_ORDER = (("authors", 1), ("ours", 1), ("authors", 2), ("ours", 20))  # alternating
COLUMNS = (("authors", 1), ("authors", 2), ("ours", 1), ("ours", 20))
HEADERS = {("authors", 1): "authors, 1 process", ("authors", 2): "authors, 2 processes (sum)",
           ("ours", 1): "ours, 1 run", ("ours", 20): "ours, 20 runs"}


def cell(values: list[float]) -> str:
    """Median, and the range where there are several values."""
    med = statistics.median(values)
    if len(values) == 1:
        return f"{med:,.0f}"
    return f"{med:,.0f} ({min(values):,.0f}-{max(values):,.0f})"


def table(results: dict[tuple[str, str, int], list[float]], envs: list[str]) -> str:
    """The markdown table: per env the medians of each column and the ratios of ours (1
    run, 20 runs) to the authors' best median of 1 or 2 processes."""
    header = ["env", *(HEADERS[c] for c in COLUMNS), "1 run / authors' best", "20 runs / authors' best"]
    lines = ["| " + " | ".join(header) + " |", "| --- " + "| ---: " * (len(header) - 1) + "|"]
    for env in envs:
        med = {c: statistics.median(results[(env, *c)]) for c in COLUMNS if results.get((env, *c))}
        best = max((med[c] for c in med if c[0] == "authors"), default=float("nan"))
        ratio = lambda runs, med=med, best=best: f"{med[('ours', runs)] / best:.2f}x" if ("ours", runs) in med else ""
        cells = [cell(results[(env, *c)]) if results.get((env, *c)) else "" for c in COLUMNS]
        lines.append("| " + " | ".join([env, *cells, ratio(1), ratio(20)]) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--authors-python", default=os.environ.get("SACLA_AUTHORS_PYTHON"),
                        help="the Python of the authors' venv (default $SACLA_AUTHORS_PYTHON)")
    parser.add_argument("--authors-src", default=os.environ.get("SACLA_AUTHORS_SRC"),
                        help="the authors' checkout, with src/prob_lyap (default $SACLA_AUTHORS_SRC)")
    parser.add_argument("--envs", default="pendulum,fetch_reach")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--authors-steps", type=int, default=3600, help="env steps per authors' process")
    parser.add_argument("--chunk", type=int, default=500, help="sacla-jax bench --chunk")
    parser.add_argument("--chunks", type=int, default=3, help="sacla-jax bench --chunks")
    args = parser.parse_args(argv)
    if not args.authors_python or not args.authors_src:
        parser.error("give --authors-python and --authors-src (or SACLA_AUTHORS_PYTHON, SACLA_AUTHORS_SRC)")
    envs = [e for e in args.envs.split(",") if e]
    results: dict[tuple[str, str, int], list[float]] = {}
    for r in range(args.rounds):
        for env in envs:
            for side, n in RUN_ORDER:
                rate = (authors_rate(args.authors_python, args.authors_src, env, args.authors_steps, n)
                        if side == "authors" else ours_rate(env, n, args.chunk, args.chunks))
                results.setdefault((env, side, n), []).append(rate)
                print(f"round {r + 1}: {env}, {HEADERS[(side, n)]}: {rate:,.1f} env steps/s", flush=True)
    print()
    print(table(results, envs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
