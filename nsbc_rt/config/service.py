"""``[realtime]`` and ``[daemon]``: the hard loop's real-time switches and the service settings.

Not real-time: validated once into frozen dataclasses.
"""

from __future__ import annotations

from dataclasses import dataclass

from nsbc_rt.config.section import Section

#: the highest CPU number ``[realtime] cpu`` may name [-]
MAX_CPU = 4095
#: the largest timer slack, spin and pre-warm time of the hard loop [ns] (1 ms)
MAX_REALTIME_NS = 1_000_000
#: the longest rig name [characters] (it names key expressions and shared-memory files)
MAX_RIG_CHARS = 64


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


@dataclass(frozen=True)
class DaemonConfig:
    """The daemon's service settings (``[daemon]``).

    Attributes
    ----------
    rig
        Rig name in key expressions ``nsbc/<rig>/...`` and shared-memory names.
    zenoh
        Zenoh config: a JSON5 file path, or empty for the loopback default
        ``tcp/127.0.0.1:<port>`` with multicast scouting off.
    port
        TCP port of the loopback default [-].
    allow_remote
        Allow a Zenoh config that listens beyond 127.0.0.1 (an explicit choice).
    run_dir
        Where plans, manifests and MCAP logs of runs go.
    ring_seconds
        Samples the shared ring holds [s] (several seconds: a restarted logger
        continues from where the last one stopped).
    shm_dir
        Directory of the shared-memory files.
    max_load_bytes
        Largest ``load`` payload the daemon reads [bytes] (1 MiB to 1 GiB; the
        default, 64 MiB, holds an uncompressed 15-minute reference at 3.1 kHz).
    max_reference_s
        Longest reference a ``load`` may carry [s] (1 to 3600): the samples of
        each array, and so the inflated size of each archive member, are at
        most this x the loop rate.
    keep_runs
        Most runs whose files (plan, manifest, MCAP parts) ``run_dir`` keeps; the logger
        prunes the oldest beyond it after each run, never the newest or current one [-].
    keep_bytes
        Most bytes of run files ``run_dir`` keeps, pruned the same way [bytes].
    """

    rig: str = "rig1"
    zenoh: str = ""
    port: int = 7447
    allow_remote: bool = False
    run_dir: str = "runs"
    ring_seconds: float = 10.0
    shm_dir: str = "/dev/shm"
    max_load_bytes: int = 64 * 1024 * 1024
    max_reference_s: float = 900.0
    keep_runs: int = 50
    keep_bytes: int = 2 * 1024 ** 3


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


def parse_daemon(dm: Section) -> DaemonConfig:
    """Validate ``[daemon]`` (defaults: :class:`DaemonConfig`'s)."""
    d = DaemonConfig()
    rig = dm.string("rig", d.rig, max_length=MAX_RIG_CHARS)
    if not rig or not all(c.isalnum() or c in "-_" for c in rig):
        raise dm.error("rig", f"must be letters, digits, '-' or '_', not {rig!r}")
    daemon = DaemonConfig(
        rig=rig,
        zenoh=dm.string("zenoh", d.zenoh),
        port=dm.integer("port", d.port, minimum=1),
        allow_remote=dm.boolean("allow_remote", d.allow_remote),
        run_dir=dm.string("run_dir", d.run_dir),
        ring_seconds=dm.number("ring_seconds", d.ring_seconds, check=lambda v: 1 <= v <= 600,
                               what="between 1 and 600 s"),
        shm_dir=dm.string("shm_dir", d.shm_dir),
        max_load_bytes=dm.integer("max_load_bytes", d.max_load_bytes, minimum=1 << 20,
                                  maximum=1 << 30),
        max_reference_s=dm.number("max_reference_s", d.max_reference_s,
                                  check=lambda v: 1 <= v <= 3600, what="between 1 and 3600 s"),
        keep_runs=dm.integer("keep_runs", d.keep_runs, minimum=1),
        keep_bytes=dm.integer("keep_bytes", d.keep_bytes, minimum=1),
    )
    if daemon.port > 65535:
        raise dm.error("port", "must be <= 65535")
    dm.finish()
    return daemon
