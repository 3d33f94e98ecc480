"""The progress display: its rate leaves compilation out, it moves within a log interval,
fits 80 columns, writes plain lines (no carriage return) into a log file at most every
`interval` seconds, and live lines on a terminal; and the end-of-run table."""

import io
import re

from sacla_jax.progress import Progress, method_table, print_table


class FakeClock:
    def __init__(self, start=0.0):
        self.now = start

    def __call__(self):
        return self.now


def test_rate_and_time_left_leave_the_compilation_out():
    clock = FakeClock()
    bar = Progress(total=10_000, start=0, num_runs=2, stream=io.StringIO(), tty=False, clock=clock)
    clock.now = 50.0  # the first call: mostly compiling
    bar.done(10)
    assert bar.speed is None and bar.phase == "training"
    clock.now = 60.0
    bar.done(1_010)  # 1,000 steps in 10 s since the first call
    assert bar.speed == 100.0 and bar.eta() == (10_000 - 1_010) / 100.0


def test_a_resumed_run_counts_from_its_start_step():
    clock = FakeClock()
    bar = Progress(total=10_000, start=4_000, num_runs=1, stream=io.StringIO(), tty=False, clock=clock)
    clock.now = 30.0
    bar.done(4_010)
    clock.now = 40.0
    bar.done(5_010)
    assert bar.speed == 100.0


def test_log_file_mode_writes_a_plain_line_at_most_every_interval():
    """The trainer reports every sub-chunk (here 10 steps each 0.5 s): in a log file a line
    comes every 2 s, so at least every 2 s of a long interval, and no carriage returns."""
    clock, out = FakeClock(), io.StringIO()
    bar = Progress(total=3_000, start=0, num_runs=1, stream=out, tty=False, interval=2.0, clock=clock)
    times = []
    for i in range(1, 301):
        clock.now = 10.0 + 0.5 * i
        before = out.getvalue().count("\n")
        bar.done(10 * i)
        if out.getvalue().count("\n") > before:
            times.append(clock.now)
        if i == 150:
            bar.set_return(123.4)
    bar.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert lines[0].startswith("[compiling the training step] step 0/3000")
    assert all(len(line) <= 80 for line in lines), max(lines, key=len)
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    assert len(times) > 60 and max(gaps) <= 2.0 and min(gaps) >= 2.0
    assert "ret 123" in lines[-1] and "step 3000/3000 (100%)" in lines[-1]
    assert re.search(r"\[training\] step \d+/3000 \(\d+%\) 20 run-steps/s ETA", text)


def test_phase_changes_are_written_at_once():
    clock, out = FakeClock(), io.StringIO()
    bar = Progress(total=100, start=0, num_runs=1, stream=out, tty=False, interval=60.0, clock=clock)
    bar.set_phase("evaluating")
    assert out.getvalue().splitlines()[-1].startswith("[evaluating] step 0/100")


def test_terminal_mode_draws_a_live_line_of_80_columns():
    clock, out = FakeClock(), io.StringIO()
    bar = Progress(total=200_000, start=0, num_runs=20, stream=out, tty=True, clock=clock)
    assert bar._live is not None and bar._live.console.width <= 80
    clock.now = 30.0
    bar.done(10)
    clock.now = 40.0
    bar.done(1_010)
    bar.set_return(987.6)
    bar._live.refresh()
    bar.close()
    drawn = out.getvalue()
    assert "1010/200000 2,000 run-steps/s ETA 0:33:09 ret 988" in drawn  # 100 steps/s of each run
    visible = [re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", line) for line in re.split(r"[\r\n]", drawn)]
    assert all(len(line) <= 80 for line in visible), max(visible, key=len)


def test_a_disabled_display_writes_nothing():
    out = io.StringIO()
    bar = Progress(total=100, start=0, num_runs=1, enabled=False, stream=out, tty=False)
    bar.done(50)
    bar.close()
    assert out.getvalue() == ""


def test_the_end_table_gives_each_methods_means_over_its_seeds():
    runs = [{"method": "sac", "seed": 0}, {"method": "sac", "seed": 1}, {"method": "sacla:0.5", "seed": 0}]
    rows = [{"episode_return": 100.0, "roa_wm_sample": 40.0}, {"episode_return": 300.0, "roa_wm_sample": 60.0},
            {"episode_return": 10.0, "failed": True}]
    out = io.StringIO()
    print_table(method_table(rows, runs, wall_s=125.0, run_steps_per_s=1234.0), stream=out)
    text = out.getvalue()
    assert "trained in 0:02:05, 1,234 run-steps/s after compile" in text
    sac = next(line for line in text.splitlines() if line.strip().startswith("sac "))
    assert sac.split()[1:] == ["2", "200.0", "50.0", "0"]
    sacla = next(line for line in text.splitlines() if "sacla:0.5" in line)
    assert sacla.split()[1:] == ["1", "10.0", "-", "1"]
