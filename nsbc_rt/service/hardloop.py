"""The hard-loop process: the executor on the real-time clock, and its commands.

This process runs :class:`~nsbc_rt.rt.executor.Executor` (read -> step ->
supervise -> write -> push, once per sample) and nothing else: paced by
absolute deadlines, or by the driver's blocking ``read()`` for a
hardware-paced driver.  Commands arrive through the
:class:`~nsbc_rt.rt.control_block.ControlBlock` (one integer compare per
sample) and become the executor's transitions; every sample goes into the
:class:`~nsbc_rt.rt.ring.SampleRing`; rare events (state changes, faults) go
into the :class:`~nsbc_rt.rt.ring.EventRing`.  The telemetry and logger
processes read those rings; this process never touches Zenoh, MCAP or the file
system while RUNNING.

The loop never outlives its daemon: it holds the rig's hard-loop lock
(:class:`~nsbc_rt.service.lifeline.RigLock`) for its life, and the kernel
sends it SIGHUP when the daemon dies (``PR_SET_PDEATHSIG``); then it ramps the
table to zero with the abort bounds, leaves, and removes the rig's shared
memory (nobody else is left to).  SIGTERM ramps down with the stop bounds.

Run it as ``python -m nsbc_rt.service.hardloop --config FILE --samples PATH
--events PATH --control PATH [--lock PATH --daemon-pid PID]`` (the daemon does).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Sequence

from nsbc_rt.config import Config, load_config
from nsbc_rt.errors import NsbcError
from nsbc_rt.hardware.driver import Driver
from nsbc_rt.hardware.registry import open_driver
from nsbc_rt.rt import control_block as cb
from nsbc_rt.rt.controller import NsbcController
from nsbc_rt.rt.executor import Executor, Pacing
from nsbc_rt.rt.loop import apply_rt_hygiene, release_rt_hygiene
from nsbc_rt.rt.plan import load_plan
from nsbc_rt.rt.ring import EventRing, SampleRing
from nsbc_rt.rt.states import Command, IllegalTransitionError
from nsbc_rt.service.lifeline import RigBusyError, RigLock, die_with_parent


class HardLoop:
    """The hard loop's commands and process life around the executor.

    Parameters
    ----------
    config
        Validated config (loop rate, safety limits, real-time settings).
    driver
        A configured driver (the simulated plant by default).
    samples, events, control
        The shared rings and control block (attached; the daemon owns them).
    kernel
        ``"numba"`` (the compiled per-sample kernels, the default) or
        ``"python"`` (their plain-Python references).
    """

    def __init__(self, config: Config, driver: Driver, samples: SampleRing, events: EventRing,
                 control: cb.ControlBlock, kernel: str = "numba"):
        self.config = config
        self.control = control
        self.events = events
        realtime = config.realtime
        self.executor = Executor(
            driver, config.safety, config.sample_rate_hz, samples, control.words,
            emit=self._push_event,
            pacing=Pacing.HARDWARE if driver.hardware_paced else Pacing.REALTIME,
            spin_ns=realtime.spin_ns, prewarm_ns=realtime.prewarm_ns,
            compiled=realtime.compiled_cycle, kernel=kernel)
        self.executor.on_command = self.handle_command
        self.kernel = kernel
        self.shutdown = False
        self.sigterm = False
        self.orphaned = False  # the daemon died (SIGHUP): abort, then leave

    def _push_event(self, event: dict) -> None:
        self.events.push(json.dumps(event).encode())

    def warm_up(self) -> None:
        """Compile or load every kernel before the first paced cycle (not per sample)."""
        from nsbc_rt.control.design import design_from_config

        first_model = next(iter(self.config.models), None)
        scratch = None
        if first_model is not None:
            scratch = NsbcController(design_from_config(self.config, "nsbc", first_model),
                                     kernel=self.kernel)
        self.executor.warm_up(scratch)

    # ------------------------------------------------------------------ commands (not per sample)
    def handle_command(self) -> bool:
        """Act on the pending command; return True if the pacing must re-anchor."""
        seq, code, argument = self.control.take()
        executor = self.executor
        executor.seen_seq = seq
        try:
            reply = self._apply(Command(code), argument)
        except (IllegalTransitionError, NsbcError, ValueError, OSError, KeyError) as exc:
            self.control.acknowledge(seq, False, str(exc))
            executor.emit("refused", command=code, reason=str(exc))
            return not executor.running
        self.control.acknowledge(seq, True, reply)
        return not executor.running

    def _apply(self, command: Command, argument: str) -> str:
        executor = self.executor
        if command == Command.LOAD:
            plan = load_plan(argument)
            controller = NsbcController.from_packed(plan.packed, kernel=self.kernel,
                                                    source=argument)
            executor.load(controller, plan.reference, plan=argument)
            return f"loaded {plan.n_samples} samples"
        if command == Command.UNLOAD:
            executor.unload()
            return "unloaded"
        if command == Command.ARM:
            executor.arm()
            return "armed"
        if command == Command.DISARM:
            executor.disarm()
            return "disarmed"
        if command == Command.START:
            executor.start(json.loads(argument) if argument else {})
            return f"run {executor.run_id} started"
        if command in (Command.STOP, Command.ABORT):
            return executor.stop(command)
        if command == Command.CLEAR:
            executor.clear()
            return "fault cleared"
        if command == Command.SHUTDOWN:
            self.shutdown = True
            executor.halt("shutdown")
            return "shutting down"
        raise ValueError(f"unknown command {command!r}")  # pragma: no cover

    # ------------------------------------------------------------------ the process
    def run(self, stop_after: float | None = None) -> None:
        """Cycle until SHUTDOWN (and any ramp) is done, or for ``stop_after`` s."""
        executor = self.executor
        executor.start_clock()
        deadline = None if stop_after is None else time.monotonic() + stop_after
        while True:
            if self.orphaned and not self.shutdown:  # the daemon died: abort, then leave
                self.shutdown = True
                executor.halt("the daemon died", abort=True)
            if self.sigterm:  # SIGTERM (main): ramp down if running, then leave
                self.sigterm = False
                self.shutdown = True
                executor.halt("SIGTERM")
            executor.run_once()
            if self.shutdown and not executor.running:
                return
            if deadline is not None and time.monotonic() > deadline:
                return


def open_configured_driver(config: Config) -> Driver:
    """The driver ``[driver] backend`` names, through the registry, configured."""
    return open_driver(config.driver.backend, config)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the hard-loop process."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--samples", required=True)
    parser.add_argument("--events", required=True)
    parser.add_argument("--control", required=True)
    parser.add_argument("--lock", default=None, help="the rig's hard-loop lock file")
    parser.add_argument("--daemon-pid", type=int, default=None,
                        help="the daemon: when it dies, abort and leave")
    args = parser.parse_args(argv)
    orphaned = False
    if args.daemon_pid is not None:  # before anything slow: the daemon may die meanwhile
        orphaned = not die_with_parent(signal.SIGHUP, args.daemon_pid)
    lock = RigLock(args.lock) if args.lock else None
    if lock is not None:
        try:
            lock.acquire()
        except RigBusyError as exc:
            print(f"nsbc-rt hardloop: another hard loop runs this rig: {exc}", file=sys.stderr)
            return 3
    config = load_config(args.config)
    samples = SampleRing(args.samples)
    events = EventRing(args.events)
    control = cb.ControlBlock(args.control)
    control.set("loop_pid", os.getpid())
    with open_configured_driver(config) as driver:
        loop = HardLoop(config, driver, samples, events, control)
        loop.orphaned = orphaned

        def on_term(signum, frame):  # SIGTERM: the loop ramps down (if running), then leaves
            loop.sigterm = True

        def on_hangup(signum, frame):  # SIGHUP: the daemon died
            loop.orphaned = True

        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGHUP, on_hangup)
        loop.warm_up()
        warnings = apply_rt_hygiene(config.realtime)
        for warning in warnings:
            print(f"nsbc-rt hardloop: warning: {warning}", file=sys.stderr)
        loop.executor.emit("loop_ready", warnings=warnings, pid=os.getpid())
        try:
            loop.run()
        finally:
            release_rt_hygiene(config.realtime)
    if loop.orphaned:  # nobody else is left to remove the rig's shared memory
        for path in (args.samples, args.events, args.control, args.samples + ".run.json"):
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass
        print("nsbc-rt hardloop: the daemon died; the table is at rest, the loop leaves",
              file=sys.stderr)
    control.close()
    samples.close()
    events.close()
    if lock is not None:
        lock.release()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
