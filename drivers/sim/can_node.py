"""``nsbc-rt plant``: the simulated table as a node on a CAN bus (hardware in the loop).

The process runs the nonlinear plant simulator (:class:`nsbc_rt.drivers.sim.plant.Plant`,
the same delay and noise as ``simulate`` and the ``sim`` backend) behind the
table's CAN gateway (:class:`nsbc_rt.drivers.can.gateway.Gateway`), paced by its own clock
at the config's sample rate: every period it takes the newest drive frame, advances
the plant and sends the sensor frames.  Its watchdog ramps the output to zero when
the controller goes quiet while armed, and the output is held at zero while the
controller's heartbeat says idle (disarmed).  The bus is the config's
``[driver.can]`` (the daemon's other end), or ``--interface``/``--channel``.
Transport faults for tests are command-line options.  On SIGTERM or SIGINT it
prints its counters as one JSON line.  Not imported by the core: the CLI's
``plant`` subcommand runs it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import time

# only argparse at import time: `nsbc-rt` builds this parser for every command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``nsbc-rt plant``."""
    parser.add_argument("--config", default="configs/hil-can.toml", help="TOML config file")
    bus = parser.add_argument_group("bus (default: the config's [driver.can])")
    bus.add_argument("--interface", help="python-can interface, e.g. nsbc_ipc, socketcan")
    bus.add_argument("--channel", help="python-can channel, e.g. /tmp/nsbc-can0, vcan0")
    bus.add_argument("--bitrate", type=int, help="bit rate [bit/s]")
    faults = parser.add_argument_group("fault injection (on the frames the gateway sends)")
    faults.add_argument("--drop-fraction", type=float, default=0.0, metavar="P",
                        help="drop each sensor frame with probability P")
    faults.add_argument("--corrupt-fraction", type=float, default=0.0, metavar="P",
                        help="send each sensor frame with a wrong CRC with probability P")
    faults.add_argument("--latency-ms", type=float, default=0.0, help="delay sensor frames")
    faults.add_argument("--jitter-ms", type=float, default=0.0,
                        help="plus a uniform random delay up to this")
    faults.add_argument("--silent-at", type=float, default=math.inf, metavar="S",
                        help="go silent (no frames at all) at S seconds")
    faults.add_argument("--silent-for", type=float, default=math.inf, metavar="S",
                        help="for S seconds (default: for ever)")
    faults.add_argument("--stale-at", type=float, default=math.inf, metavar="S",
                        help="send stale sample counters from S seconds")
    faults.add_argument("--stale-samples", type=int, default=0, metavar="N",
                        help="for N samples")
    faults.add_argument("--accel2-offset", type=float, default=0.0, metavar="MPS2",
                        help="offset accelerometer 2 (a disagreeing sensor)")
    faults.add_argument("--fault-time-base", choices=("run", "node"), default="run",
                        help="fault times count from the first non-zero drive (run) or "
                             "from the node's start")
    faults.add_argument("--seed", type=int, default=0, help="seed of the random faults")
    parser.add_argument("--duration", type=float, metavar="S", help="leave after S seconds")
    parser.add_argument("--no-realtime", action="store_true",
                        help="do not apply the config's [realtime] switches")
    parser.add_argument("--quiet", action="store_true", help="print only the final counters")


def _can_settings(config, args: argparse.Namespace):
    """The config's ``[driver.can]`` (defaults if absent) with the bus options applied."""
    from nsbc_rt.drivers.can.settings import CanSettings

    can = config.driver.settings_of("can") or CanSettings()
    changes = {k: v for k, v in (("interface", args.interface), ("channel", args.channel),
                                 ("bitrate", args.bitrate)) if v is not None}
    return dataclasses.replace(can, **changes)


def run_plant_node(args: argparse.Namespace) -> int:
    """Run the node until SIGTERM/SIGINT or ``--duration``; print the counters."""
    from nsbc_rt.config import load_config
    from nsbc_rt.drivers.can.backend import open_bus
    from nsbc_rt.drivers.can.gateway import G_TRIPS, Gateway, GatewayFaults
    from nsbc_rt.drivers.can.protocol import load_protocol
    from nsbc_rt.drivers.sim.plant import Plant
    from nsbc_rt.rt.loop import Pacer, apply_rt_hygiene, release_rt_hygiene

    config = load_config(args.config)
    can = _can_settings(config, args)
    faults = GatewayFaults(
        drop_fraction=args.drop_fraction, corrupt_fraction=args.corrupt_fraction,
        latency_s=args.latency_ms * 1e-3, jitter_s=args.jitter_ms * 1e-3,
        silent_at_s=args.silent_at, silent_for_s=args.silent_for, stale_at_s=args.stale_at,
        stale_samples=args.stale_samples, accel2_offset_mps2=args.accel2_offset,
        time_base=args.fault_time_base, seed=args.seed)
    protocol = load_protocol(can.dbc or None)
    plant = Plant(config.system, config.plant, config.sample_rate_hz)
    bus = open_bus(can)
    stop = False

    def on_signal(signum, frame):
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    settings = config.realtime
    if settings.sched_fifo_priority > 1:  # one below the hard loop: the controller wins a tie
        settings = dataclasses.replace(settings,
                                       sched_fifo_priority=settings.sched_fifo_priority - 1)
    try:
        gateway = Gateway(plant, protocol, can, bus, faults,
                          config.plant.accel_noise_rms_mps2)
        warnings = [] if args.no_realtime else apply_rt_hygiene(settings)
        for warning in warnings:
            print(f"nsbc-rt plant: warning: {warning}", file=sys.stderr)
        if not args.quiet:
            print(f"nsbc-rt plant: the simulated table on {can.interface} {can.channel} at "
                  f"{config.sample_rate_hz:g} Hz", flush=True)
        pacer = Pacer(round(1e9 / config.sample_rate_hz), config.realtime.spin_ns)
        pacer.start()
        end = None if args.duration is None else time.monotonic() + args.duration
        trips = 0
        while not stop and (end is None or time.monotonic() < end):
            due = gateway.next_due_ns()
            while due is not None and due < pacer.deadline_ns:  # delayed frames first
                delay = due - time.monotonic_ns()
                if delay > 0:
                    time.sleep(delay * 1e-9)
                gateway.flush(time.monotonic_ns())
                due = gateway.next_due_ns()
            pacer.wait()
            gateway.tick()
            gateway.flush(time.monotonic_ns())
            pacer.finish_cycle()
            if gateway.counters[G_TRIPS] != trips:  # rare: report outside the steady state
                trips = int(gateway.counters[G_TRIPS])
                print(f"nsbc-rt plant: watchdog latched at sample {gateway.sample}: no valid "
                      f"drive frame or heartbeat for {can.gateway_watchdog_s:g} s while armed; "
                      "ramping the output to zero", file=sys.stderr, flush=True)
        stats = gateway.statistics()
        stats.update(overruns=pacer.overruns, missed_deadlines=pacer.missed)
        print(json.dumps(stats), flush=True)
    finally:
        if not args.no_realtime:
            release_rt_hygiene(settings)
        bus.shutdown()
    return 0
