"""benchmarks/timing.py, the benchmarks' one timer: rounds in alternating order after warm-up,
minimum wall time, statistics in ms, and the machine line; benchmarks/common.py's sample folder."""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import pytest

from benchmarks import common, timing


def test_rounds_alternate_the_order_after_the_warm_up():
    calls = []
    candidates = {name: (lambda name=name: calls.append(name)) for name in "abc"}
    timings = timing.interleaved(candidates, warmup=1, repeats=3)
    assert calls == list("abc") + list("abc") + list("cba") + list("abc")  # warm-up, then rounds 0, 1, 2
    assert list(timings) == list("abc") and all(t.runs == 3 for t in timings.values())


def test_a_missing_candidate_is_not_called_and_has_nan_statistics():
    calls = []
    first, missing, last = timing.interleaved([lambda: calls.append(1), None, lambda: calls.append(3)],
                                              warmup=0, repeats=2)
    assert calls == [1, 3, 3, 1]
    assert missing.runs == 0 and math.isnan(missing.median_ms) and math.isnan(missing.spread_ms)
    assert first.runs == last.runs == 2


def test_minimum_wall_time_adds_rounds_up_to_the_cap():
    sleepy = timing.interleaved([lambda: time.sleep(0.002)], warmup=0, repeats=2, min_time_s=0.03)[0]
    assert sum(sleepy.times_ms) >= 28.0 and 2 <= sleepy.runs <= 16 and sleepy.min_ms >= 1.9
    capped = timing.interleaved([lambda: time.sleep(0.002)], warmup=0, repeats=2, min_time_s=10.0, max_rounds=4)[0]
    assert capped.runs == 4
    assert timing.interleaved([lambda: None], warmup=0, repeats=5, max_rounds=1)[0].runs == 5  # repeats first


def test_jax_results_are_blocked_on_inside_the_timed_call():
    blocked = []

    class Result:
        def block_until_ready(self):
            blocked.append(True)
            return self

    timing.interleaved([Result], warmup=1, repeats=2)
    assert len(blocked) == 3
    f = jax.jit(lambda x: x * 2)
    (t,) = timing.interleaved([lambda: f(jnp.ones(8))], warmup=1, repeats=3)
    assert t.runs == 3 and t.median_ms >= 0.0


def test_statistics_in_ms():
    t = timing.Timing((4.0, 1.0, 2.0, 3.0, 100.0))
    assert (t.median_ms, t.min_ms, t.max_ms, t.runs) == (3.0, 1.0, 100.0, 5)
    assert t.spread_ms == pytest.approx(2.0)  # interquartile range: 4 - 2
    assert t.stat("min") == 1.0 and t.stat("median") == 3.0
    assert timing.Timing((5.0,)).spread_ms == 0.0
    with pytest.raises(ValueError):
        t.stat("mean")


def test_once_times_one_call_and_returns_its_result():
    result, seconds = timing.once(lambda: (time.sleep(0.01), 7)[1])
    assert result == 7 and 0.01 <= seconds < 5.0


def test_machine_names_the_cpu_its_simd_the_cores_and_the_versions():
    import jaxlib

    line = timing.machine()
    assert f"jax {jax.__version__}" in line and f"jaxlib {jaxlib.__version__}" in line
    assert "cores" in line and f"on {jax.default_backend()}" in line
    model, flags = timing._cpuinfo()
    if flags:
        assert ("AVX2 yes" in line) == ("avx2" in flags) and ("AVX-512 yes" in line) == ("avx512f" in flags)
    if model:
        assert line.startswith(model)


def test_kitti_samples_dir_reads_the_environment_then_the_shared_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("HRJAX_KITTI_SAMPLES", str(tmp_path))
    assert common.kitti_samples_dir() == tmp_path
    monkeypatch.delenv("HRJAX_KITTI_SAMPLES")
    assert common.kitti_samples_dir() == common.REPO_ROOT.parent / "shared" / "data" / "kitti_samples"


def test_frameworks_alternate_one_worker_at_a_time_the_order_reversed_on_odd_rounds():
    from benchmarks import bench_frameworks

    calls = []

    class FakeWorker:
        def __init__(self, name, ms):
            self.name, self.ms = name, ms

        def run(self, steps):
            calls.append(self.name)
            return [self.ms] * steps

    workers = {"jax": FakeWorker("jax", 30.0), "torch": FakeWorker("torch", 40.0)}
    times = bench_frameworks.alternate(workers, rounds=3, steps=2, settle_s=0.0)
    assert calls == ["jax", "torch", "torch", "jax", "jax", "torch"]
    assert times == {"jax": [[30.0, 30.0]] * 3, "torch": [[40.0, 40.0]] * 3}
    times["jax"][1] = [60.0, 60.0]  # a slow round: the paired per-round ratio shows it alone
    row, note = bench_frameworks.summarise("M1@128x416", "4x128x416", times, {"jax": 1.0, "torch": 2.0})
    assert row.hrjax_ms == 30.0 and row.reference_ms == 40.0 and row.ratio == 0.75
    assert row.extra["round_ratios"] == [0.75, 1.5, 0.75]
    assert "ratio 0.75" in note and "range 0.75-1.50" in note
