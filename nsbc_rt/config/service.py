"""``[realtime]``: the hard loop's real-time switches.

Not real-time: validated once into a frozen dataclass.  The service's own settings,
``[daemon]``, are :mod:`nsbc_rt.config.daemon`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

from nsbc_rt.config.section import Section

#: the highest CPU number ``[realtime] cpu`` may name [-]
MAX_CPU = 4095
#: the largest timer slack, spin and pre-warm time of the hard loop [ns] (1 ms)
MAX_REALTIME_NS = 1_000_000


@dataclass(frozen=True)
class RealtimeConfig:
    """Real-time switches of the hard loop (``[realtime]``); each can be turned off, and
    :func:`nsbc_rt.rt.loop.apply_rt_hygiene` turns a refusal into a warning.

    ``sched_fifo_priority``: SCHED_FIFO priority 1-99, 0 keeps SCHED_OTHER;
    ``lock_memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)``; ``cpu``: the CPU to
    pin the loop to, None leaves the affinity alone; ``timer_slack_ns`` [ns];
    ``freeze_gc``: ``gc.collect(); gc.freeze(); gc.disable()`` while running;
    ``spin_ns`` [ns]: how long before each deadline the loop stops sleeping and
    spins.

    ``prewarm_ns`` [ns]: the loop wakes this long before each deadline (at most
    half a period) and runs the cycle's kernels on scratch copies of their
    state, so that the real cycle after the deadline finds its code and data in
    the caches; 0 turns it off (see docs/BENCHMARKS.md (c)).

    ``compiled_cycle``: with a driver that offers its I/O as a compiled kernel
    (the simulated plant), run the RUNNING samples, and the waits before them,
    inside one compiled function (:mod:`nsbc_rt.rt.compiled_cycle`); the
    pre-warm is then not needed and not done.  False: every sample goes
    through the Python cycle.
    """

    sched_fifo_priority: int = 80
    lock_memory: bool = True
    cpu: int | None = None
    timer_slack_ns: int = 1
    freeze_gc: bool = True
    spin_ns: int = 20_000
    prewarm_ns: int = 80_000
    compiled_cycle: bool = True


def parse_realtime(rt: Section) -> RealtimeConfig:
    """Validate ``[realtime]`` (defaults: :class:`RealtimeConfig`'s)."""
    d = RealtimeConfig()
    cpu = rt.raw("cpu", -1 if d.cpu is None else d.cpu)
    if isinstance(cpu, bool) or not isinstance(cpu, int) or not -1 <= cpu <= MAX_CPU:
        raise rt.error("cpu", f"must be a CPU number (0-{MAX_CPU}), or -1 for no pinning, "
                              f"not {cpu!r}")
    realtime = RealtimeConfig(
        sched_fifo_priority=rt.integer("sched_fifo_priority", d.sched_fifo_priority,
                                       minimum=0),
        lock_memory=rt.boolean("lock_memory", d.lock_memory),
        cpu=None if cpu == -1 else cpu,
        timer_slack_ns=rt.integer("timer_slack_ns", d.timer_slack_ns, minimum=0,
                                  maximum=MAX_REALTIME_NS),
        freeze_gc=rt.boolean("freeze_gc", d.freeze_gc),
        spin_ns=rt.integer("spin_ns", d.spin_ns, minimum=0, maximum=MAX_REALTIME_NS),
        prewarm_ns=rt.integer("prewarm_ns", d.prewarm_ns, minimum=0, maximum=MAX_REALTIME_NS),
        compiled_cycle=rt.boolean("compiled_cycle", d.compiled_cycle),
    )
    if realtime.sched_fifo_priority > 99:
        raise rt.error("sched_fifo_priority", "must be 0 (off) or 1-99")
    rt.finish()
    return realtime
