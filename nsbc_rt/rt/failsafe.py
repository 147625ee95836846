"""How the executor brings the table to rest: stop and abort, stalls, faults, the ramp.

:class:`BringToRest` is the part of :class:`~nsbc_rt.rt.executor.Executor` that
leaves RUNNING: the operator's stop and abort (accepted in every state, served
from the control block's priority channel ahead of any command), a stall (a
wake-up more than ``[safety] max_late_periods`` late: no catch-up, ``STALL``),
a log that cannot be written (``LOG_FAULT`` and ``[safety] on_log_fault``), a
driver that reports its table no longer follows (``DRIVER_FAULT``), and the
ramp-down that ends every run.  It works on the executor's attributes
(``state``, ``ramp``, ``supervisor``, ``driver``, ``fault_flags``, the status
record) and calls its ``emit``, ``_set_state`` and ``disarm``.  Nothing here
runs per sample: each method runs once per event, inside the paced loop.
"""

from __future__ import annotations

from typing import Any

from nsbc_rt.rt.limits import FAULT_DRIVER, FAULT_LOG, FAULT_STALL
from nsbc_rt.rt.states import Command, State, next_state
from nsbc_rt.rt.supervisor import describe_flags


class BringToRest:
    """Stop, abort, stall, log and driver faults, and the end of a run (a mixin of the
    executor; see the module docstring)."""

    def stop(self, command: Command = Command.STOP) -> str:
        """STOP or ABORT, accepted in every state; returns what it did.

        RUNNING: ramp the drive to zero from where it is (ABORT with the abort
        bounds).  RAMP_DOWN: the ramp goes on (ABORT switches it to the abort
        bounds).  ARMED: disarm.  Elsewhere the table is at rest already.
        Not per sample.
        """
        next_state(self.state, command)  # every state allows them (rt/states.py)
        return self.halt(command.name.lower(), abort=command == Command.ABORT)

    def halt(self, reason: str, abort: bool = False) -> str:
        """Bring the table to rest from any state; returns what it did.

        RUNNING ramps down (with the abort bounds if ``abort``), RAMP_DOWN goes
        on (switched to the abort bounds if ``abort``), ARMED disarms.
        """
        state = self.state
        if state == State.RUNNING:
            self._begin_ramp(0, reason, abort=abort)
            return "ramping down" + (" (abort)" if abort else "")
        if state == State.RAMP_DOWN:
            if abort and not self.ramp.aborting:
                self.ramp.select(True)
                self.emit("ramp", reason=reason, abort=True)
                return "ramping down, now with the abort limits"
            return "already ramping down"
        if state == State.ARMED:
            self.disarm()
            return "disarmed"
        return f"at rest ({state.name})"

    def serve_halts(self) -> None:
        """Act on the stop and abort requests of the priority channel (abort first).

        Called every cycle the control block's ``abort_seq`` or ``stop_seq``
        differs from what was served, before the command mailbox.  Not per
        sample (rare); emits an event.
        """
        status = self._status
        abort_seq, stop_seq = int(self._abort_seq[0]), int(self._stop_seq[0])
        if abort_seq != self.abort_seen:
            self.abort_seen = abort_seq
            outcome = self.halt("abort", abort=True)
            status["abort_served"] = abort_seq
            self.emit("halt", command="abort", outcome=outcome)
        if stop_seq != self.stop_seen:
            self.stop_seen = stop_seq
            outcome = self.halt("stop")
            status["stop_served"] = stop_seq
            self.emit("halt", command="stop", outcome=outcome)


    # ------------------------------------------------------------------ faults and ramps
    def _begin_ramp(self, flags: int, reason: str, *, abort: bool = False,
                    from_rest: bool = False, **info: Any) -> None:
        """Leave RUNNING: ramp the drive to zero from where it is.

        ``abort`` ramps with the abort bounds; ``from_rest`` starts the ramp at
        the last drive with zero velocity (after a stall the drive has been
        held).  A supervisor trip's values go into the fault event; other
        faults pass theirs in ``info``.
        """
        self.ramp.select(abort)
        if from_rest:
            self.ramp.start(self.last_drive, 0.0)
        else:
            self.ramp.start_from_drives(self.last_drive, self.prev_drive)
        if flags:
            self._latch(flags, **(info or self.supervisor.trip_info()))
        self._set_state(State.RAMP_DOWN, reason=reason)

    def _latch(self, flags: int, **info: Any) -> None:
        """Latch ``flags`` into the run's faults and emit the fault event."""
        self.fault_flags |= flags
        self._status["fault_flags"] = self.fault_flags
        self._status["trip_sample"] = self.samples.write_count
        self.emit("fault", flags=int(flags), faults=describe_flags(flags), **info)

    def _on_stall(self, latency_ns: int) -> None:
        """A wake-up ``latency_ns`` late, beyond ``max_late_ns``: no catch-up.

        RUNNING: a ``STALL`` fault, and the ramp starts from the held drive at
        rest; RAMP_DOWN: the fault is latched and the ramp restarts from rest
        where it is; otherwise (the drive is zero) an event.  The pacer has
        re-anchored already, so the missed samples are skipped.  Not per sample.
        """
        status = self._status
        status["stall_ns"] = max(int(status["stall_ns"]), int(latency_ns))
        late = {"late_ms": latency_ns * 1e-6, "max_late_ms": self.max_late_ns * 1e-6}
        if self.state == State.RUNNING:
            self._begin_ramp(FAULT_STALL, "stall", from_rest=True, **late)
        elif self.state == State.RAMP_DOWN:
            self._latch(FAULT_STALL, **late)
            self.ramp.start(self.ramp.drive_m, 0.0)
        else:
            self.emit("stall", **late)

    def _on_driver_fault(self, status: int) -> None:
        """The driver reports that the table no longer follows (``STATUS_FATAL_MASK``).

        RUNNING: ``DRIVER_FAULT`` and the ramp; RAMP_DOWN: latched once.  Not per
        sample.
        """
        if self.fault_flags & FAULT_DRIVER:
            return
        info = {"driver_status": status}
        if self.state == State.RUNNING:
            self._begin_ramp(FAULT_DRIVER, "driver fault", **info)
        else:
            self._latch(FAULT_DRIVER, **info)

    def _on_log_fault(self) -> None:
        """The logger reports a write error (``log_fault``, an errno) or its end.

        While a run moves the table: ``LOG_FAULT`` is latched and
        ``[safety] on_log_fault`` applies ("stop": ramp down now; "continue":
        play on, end in FAULT).  Otherwise an event.  Not per sample.
        """
        code = int(self._log_fault[0])
        self.log_fault_seen = code
        if code == 0:
            return
        info = {"errno": code, "action": self.on_log_fault}
        if self.state == State.RUNNING and self.on_log_fault == "stop":
            self._begin_ramp(FAULT_LOG, "log fault", **info)
        elif self.state in (State.RUNNING, State.RAMP_DOWN):
            self._latch(FAULT_LOG, **info)
        else:
            self.emit("log_fault", **info)

    def _end_run(self) -> None:
        """The drive and the table rest: IDLE or FAULT, the run's end, the driver deactivated.

        A table that did not settle within ``[safety] settle_timeout_s``
        (:class:`~nsbc_rt.rt.settle.SettleWatch`) is a ``not_settled`` event, and
        ``settled`` false in ``run_end``; the drive is zero either way.
        """
        settle = self.settle.summary()
        if not settle["settled"]:
            self.emit("not_settled", **settle, settle_velocity_mps=self.settle.speed_limit_mps)
        final = State.FAULT if self.fault_flags else State.IDLE
        self._set_state(final)  # before run_end, so the run's log holds its final state
        # this cycle's row (the ramp's last, at zero) is the run's last one
        self.emit("run_end", samples=int(self.samples.write_count) + 1,
                  reference_samples=self.n_reference, completed=self.k >= self.n_reference,
                  faults=describe_flags(self.fault_flags), final_state=final.name,
                  overruns=self.pacer.overruns, missed_deadlines=self.pacer.missed,
                  driver=self.driver.statistics(), **settle, **self.run_info)
        self.driver.deactivate()
