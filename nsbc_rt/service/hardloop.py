"""The hard-loop process: read -> step -> supervise -> write -> push, once per sample.

This process does nothing else.  It is paced by absolute deadlines
(:class:`~nsbc_rt.rt.loop.Pacer`) or, for a hardware-paced driver, by the
driver's blocking ``read()``.  With a driver whose I/O is a compiled kernel
(the simulated plant) and ``[realtime] compiled_cycle`` on, RUNNING samples
run in compiled stretches of up to 60 ms, waits included
(:mod:`nsbc_rt.rt.compiled_cycle`); everything else goes through
:meth:`HardLoop.cycle`.  Commands arrive through the
:class:`~nsbc_rt.rt.control_block.ControlBlock` (one integer compare per
sample); every sample goes into the :class:`~nsbc_rt.rt.ring.SampleRing`;
rare events (state changes, faults) go into the
:class:`~nsbc_rt.rt.ring.EventRing`.  The telemetry and logger processes read
those rings; this process never touches Zenoh, MCAP or the file system while
RUNNING.

Run it as ``python -m nsbc_rt.service.hardloop --config FILE --samples PATH
--events PATH --control PATH`` (the daemon does).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Sequence

import numpy as np

from nsbc_rt.config import Config, load_config
from nsbc_rt.errors import NsbcError
from nsbc_rt.hardware.driver import (
    MEAS_SAMPLE,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    CompiledIo,
    Driver,
)
from nsbc_rt.hardware.registry import open_driver
from nsbc_rt.rt import compiled_cycle as cc
from nsbc_rt.rt import control_block as cb
from nsbc_rt.rt.controller import NsbcController
from nsbc_rt.rt.cycle import (
    finish_sample,
    finish_sample_reference,
    running_step,
    running_step_reference,
)
from nsbc_rt.rt.loop import Pacer, apply_rt_hygiene, release_rt_hygiene
from nsbc_rt.rt.ramp import RampDown
from nsbc_rt.rt.ring import FIELD_INDEX, N_FIELDS, EventRing, SampleRing
from nsbc_rt.rt.states import Command, IllegalTransitionError, State, next_state
from nsbc_rt.rt.supervisor import Supervisor, describe_flags

_F = FIELD_INDEX
_COMPUTE = FIELD_INDEX["compute_us"]
#: which of HardLoop._arrays_of() the step changes: zi, drive history, its position, out,
#: supervisor state (the rest are parameters)
_STATE_ARRAYS = (1, 4, 5, 6, 7)


class HardLoop:
    """The per-sample cycle and the state machine around it.

    Parameters
    ----------
    config
        Validated config (loop rate, safety limits, real-time settings).
    driver
        An open driver (the simulated plant by default).
    samples, events, control
        The shared rings and control block (attached; the daemon owns them).
    kernel
        ``"numba"`` (the compiled per-sample kernels of :mod:`nsbc_rt.rt.cycle`,
        the default) or ``"python"`` (their plain-Python references).
    """

    def __init__(self, config: Config, driver: Driver, samples: SampleRing, events: EventRing,
                 control: cb.ControlBlock, kernel: str = "numba"):
        if kernel not in ("numba", "python"):
            raise ValueError(f"kernel must be 'numba' or 'python', not {kernel!r}")
        self.kernel = kernel
        self.config = config
        self.driver = driver
        self.samples = samples
        self.events = events
        self.control = control
        self.fs = config.sample_rate_hz
        self.period_ns = round(1e9 / self.fs)
        self.pacer = Pacer(self.period_ns, config.realtime.spin_ns)
        self.supervisor = Supervisor(config.safety, self.fs, kernel=kernel)
        self.ramp = RampDown(config.safety, self.fs)
        self.state = State.IDLE
        self.row = np.zeros(N_FIELDS)
        self.seen_seq = control.get(cb.C_CMD_SEQ)
        self.controller: NsbcController | None = None
        self.reference = np.zeros((3, 1))
        self.n_reference = 0
        self.k = 0
        self.run_id = 0
        self.run_info: dict = {}
        self.fault_flags = 0
        self.last_drive = 0.0
        self.prev_drive = 0.0
        self.last_reading = -1.0
        self.stop_requested = False
        self.run_samples = 0
        self.shutdown = False
        self.hardware_paced = bool(driver.hardware_paced)
        # what the two per-sample kernels work on (bound once; the controller's at LOAD)
        self._running_step = running_step if kernel == "numba" else running_step_reference
        self._finish_sample = finish_sample if kernel == "numba" else finish_sample_reference
        self._ring_rows = samples.rows
        self._ring_header = samples.header
        self._words = control.words
        self._step_arrays: tuple = ()
        # scratch copies the pre-warm steps instead of the real state
        self.prewarm_ns = min(max(0, config.realtime.prewarm_ns), self.period_ns // 2)
        self._shadow_arrays: tuple = ()
        self._shadow_row = np.zeros(N_FIELDS)
        self._shadow_rows = np.zeros((2, N_FIELDS))
        self._shadow_header = np.zeros_like(samples.header)
        self._shadow_words = np.zeros_like(control.words)
        # the compiled RUNNING cycle (nsbc_rt.rt.compiled_cycle): its state arrays
        self.compiled = bool(config.realtime.compiled_cycle) and kernel == "numba"
        self.chunk_cycles = max(1, round(0.06 * self.fs))  # back to Python every 60 ms at most
        self._io: CompiledIo | None = None
        self._chunk_call = None
        self._chunk_args: tuple = ()
        self._pacer_state = np.zeros(cc.PACER_SIZE, dtype=np.int64)
        self._int_state = np.zeros(cc.INT_STATE_SIZE, dtype=np.int64)
        self._float_state = np.zeros(cc.FLOAT_STATE_SIZE)
        self._chunk_result = np.zeros(cc.RESULT_SIZE)
        self._timespec = np.zeros(2, dtype=np.int64)
        self.sigterm = False

    def warm_up(self) -> None:
        """Compile or load every numba kernel before the first paced cycle."""
        from nsbc_rt.control.design import design_from_config

        first_model = next(iter(self.config.models), None)
        if first_model is not None:
            scratch = NsbcController(design_from_config(self.config, "nsbc", first_model),
                                     kernel=self.kernel)
            scratch.step(0.0, 0.0, 0.0, 0.0)
            arrays = self._arrays_of(scratch)
            self._running_step(*arrays, np.zeros((3, 1)), 0, 0.0, 0.0, True, 0,
                               np.zeros_like(self.row))
        self._finish_sample(np.zeros((2, self.row.shape[0])), np.zeros_like(self._ring_header),
                            np.zeros_like(self.row), np.zeros_like(self._words), self.fs,
                            0, 0.0, 0.0, 0.0, 0, 0, 0, 0)
        io = self.driver.compiled_io() if self.compiled and first_model is not None else None
        if io is not None:  # compile (or load) the compiled cycle for this driver; runs nothing
            cc.running_chunk(0, False, *self._chunk_arguments(io, arrays, np.zeros((3, 1))))
        self.supervisor.check(0.0, 0.0, 0.0, 0.0, 0.0, True, 0)
        self.supervisor.reset()
        self.ramp.start(0.0, 0.0)
        self.ramp.step()

    def _arrays_of(self, controller: NsbcController) -> tuple:
        """The arrays :func:`~nsbc_rt.rt.cycle.running_step` updates, in its order."""
        return (controller.sos, controller.zi, controller.sections, controller.gains,
                controller.drive_history, controller.history_pos, controller.out,
                self.supervisor.state, self.supervisor.limits_array)

    # ------------------------------------------------------------------ events (not per sample)
    def emit(self, kind: str, **fields) -> None:
        """Push one JSON event (state changes and faults only; allocates)."""
        fields.update(type=kind, sample=int(self.samples.write_count), run_id=self.run_id,
                      state=self.state.name, wall_time=time.time())
        self.events.push(json.dumps(fields).encode())

    def _set_state(self, state: State, **fields) -> None:
        previous = self.state
        self.state = state
        self.control.words[cb.C_STATE] = int(state)
        self.emit("state", previous=previous.name, **fields)

    # ------------------------------------------------------------------ commands (not per sample)
    def handle_command(self) -> bool:
        """Act on the pending command; return True if the pacing must re-anchor."""
        seq, code, argument = self.control.take()
        self.seen_seq = seq
        try:
            command = Command(code)
            target = next_state(self.state, command)
            reply = self._apply(command, target, argument)
        except (IllegalTransitionError, NsbcError, ValueError, OSError, KeyError) as exc:
            self.control.acknowledge(seq, False, str(exc))
            self.emit("refused", command=code, reason=str(exc))
            return self.state not in (State.RUNNING, State.RAMP_DOWN)
        self.control.acknowledge(seq, True, reply)
        return self.state not in (State.RUNNING, State.RAMP_DOWN)

    def _apply(self, command: Command, target: State, argument: str) -> str:
        if command == Command.LOAD:
            with np.load(argument) as plan:
                packed = {name: plan[name] for name in ("sos", "sections", "gains",
                                                        "delay_samples")}
                reference = np.vstack([plan["reference_accel"], plan["reference_vel"],
                                       plan["reference_disp"]]).astype(np.float64)
            controller = NsbcController.from_packed(packed, kernel=self.kernel)
            self.controller, self.reference = controller, np.ascontiguousarray(reference)
            self._step_arrays = self._arrays_of(controller)
            # the pre-warm's copies: the state arrays copied, the parameters shared
            self._shadow_arrays = tuple(a.copy() if i in _STATE_ARRAYS else a
                                        for i, a in enumerate(self._step_arrays))
            self.n_reference = reference.shape[1]
            self.control.words[cb.C_TOTAL] = self.n_reference
            self._set_state(target, plan=argument, samples=self.n_reference)
            return f"loaded {self.n_reference} samples"
        if command == Command.UNLOAD:
            self.controller = None
            self.n_reference = 0
            self._set_state(target)
            return "unloaded"
        if command == Command.ARM:
            self._set_state(target)
            return "armed"
        if command == Command.DISARM:
            self._set_state(target)
            return "disarmed"
        if command == Command.START:
            self.run_info = json.loads(argument) if argument else {}
            self.run_id = int(self.run_info.get("run_id", self.run_id + 1))
            self.controller.reset()
            self.supervisor.reset()
            self.k = 0
            self.fault_flags = 0
            self.stop_requested = False
            self.samples.reset(self.run_id)
            self.control.words[cb.C_RUN_ID] = self.run_id
            self.control.words[cb.C_SAMPLE] = 0
            self.control.words[cb.C_FAULT_FLAGS] = 0
            self.pacer.overruns = self.pacer.missed = 0
            self.driver.mark_run_start()  # this cycle's reading is the run's sample 0
            self._io = (self.driver.compiled_io()
                        if self.compiled and not self.hardware_paced else None)
            if self._io is not None:
                self._chunk_args = self._chunk_arguments(self._io, self._step_arrays,
                                                         self.reference)
                self._chunk_call = self._bind_chunk()
            self.emit("run_start", sample_rate_hz=self.fs, samples_planned=self.n_reference,
                      **self.run_info)
            self._set_state(target)
            return f"run {self.run_id} started"
        if command in (Command.STOP, Command.ABORT):
            self._begin_ramp(0, reason=command.name.lower())
            return f"{command.name.lower()}: ramping down"
        if command == Command.CLEAR:
            self.fault_flags = 0
            self.control.words[cb.C_FAULT_FLAGS] = 0
            self._set_state(target)
            return "fault cleared"
        if command == Command.SHUTDOWN:
            self.shutdown = True
            if self.state == State.RUNNING:
                self._begin_ramp(0, reason="shutdown")
            return "shutting down"
        raise ValueError(f"unknown command {command!r}")  # pragma: no cover

    # ------------------------------------------------------------------ faults and ramps
    def _begin_ramp(self, flags: int, reason: str) -> None:
        """Leave RUNNING: ramp the drive to zero from where it is."""
        self.ramp.start_from_drives(self.last_drive, self.prev_drive)
        self.fault_flags |= flags
        self.control.words[cb.C_FAULT_FLAGS] = self.fault_flags
        if flags:
            info = self.supervisor.trip_info()
            self.control.words[cb.C_TRIP_SAMPLE] = self.samples.write_count
            self.emit("fault", flags=int(flags), faults=describe_flags(flags), **info)
        self._set_state(State.RAMP_DOWN, reason=reason)

    def _end_run(self) -> None:
        final = State.FAULT if self.fault_flags else State.IDLE
        self._set_state(final)  # before run_end, so the run's log holds its final state
        # this cycle's row (the ramp's last, at zero) is the run's last one
        self.emit("run_end", samples=int(self.samples.write_count) + 1,
                  reference_samples=self.n_reference, completed=self.k >= self.n_reference,
                  faults=describe_flags(self.fault_flags), final_state=final.name,
                  overruns=self.pacer.overruns, missed_deadlines=self.pacer.missed,
                  driver=self.driver.statistics(), **self.run_info)

    # ------------------------------------------------------------------ the cycle
    def prewarm(self) -> None:
        """Run this cycle's kernels on scratch copies shortly before the deadline.

        Real-time: no allocation, no I/O; nothing observable changes (the
        driver's :meth:`~nsbc_rt.hardware.driver.Driver.prewarm`, then the controller and
        supervisor stepped on copies of their states, then a row pushed into a
        scratch ring).  The cycle after the deadline then starts with warm
        caches; docs/BENCHMARKS.md (c) measures what that is worth.
        """
        self.driver.prewarm()
        measurement = self.driver.read()
        if self.state == State.RUNNING:
            real, shadow = self._step_arrays, self._shadow_arrays
            for i in _STATE_ARRAYS:
                np.copyto(shadow[i], real[i])
            self._running_step(*shadow, self.reference, self.k, measurement[MEAS_TABLE_ACCEL],
                               measurement[MEAS_TABLE_DISP], True, 0, self._shadow_row)
        self._finish_sample(self._shadow_rows, self._shadow_header, self._shadow_row,
                            self._shadow_words, self.fs, int(self.state), 0.0, 0.0, 0.0, 0, 0,
                            0, 0)

    def cycle(self, latency_ns: int, start_ns: int) -> None:
        """One sample: read, (command), step, supervise, write, push.

        Real-time while RUNNING: no allocation but Python floats, no I/O but
        the driver; commands and state changes (rare) are handled outside the
        steady state.
        """
        measurement = self.driver.read()
        if self.hardware_paced:  # the sample is due when it arrives: finish within T of it
            self.pacer.deadline_ns = time.monotonic_ns()
        table_accel = measurement[MEAS_TABLE_ACCEL]
        table_disp = measurement[MEAS_TABLE_DISP]
        reading = measurement[MEAS_SAMPLE]
        new_reading = reading != self.last_reading
        self.last_reading = reading
        if self.control.pending(self.seen_seq) and self.handle_command():
            self.pacer.start()  # commands outside a run may take milliseconds
            self.control.words[cb.C_RESYNCS] += 1
        row = self.row
        state = self.state
        drive = 0.0
        if state == State.RUNNING:
            drive, flags = self._running_step(*self._step_arrays, self.reference, self.k,
                                              table_accel, table_disp, new_reading,
                                              self.pacer.consecutive_overruns, row)
            drive = self._after_step(drive, flags)
        elif state == State.RAMP_DOWN:
            drive = self.ramp.step()
            flags = self.supervisor.check(table_accel, table_disp, drive, 0.0, 0.0,
                                          new_reading, self.pacer.consecutive_overruns)
            flags &= self.supervisor.ramp_fatal_mask  # the ramp itself obeys the drive limits
            self.fault_flags |= flags
            row[_F["reference_accel"]] = row[_F["reference_vel"]] = 0.0
            row[_F["reference_disp"]] = 0.0
            row[_F["u_r"]] = row[_F["u_sigma"]] = row[_F["u_e"]] = 0.0
            row[_F["fault_flags"]] = flags
            if self.ramp.done:
                self._end_run()
        else:
            row[_F["fault_flags"]] = 0.0
        self._write_and_push(state, drive, table_accel, table_disp, latency_ns, start_ns)

    def _after_step(self, drive: float, flags: int) -> float:
        """Count a RUNNING sample; on a fault or at the reference's end, start the ramp.

        Returns the drive to write.  Real-time unless a ramp starts (then it
        emits events, as every state change does).
        """
        self.k += 1
        if flags:
            self._begin_ramp(flags, reason="fault")
            return self.ramp.step()
        if self.k >= self.n_reference:
            self._begin_ramp(0, reason="end of reference")
        return drive

    def _write_and_push(self, state: State, drive: float, table_accel: float,
                        table_disp: float, latency_ns: int, start_ns: int) -> None:
        """Write the drive, push the sample's row, note its compute time.

        Real-time: no allocation but Python floats, no I/O but the driver.
        """
        self.driver.write(drive)
        self.prev_drive = self.last_drive
        self.last_drive = drive
        pacer = self.pacer
        self._finish_sample(self._ring_rows, self._ring_header, self.row, self._words, self.fs,
                            int(state), table_accel, table_disp, drive, latency_ns,
                            pacer.overruns, pacer.missed, self.k)
        self.row[_COMPUTE] = (time.monotonic_ns() - start_ns) * 1e-3

    def _python_cycle(self, paced: bool, close: bool = True) -> None:
        """One sample through the Python cycle: pre-warm, wait, :meth:`cycle`, close.

        Real-time as :meth:`cycle` is.  Unpaced (a hardware-paced driver, or
        tests) there is no pre-warm and no wait; ``close=False`` also leaves
        the pacer alone (tests that keep no time).
        """
        if paced and self.prewarm_ns:
            self.pacer.sleep_before(self.prewarm_ns)
            self.prewarm()
        latency = self.pacer.wait() if paced else 0
        self.cycle(latency, time.monotonic_ns())
        if close:
            self._close_cycle()

    def _close_cycle(self) -> None:
        """Advance the pacer; record the longest run of overruns.  Real-time."""
        if self.pacer.finish_cycle() and self.pacer.consecutive_overruns >= 1:
            self.control.words[cb.C_MAX_CONSECUTIVE_OVERRUNS] = max(
                self.control.words[cb.C_MAX_CONSECUTIVE_OVERRUNS],
                self.pacer.consecutive_overruns)

    def _chunk_arguments(self, io: CompiledIo, step_arrays: tuple, reference) -> tuple:
        """:func:`~nsbc_rt.rt.compiled_cycle.running_chunk`'s arguments after
        ``max_cycles, paced``: the same objects for a whole run.  Not per sample."""
        return (self._pacer_state, io.advance, io.buffer, io.record, io.measurement, *step_arrays,
                reference, self._int_state, self._float_state, self.row, self._ring_rows,
                self._ring_header, self._words, self.fs, self._chunk_result, self._timespec)

    def _bind_chunk(self):
        """The compiled chunk for this run's argument types, resolved once.

        numba's dispatcher types every argument on every call; for the
        driver's kernel (a compiled function as an argument) that alone takes
        ~13 us hot and several times that cold, between two samples.  The
        types do not change during a run, so the overload is looked up here,
        at START, and its entry point is called directly; if there is none
        for these types (no warm-up), the dispatcher is used.  Not per sample.
        """
        from numba import typeof

        types = tuple(typeof(a) for a in (0, True, *self._chunk_args))
        overload = cc.running_chunk.overloads.get(types)
        return cc.running_chunk if overload is None else overload.entry_point

    def run_compiled_chunk(self, paced: bool = True) -> None:
        """Up to ``chunk_cycles`` RUNNING samples in compiled code, then what Python must do.

        ``paced=False`` (tests) runs them back to back and leaves the pacer alone,
        as calling :meth:`cycle` directly does.

        Real-time: the loop's state goes into and out of small preallocated
        arrays; the samples themselves run in
        :func:`~nsbc_rt.rt.compiled_cycle.running_chunk`.  A pending command, a
        fault, the reference's end and the driver's own Python work (its budget
        runs out) are handled here in the Python cycle, the same as without the
        compiled cycle.
        """
        io = self._io
        budget = min(self.chunk_cycles, io.budget(), self.n_reference - self.k)
        if budget <= 0:  # the driver needs its Python side for this sample
            self._python_cycle(paced, close=paced)
            return
        pacer, ps = self.pacer, self._pacer_state
        ps[cc.P_DEADLINE] = pacer.deadline_ns
        ps[cc.P_PERIOD] = pacer.period_ns
        ps[cc.P_SPIN] = pacer.spin_ns
        ps[cc.P_CYCLES] = pacer.cycles
        ps[cc.P_MISSED] = pacer.missed
        ps[cc.P_OVERRUNS] = pacer.overruns
        ps[cc.P_CONSECUTIVE] = pacer.consecutive_overruns
        ints, floats = self._int_state, self._float_state
        ints[cc.I_K] = self.k
        ints[cc.I_N_REFERENCE] = self.n_reference
        ints[cc.I_DRIVER_SAMPLE] = io.sample()
        ints[cc.I_SEEN_SEQ] = self.seen_seq
        floats[cc.F_LAST_READING] = self.last_reading
        floats[cc.F_LAST_DRIVE] = self.last_drive
        floats[cc.F_PREV_DRIVE] = self.prev_drive
        code, done = self._chunk_call(budget, paced, *self._chunk_args)
        pacer.deadline_ns = int(ps[cc.P_DEADLINE])
        pacer.cycles = int(ps[cc.P_CYCLES])
        pacer.missed = int(ps[cc.P_MISSED])
        pacer.overruns = int(ps[cc.P_OVERRUNS])
        pacer.consecutive_overruns = int(ps[cc.P_CONSECUTIVE])
        self.k = int(ints[cc.I_K])
        self.last_reading = float(floats[cc.F_LAST_READING])
        self.last_drive = float(floats[cc.F_LAST_DRIVE])
        self.prev_drive = float(floats[cc.F_PREV_DRIVE])
        if done:
            io.commit(done, self.last_drive)
        result = self._chunk_result
        if code == cc.CHUNK_COMMAND:  # waited, not started: the Python cycle runs it
            self.cycle(int(result[cc.R_LATENCY]), int(result[cc.R_START]))
            if paced:
                self._close_cycle()
        elif code == cc.CHUNK_TAIL:  # stepped: finish it here (ramp, write, push)
            drive = self._after_step(float(result[cc.R_DRIVE]), int(result[cc.R_FLAGS]))
            self._write_and_push(State.RUNNING, drive, float(result[cc.R_TABLE_ACCEL]),
                                 float(result[cc.R_TABLE_DISP]), int(result[cc.R_LATENCY]),
                                 int(result[cc.R_START]))
            if paced:
                self._close_cycle()

    def run(self, stop_after: float | None = None) -> None:
        """Cycle until SHUTDOWN (and any ramp) is done."""
        paced = not self.driver.hardware_paced
        self.pacer.start()
        deadline = None if stop_after is None else time.monotonic() + stop_after
        while True:
            if self.sigterm:  # SIGTERM (main): ramp down if running, then leave
                self.sigterm = False
                self.shutdown = True
                if self.state == State.RUNNING:
                    self._begin_ramp(0, reason="SIGTERM")
            if self._io is not None and self.state == State.RUNNING and paced:
                self.run_compiled_chunk()
            else:
                self._python_cycle(paced)
            if self.shutdown and self.state not in (State.RUNNING, State.RAMP_DOWN):
                return
            if deadline is not None and time.monotonic() > deadline:
                return


def open_configured_driver(config: Config) -> Driver:
    """The driver the config names (``[driver] backend``, else ``[plant] backend``),
    through the registry; ``[driver]``'s backend options go in as keywords."""
    backend = config.driver.backend if config.driver is not None else config.plant.backend
    return open_driver(backend, config)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the hard-loop process."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--samples", required=True)
    parser.add_argument("--events", required=True)
    parser.add_argument("--control", required=True)
    args = parser.parse_args(argv)
    config = load_config(args.config)
    samples = SampleRing(args.samples)
    events = EventRing(args.events)
    control = cb.ControlBlock(args.control)
    control.words[cb.C_LOOP_PID] = os.getpid()
    with open_configured_driver(config) as driver:
        loop = HardLoop(config, driver, samples, events, control)
        loop.warm_up()

        def on_term(signum, frame):  # SIGTERM: the loop ramps down (if running), then leaves
            loop.sigterm = True

        signal.signal(signal.SIGTERM, on_term)
        warnings = apply_rt_hygiene(config.realtime)
        for warning in warnings:
            print(f"nsbc-rt hardloop: warning: {warning}", file=sys.stderr)
        loop.emit("loop_ready", warnings=warnings, pid=os.getpid())
        try:
            loop.run()
        finally:
            release_rt_hygiene(config.realtime)
    control.close()
    samples.close()
    events.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
