"""The loop benchmark's bookkeeping (benchmarks/bench_loop.py), without running it.

The benchmark itself is run by hand (docs/BENCHMARKS.md); these check the
arithmetic its ratios rest on and its choice of CPUs.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_loop.py"
_spec = importlib.util.spec_from_file_location("bench_loop", _PATH)
bench_loop = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_loop)


def test_expand_per_deadline_counts_the_deadlines_a_late_wakeup_covered():
    # one on-time wake-up (10 us) x 3, and one 2.5 periods late: it covered the
    # deadlines 2500, 1500 and 500 us late (T = 1000 us)
    values = bench_loop.expand_per_deadline(np.array([10.0, 2500.0]), np.array([3, 1]),
                                            1000.0)
    assert sorted(values.tolist()) == [10.0, 10.0, 10.0, 500.0, 1500.0, 2500.0]


def test_cyclictest_stats_per_deadline_miss_rate():
    # 98 wake-ups on time and 2 of 1.7 ms at T = 1 ms: per wake-up 2 of 100 missed;
    # per deadline each late one also covered a deadline 0.7 ms late: 4 of 102
    stats = bench_loop.cyclictest_stats(np.array([20.0, 1700.0]), np.array([98, 2]), 1000.0)
    assert stats["per_wakeup"]["missed"] == 2
    assert stats["per_wakeup"]["wakeups"] == 100
    assert stats["per_deadline"]["deadlines"] == 102
    assert stats["per_deadline"]["missed"] == 4
    assert stats["per_deadline"]["miss_rate"] == pytest.approx(4 / 102)


def test_histogram_arrays_count_overflows_at_the_maximum():
    stdout = "# Histogram\n000001 000010\n# Histogram Overflows: 00003 00000\n"
    assert bench_loop.histogram_overflows(stdout) == [3, 0]
    thread = {"histogram": {"1": 10, "7": 2}, "max": 250000}
    lat, counts = bench_loop.histogram_arrays(thread, 3)
    assert lat.tolist() == [1.0, 7.0, 250000.0] and counts.tolist() == [10, 2, 3]
    lat, counts = bench_loop.histogram_arrays(thread, 0)
    assert lat.tolist() == [1.0, 7.0] and counts.tolist() == [10, 2]


def test_loop_stats_tells_late_wakeups_from_long_cycles():
    period = 1000.0
    latency = np.array([5.0, 800.0, 300.0, 5.0, 5.0, 700.0, 5.0])
    prev_compute = np.array([20.0, 20.0, 20.0, 20.0, 20.0, 1200.0, 20.0])
    stats = bench_loop.loop_stats(latency, prev_compute, period)
    assert stats["missed"] == 2
    assert stats["miss_runs"] == 2
    assert stats["miss_runs_after_a_long_cycle"] == 1
    assert stats["miss_runs_after_a_late_wakeup"] == 1


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_concurrent_cpus_swap_from_round_to_round_and_never_share():
    first = bench_loop.concurrent_cpus(None, 0)
    second = bench_loop.concurrent_cpus(None, 1)
    assert first[0] != first[1] and second[0] != second[1]
    assert first == (second[1], second[0])
    fixed = bench_loop.concurrent_cpus(first[1], 5)
    assert fixed[0] == first[1] and fixed[1] != fixed[0]


def test_host_probe_reports_every_cpu():
    result = bench_loop.host_interruptions(0.2)
    assert set(result) == {f"cpu{c}" for c in os.sched_getaffinity(0)}
    for stats in result.values():
        assert stats["gaps_over_5us_per_s"] >= stats["gaps_over_20us_per_s"] >= 0
        assert 0.0 <= stats["time_away_percent"] < 100.0
