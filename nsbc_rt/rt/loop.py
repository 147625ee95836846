"""Pacing and real-time hygiene for the hard loop.

* :class:`Pacer` wakes the loop at absolute deadlines ``t0 + k T`` on the
  monotonic clock: ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` up to a
  short spin margin before the deadline, then a bounded spin.  Absolute
  deadlines never drift (a relative ``sleep(T)`` drifts ~30 us per call on this
  machine), and the spin stays short because a SCHED_FIFO
  thread that spins a whole period is throttled for ~50 ms.
* :func:`apply_rt_hygiene` asks the OS for what a hard loop wants: SCHED_FIFO,
  ``mlockall``, CPU affinity, 1 ns timer slack, the garbage collector frozen
  and disabled.  Each is a switch; a refusal is a warning, never a crash.

There is no catch-up.  A late cycle runs at once and counts; a *missed
deadline* is a wake-up more than half a period late, and it re-anchors the
deadlines: the next one is a period after this wake-up, so missed samples are
skipped, never run back to back, and no two cycles start less than half a
period apart.  In :attr:`Pacer.strict` mode (the executor's ramp-down) every
late wake-up re-anchors, so consecutive cycles are at least a period apart and
a drive profile computed per sample holds against wall time.  An *overrun* is
a cycle whose work ends after the next deadline.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time
from typing import TYPE_CHECKING

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


if TYPE_CHECKING:
    from nsbc_rt.config import RealtimeConfig

_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
_clock_nanosleep = getattr(_libc, "clock_nanosleep", None)
if _clock_nanosleep is not None:
    _clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec),
                                 ctypes.c_void_p]
    _clock_nanosleep.restype = ctypes.c_int


def apply_rt_hygiene(settings: RealtimeConfig) -> list[str]:
    """Apply ``[realtime]`` to the calling process; return one warning per refusal.

    Not real-time: called once before the loop starts.
    """
    warnings: list[str] = []
    if settings.timer_slack_ns > 0:
        prctl = getattr(_libc, "prctl", None)
        if prctl is None or prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(settings.timer_slack_ns),
                                  0, 0, 0) != 0:
            warnings.append(f"timer slack {settings.timer_slack_ns} ns refused "
                            f"({os.strerror(ctypes.get_errno())})")
    if settings.cpu is not None:
        try:
            os.sched_setaffinity(0, {settings.cpu})
        except (OSError, ValueError) as exc:
            warnings.append(f"CPU affinity {settings.cpu} refused ({exc})")
    if settings.lock_memory:
        if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            warnings.append(f"mlockall refused ({os.strerror(ctypes.get_errno())}); "
                            "page faults may stall the loop (grant CAP_IPC_LOCK or "
                            "LimitMEMLOCK=infinity)")
    if settings.sched_fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO,
                                  os.sched_param(settings.sched_fifo_priority))
        except (OSError, AttributeError) as exc:
            warnings.append(f"SCHED_FIFO priority {settings.sched_fifo_priority} refused "
                            f"({exc}); running SCHED_OTHER (grant CAP_SYS_NICE or "
                            "LimitRTPRIO)")
    if settings.freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
    return warnings


def release_rt_hygiene(settings: RealtimeConfig) -> None:
    """Undo the parts of :func:`apply_rt_hygiene` that matter outside the loop."""
    if settings.freeze_gc:
        gc.unfreeze()
        gc.enable()
    if settings.sched_fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (OSError, AttributeError):
            pass


class Pacer:
    """Absolute-deadline pacing at a fixed period.

    Parameters
    ----------
    period_ns
        Sample period T [ns].
    spin_ns
        Sleep until this long before each deadline, then spin [ns].
    """

    def __init__(self, period_ns: int, spin_ns: int = 20_000):
        if period_ns <= 0:
            raise ValueError("period must be > 0 ns")
        self.period_ns = int(period_ns)
        self.spin_ns = max(0, min(int(spin_ns), self.period_ns // 2))
        self._ts = _Timespec()
        self._ts_ref = ctypes.byref(self._ts)
        self.deadline_ns = 0
        self.cycles = 0
        self.missed = 0
        self.overruns = 0
        self.consecutive_overruns = 0
        #: re-anchor on every late wake-up, not only on a missed deadline
        self.strict = False
        #: when the last :meth:`wait` returned [ns] (CLOCK_MONOTONIC)
        self.wake_ns = 0

    def start(self, first_deadline_ns: int | None = None) -> None:
        """Set the first deadline (default: one period from now) and clear counters."""
        now = time.monotonic_ns()
        self.deadline_ns = first_deadline_ns if first_deadline_ns is not None else (
            now + self.period_ns)
        self.cycles = self.missed = self.overruns = self.consecutive_overruns = 0

    def _sleep_until(self, target_ns: int) -> None:
        if _clock_nanosleep is None:  # pragma: no cover - every Linux libc has it
            delay = target_ns - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay / 1e9)
            return
        self._ts.tv_sec, self._ts.tv_nsec = divmod(target_ns, 1_000_000_000)
        while _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ts_ref, None) == 4:
            pass  # EINTR: a signal woke us early; sleep on to the same deadline

    def sleep_before(self, lead_ns: int) -> None:
        """Sleep until ``lead_ns`` before the current deadline (at once if that has passed).

        Real-time: at most one ``clock_nanosleep``; used to wake early and
        pre-warm the caches before :meth:`wait`.
        """
        target = self.deadline_ns - lead_ns
        if time.monotonic_ns() < target:
            self._sleep_until(target)

    def wait(self) -> int:
        """Sleep to the current deadline; return the wake-up latency [ns].

        Real-time: one ``clock_nanosleep`` and a spin of at most ``spin_ns``;
        if the deadline has already passed it returns at once (the late cycle
        runs now).  More than half a period late it counts a missed deadline
        and re-anchors: the deadline becomes this wake-up, so the next one is
        a period later (no catch-up); in :attr:`strict` mode any lateness
        re-anchors.
        """
        deadline = self.deadline_ns
        if time.monotonic_ns() < deadline - self.spin_ns:
            self._sleep_until(deadline - self.spin_ns)
        now = time.monotonic_ns()
        while now < deadline:
            now = time.monotonic_ns()
        latency = now - deadline
        self.wake_ns = now
        if latency > self.period_ns // 2:
            self.missed += 1
            self.deadline_ns = now
        elif self.strict and latency > 0:
            self.deadline_ns = now
        return latency

    def finish_cycle(self) -> bool:
        """Close the cycle: advance the deadline; return ``True`` on an overrun.

        Real-time.  An overrun is a cycle whose work ended after the next
        deadline; ``consecutive_overruns`` counts them in a row.
        """
        self.cycles += 1
        self.deadline_ns += self.period_ns
        if time.monotonic_ns() > self.deadline_ns:
            self.overruns += 1
            self.consecutive_overruns += 1
            return True
        self.consecutive_overruns = 0
        return False
