"""The training progress line."""

from __future__ import annotations

import math
import sys
import time

import numpy as np


class Progress:
    """One status line: steps/s, ETA, mean episode return and losses.

    The rate is measured from the first update on, so the first chunk's compilation does not
    drag the rate and the ETA down for the rest of the run (in-training evaluations, which
    recur, stay in it)."""

    def __init__(self, total: int, start: int, enabled: bool = True, clock=time.perf_counter):
        self.total, self.enabled, self.clock = total, enabled, clock
        self.mark = (start, clock())  # (step, time) the rate is measured from
        self.first = True

    def rate(self, step: int) -> float:
        """Steps per second (of each run) since the mark; the first call moves the mark."""
        mark_step, mark_time = self.mark
        now = self.clock()
        rate = (step - mark_step) / max(now - mark_time, 1e-9)
        if self.first:
            self.mark, self.first = (step, now), False
        return rate

    def update(self, step: int, rows: list[dict], num_runs: int) -> None:
        if not self.enabled:
            return
        rate = self.rate(step)
        eta = (self.total - step) / max(rate, 1e-9)
        frac = step / self.total
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        mean = lambda k: np.nanmean([r[k] for r in rows])
        line = (
            f"\r[{bar}] {step}/{self.total} {rate * num_runs:,.0f} run-steps/s "
            f"ETA {hms(eta)} | return {mean('episode_return'):.1f} "
            f"critic {mean('critic_loss'):.3g} actor {mean('actor_loss'):.3g} "
            f"nlf {mean('nlf_loss'):.3g} wm {mean('wm_loss'):.3g} LV<0 {mean('neg_lie_share'):.2f}"
        )
        print(line, end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled:
            print(file=sys.stderr)


def hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    seconds = int(seconds)
    return f"{seconds // 3600:d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"
