"""Pacing at absolute deadlines and the real-time hygiene switches."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time

import numpy as np

from nsbc_rt.config import RealtimeConfig
from nsbc_rt.rt.loop import Pacer, apply_rt_hygiene

PERIOD_NS = 1_000_000


def test_deadlines_are_absolute_and_never_drift():
    pacer = Pacer(2 * PERIOD_NS, spin_ns=0)
    pacer.start()
    first = pacer.deadline_ns
    shift = 0
    for _ in range(100):
        due = pacer.deadline_ns
        latency = pacer.wait()
        assert latency >= 0  # never woken before the deadline
        if latency > PERIOD_NS:  # a missed deadline (this machine is shared): re-anchored
            shift += pacer.deadline_ns - due
        else:
            assert pacer.deadline_ns == due  # a timely wake-up leaves the grid alone
        pacer.finish_cycle()
    # the k-th deadline is t0 + k T exactly, but for the re-anchorings of missed deadlines
    assert pacer.deadline_ns == first + 100 * 2 * PERIOD_NS + shift
    assert time.monotonic_ns() >= first + 99 * 2 * PERIOD_NS
    assert pacer.cycles == 100


def test_late_cycles_are_counted_and_missed_samples_skipped_not_caught_up():
    pacer = Pacer(PERIOD_NS)
    pacer.start()
    for _ in range(5):
        pacer.wait()
        time.sleep(0.0025)  # work longer than two periods
        assert pacer.finish_cycle() is True
    assert pacer.overruns == 5 and pacer.consecutive_overruns == 5
    # a wake-up more than half a period late re-anchors the deadlines: the cycle after it
    # starts a period later, never back to back (no catch-up)
    starts = []
    for _ in range(20):
        pacer.wait()
        starts.append(time.monotonic_ns())
        pacer.finish_cycle()
    assert pacer.missed >= 4 and pacer.consecutive_overruns == 0
    gaps = np.diff(starts)
    assert gaps.min() >= PERIOD_NS // 2, gaps.min()   # never two cycles within half a period
    assert np.median(gaps) >= 0.9 * PERIOD_NS


def test_a_late_wake_up_re_anchors_and_strict_mode_re_anchors_any_lateness():
    pacer = Pacer(PERIOD_NS, spin_ns=0)
    pacer.start()
    time.sleep(0.01)                                   # ten periods late
    before = time.monotonic_ns()
    latency = pacer.wait()
    assert latency > 9 * PERIOD_NS and pacer.missed == 1
    assert pacer.deadline_ns >= before                 # the deadline is the wake-up
    pacer.finish_cycle()
    assert pacer.deadline_ns - before >= PERIOD_NS     # the next one, a period after it
    pacer.strict = True
    pacer.deadline_ns = time.monotonic_ns() - PERIOD_NS // 4   # a quarter period late
    now = time.monotonic_ns()
    pacer.wait()
    assert pacer.deadline_ns >= now and pacer.missed == 1


def test_rt_hygiene_applies_or_warns_in_a_child_process():
    """Each switch either takes effect or returns a warning that says so."""
    code = textwrap.dedent("""
        import gc, json, os
        from nsbc_rt.config import RealtimeConfig
        from nsbc_rt.rt.loop import apply_rt_hygiene, release_rt_hygiene
        settings = RealtimeConfig(sched_fifo_priority=10, lock_memory=True, cpu=0)
        warnings = apply_rt_hygiene(settings)
        state = dict(warnings=warnings, fifo=os.sched_getscheduler(0) == os.SCHED_FIFO,
                     affinity=sorted(os.sched_getaffinity(0)), gc=gc.isenabled())
        release_rt_hygiene(settings)
        state["gc_after"] = gc.isenabled()
        print(json.dumps(state))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    state = json.loads(out.stdout)
    fifo_refused = any("SCHED_FIFO" in w for w in state["warnings"])
    assert state["fifo"] != fifo_refused
    if not any("affinity" in w for w in state["warnings"]):
        assert state["affinity"] == [0]
    assert state["gc"] is False and state["gc_after"] is True


def test_switches_off_change_nothing():
    assert apply_rt_hygiene(RealtimeConfig(sched_fifo_priority=0, lock_memory=False, cpu=None,
                                       timer_slack_ns=0, freeze_gc=False)) == []
