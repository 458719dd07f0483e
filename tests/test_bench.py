"""The bench's timing harness (the benchmark itself runs in `jdvs bench`, not here)."""

from jdvs import bench


class _FakeClock:
    """perf_counter stand-in: each call of the timed function advances it by its duration."""

    def __init__(self):
        self.now = 0.0

    def perf_counter(self):
        return self.now


def test_timed_reports_the_first_call_and_the_best_after_the_warmup(monkeypatch):
    clock = _FakeClock()
    monkeypatch.setattr(bench.time, "perf_counter", clock.perf_counter)
    # compiling call, warm-up call (the fastest: it must not count), timed calls
    durations = [5.0, 0.1, 3.0, 2.0, 4.0]
    calls = []

    def fn():
        clock.now += durations[len(calls)]
        calls.append(1)
        return 0

    first, best = bench._timed(fn, repeats=3, warmup=1)
    assert len(calls) == 5
    assert first == 5.0
    assert best == 2.0
