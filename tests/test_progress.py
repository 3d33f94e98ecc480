"""The progress line's rate leaves the first chunk's compilation out."""

from sacla_jax.progress import Progress


class FakeClock:
    def __init__(self, times):
        self.times = iter(times)

    def __call__(self):
        return next(self.times)


def test_rate_after_first_chunk_excludes_compile():
    # Built at t=0; the first chunk of 1,000 steps ends at t=50 (mostly compiling), the next
    # two at t=60 and t=70: 100 steps/s since the first chunk, not 3,000 / 70.
    bar = Progress(total=10_000, start=0, clock=FakeClock([0.0, 50.0, 60.0, 70.0]))
    assert bar.rate(1_000) == 20.0
    assert bar.rate(2_000) == 100.0
    assert bar.rate(3_000) == 100.0


def test_resumed_run_counts_from_its_start_step():
    bar = Progress(total=10_000, start=4_000, clock=FakeClock([0.0, 10.0, 20.0]))
    assert bar.rate(5_000) == 100.0
    assert bar.rate(5_500) == 50.0
