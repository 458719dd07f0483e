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


def test_paired_ratios_divide_each_rollout_rate_by_the_reference_rate_of_its_round(monkeypatch):
    # the NumPy loop takes 0.5 s for 10 steps (20 steps/s); a rollout call takes
    # 0.01 s for batch x 10 member-steps; rounds alternate between the two
    reference = lambda: None
    rollout = lambda *args: (None, 0.0)
    monkeypatch.setattr(bench, "_reference_loop", lambda config, backend, steps: reference)
    monkeypatch.setattr(bench.runner, "batched_rollout", lambda st, levels, devices: (rollout, None))
    seen = []

    def fake_timed(fn, repeats, warmup=1):
        seen.append("reference" if fn is reference else "rollout")
        return 0.0, (0.5 if fn is reference else 0.01)

    monkeypatch.setattr(bench, "_timed", fake_timed)
    out = bench.paired_ratios("configs/paper_no_dfc.toml", [1, 4], steps=10, devices=1, rounds=2)
    assert seen == ["reference", "rollout", "rollout"] * 2
    assert out["ratios"]["1"] == dict(median=50.0, min=50.0, max=50.0)  # 1000 / 20
    assert out["ratios"]["4"] == dict(median=200.0, min=200.0, max=200.0)  # 4000 / 20
    assert (out["rounds"], out["steps"], out["backend"]) == (2, 10, "pinocchio")


def test_every_step_count_of_the_bench_gives_a_valid_rollout():
    """The quick gradient's 50 steps, the rows' 100 and 500, an odd count: the
    recording interval divides each (a rollout refuses one that does not)."""
    for steps in (50, 100, 500, 7):
        _, st = bench._paper_batch("configs/paper.toml", "semi_implicit_euler", steps)
        assert round(st.duration / st.dt) == steps
        assert steps % st.record_every == 0 and st.record_every >= 1
