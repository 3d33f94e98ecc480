"""What a training run shows while it runs, and the table it ends with.

On a terminal: one live line (rich), refreshed every second: a phase ("compiling the
training step", "training", "evaluating"), the bar, the steps, the speed after compile,
the time left and the latest mean episode return; it fits 80 columns. In a log file (stdout
not a terminal): a plain line at most every `interval` seconds and at each phase change,
never a carriage return. The trainer reports each finished sub-chunk of steps with
`done(step)`, so the display moves during a log interval too.
"""

from __future__ import annotations

import math
import sys
import threading
import time

from rich import box
from rich.console import Console
from rich.progress import BarColumn, TextColumn
from rich.progress import Progress as RichProgress
from rich.table import Table


def hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    seconds = int(seconds)
    return f"{seconds // 3600:d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class Rate:
    """Steps per second measured from the first report on: the first report ends the
    compilation, so its time does not drag the rate and the time left down."""

    def __init__(self, clock):
        self.clock = clock
        self.mark = None  # (step, time) the rate is measured from

    def update(self, step: int) -> float | None:
        now = self.clock()
        if self.mark is None:
            self.mark = (step, now)
            return None
        mark_step, mark_time = self.mark
        return (step - mark_step) / (now - mark_time) if now > mark_time and step > mark_step else None


class Progress:
    """Progress of `num_runs` runs from step `start` to `total` (see the module docstring).
    `stream`: where it writes (default stderr); `tty`: force the terminal or the plain mode."""

    def __init__(self, total: int, start: int, num_runs: int, enabled: bool = True, stream=None,
                 tty: bool | None = None, interval: float = 2.0, clock=time.perf_counter):
        self.total, self.num_runs, self.enabled, self.interval, self.clock = total, num_runs, enabled, interval, clock
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.step, self.phase, self.ret = start, "compiling the training step", None
        self.rate = Rate(clock)
        self.speed: float | None = None
        self._last_line = -math.inf
        self._lock = threading.Lock()
        self._live = None
        if enabled and self.tty:
            width = min(80, Console(file=self.stream).width)
            console = Console(file=self.stream, width=width, highlight=False, force_terminal=True)
            self._live = RichProgress(TextColumn("{task.description}"), BarColumn(bar_width=16),
                                      TextColumn("{task.fields[status]}"), console=console,
                                      refresh_per_second=1, transient=False)
            self._task = self._live.add_task(self._description(), total=total, completed=start,
                                             status=self._status())
            self._live.start()
        elif enabled:
            self._line(force=True)

    # ------------------------------------------------------------------ reports
    def set_phase(self, phase: str) -> None:
        with self._lock:
            self.phase = phase
            self._show(force=True)

    def done(self, step: int) -> None:
        """`step` env steps of every run are done (called from the trainer's sub-chunks)."""
        with self._lock:
            speed = self.rate.update(step)
            self.step, self.speed = step, speed if speed is not None else self.speed
            if self.phase.startswith("compiling"):
                self.phase = "training"
            self._show()

    def set_return(self, mean_return: float) -> None:
        with self._lock:
            self.ret = mean_return
            self._show()

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()
        elif self.enabled:
            self._line(force=True)

    # ------------------------------------------------------------------ text
    def eta(self) -> float:
        return (self.total - self.step) / self.speed if self.speed else math.inf

    def _description(self) -> str:
        return {"compiling the training step": "compiling"}.get(self.phase, self.phase)[:10].ljust(10)

    def _status(self) -> str:
        speed = f"{self.speed * self.num_runs:,.0f} run-steps/s" if self.speed else "-- run-steps/s"
        ret = "" if self.ret is None or not math.isfinite(self.ret) else f" ret {self.ret:.0f}"
        return f"{self.step}/{self.total} {speed} ETA {hms(self.eta())}{ret}"

    def plain_line(self) -> str:
        pct = 100.0 * self.step / self.total if self.total else 100.0
        return f"[{self.phase}] step {self.step}/{self.total} ({pct:.0f}%) {self._status().split(' ', 1)[1]}"

    def _show(self, force: bool = False) -> None:
        if not self.enabled:
            return
        if self._live is not None:
            self._live.update(self._task, completed=self.step, description=self._description(),
                              status=self._status())
        else:
            self._line(force)

    def _line(self, force: bool = False) -> None:
        now = self.clock()
        if force or now - self._last_line >= self.interval:
            self._last_line = now
            print(self.plain_line(), file=self.stream, flush=True)


def method_table(rows: list[dict], runs: list[dict], wall_s: float, run_steps_per_s: float | None) -> Table:
    """The end-of-run table: per method, the mean episode return and in-training ROA % (WM
    samples, the paper's estimator) over its seeds, with the run's wall time and speed."""
    speed = f", {run_steps_per_s:,.0f} run-steps/s after compile" if run_steps_per_s else ""
    table = Table(box=box.SIMPLE_HEAD, title=f"trained in {hms(wall_s)}{speed}", title_justify="left")
    for name, justify in (("method", "left"), ("seeds", "right"), ("return", "right"), ("ROA % (WM)", "right"),
                          ("failed", "right")):
        table.add_column(name, justify=justify)
    for method in dict.fromkeys(info["method"] for info in runs):
        mine = [row for info, row in zip(runs, rows, strict=True) if info["method"] == method]
        ret = _mean([row.get("episode_return") for row in mine])
        roa = _mean([row.get("roa_wm_sample") for row in mine])
        failed = sum(bool(row.get("failed")) for row in mine)
        table.add_row(method, str(len(mine)), "-" if ret is None else f"{ret:.1f}",
                      "-" if roa is None else f"{roa:.1f}", str(failed))
    return table


def _mean(values) -> float | None:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return sum(finite) / len(finite) if finite else None


def print_table(table: Table, stream=None) -> None:
    Console(file=stream or sys.stdout, width=80, highlight=False).print(table)
