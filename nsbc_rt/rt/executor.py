"""The one control executor: read -> update -> write -> record, once per sample.

Every closed-loop run goes through :class:`Executor`, whatever drives the
table and whatever keeps time:

* the daemon's hard loop (:mod:`nsbc_rt.service.hardloop`) runs it on the
  real-time clock (:attr:`Pacing.REALTIME`: absolute deadlines) or on the
  driver's (:attr:`Pacing.HARDWARE`: a blocking ``read``), its commands
  arriving between a sample's read and its step;
* ``simulate`` and ``identify`` run it unpaced (:attr:`Pacing.NONE`), as fast
  as it goes, through :func:`nsbc_rt.rt.offline.run_offline`.

Per sample, in every state::

    measurement = driver.read()
    a stop or abort request (the priority channel), then a pending command
    (on_command), then a log fault and a stall are handled here
    RUNNING:    drive, flags = controller step + supervisor     (rt/cycle.py)
                a fault or the reference's end starts the ramp
    RAMP_DOWN:  drive = ramp step; the supervisor checks sensors and timing;
                once the drive rests, the run ends when the table does (rt/settle.py)
    otherwise:  drive = 0
    driver.write(drive)
    push the row into the sample ring, update the status record (rt/cycle.py)

With a driver whose I/O is a compiled kernel, RUNNING samples run in compiled
stretches (:mod:`nsbc_rt.rt.compiled_cycle`): the same kernels in the same
order, so the rows are the same bit for bit.  The transitions of
:mod:`nsbc_rt.rt.states` are methods here (:meth:`Executor.load`,
:meth:`~Executor.arm`, :meth:`~Executor.start`, ...), each checked against the
state machine and each reaching the driver's lifecycle where it must (ARM
activates, DISARM and the end of a run deactivate).  Stop, abort, stalls, log
and driver faults and the end of a run are :class:`~nsbc_rt.rt.failsafe.BringToRest`'s
(:mod:`nsbc_rt.rt.failsafe`).  Events (state changes, faults, run start and
end) go to the owner's ``emit`` callback as dicts.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from nsbc_rt.hardware.driver import (
    MEAS_SAMPLE,
    MEAS_STATUS,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    STATUS_FATAL_MASK,
    CompiledIo,
    Driver,
)
from nsbc_rt.rt import compiled_cycle as cc
from nsbc_rt.rt.control_block import scratch_words
from nsbc_rt.rt.controller import NsbcController
from nsbc_rt.rt.cycle import (
    finish_sample,
    finish_sample_reference,
    running_step,
    running_step_reference,
)
from nsbc_rt.rt.failsafe import BringToRest
from nsbc_rt.rt.loop import Pacer
from nsbc_rt.rt.ramp import RampDown
from nsbc_rt.rt.ring import FIELD_INDEX, N_FIELDS, SampleRing
from nsbc_rt.rt.settle import SettleWatch
from nsbc_rt.rt.states import Command, State, next_state
from nsbc_rt.rt.supervisor import Supervisor

_F = FIELD_INDEX
_COMPUTE = FIELD_INDEX["compute_us"]
_START = FIELD_INDEX["cycle_start_s"]
#: which of Executor._arrays_of() the step changes: zi, drive history, its position, out,
#: supervisor state (the rest are parameters)
_STATE_ARRAYS = (1, 4, 5, 6, 7)
#: a compiled stretch hands back to Python at least this often [s]
CHUNK_S = 0.06


def _entry_point(kernel: Callable, *arguments: Any) -> Callable:
    """``kernel``'s compiled entry point for the types of ``arguments``, if compiled.

    numba's dispatcher types every argument on every call (about 0.5 us for a
    dozen arrays, far more for a compiled function as an argument); within a
    run the types never change, so the overload is looked up once and its
    entry point called directly.  Before the kernel is compiled for these
    types (no warm-up yet) the dispatcher itself is returned.  Not per sample.
    """
    from numba import typeof

    overload = kernel.overloads.get(tuple(typeof(a) for a in arguments))
    return kernel if overload is None else overload.entry_point


class Pacing(enum.Enum):
    """What keeps the executor's time."""

    #: absolute deadlines on the monotonic clock (:class:`~nsbc_rt.rt.loop.Pacer`)
    REALTIME = "realtime"
    #: the driver's ``read`` blocks until its sample arrives; cycles are closed on it
    HARDWARE = "hardware"
    #: nothing: as fast as it goes, no waits, no overrun accounting (offline runs)
    NONE = "none"


class Executor(BringToRest):
    """The per-sample cycle and the run states around it.

    Parameters
    ----------
    driver
        A configured driver (INACTIVE; ARM activates it).
    safety
        The supervisor's limits (``[safety]``, a
        :class:`~nsbc_rt.config.safety.SupervisorLimits`).
    sample_rate_hz
        fs [Hz].
    samples
        The sample ring every cycle pushes its row into (shared memory for the
        daemon, this process's memory offline).
    words
        The status record, shape (1,) of
        :data:`~nsbc_rt.rt.control_block.CONTROL_DTYPE` (the control block's
        ``words``, or :func:`~nsbc_rt.rt.control_block.scratch_words`).
    emit
        Called with each event (a JSON-ready dict with ``type``); not per sample.
    pacing
        What keeps time (:class:`Pacing`).
    spin_ns, prewarm_ns
        The pacer's spin before each deadline, and how early the Python cycle
        wakes to pre-warm its kernels (0: never) [ns] (``[realtime]``).
    compiled
        Run RUNNING samples in compiled stretches when the driver offers its I/O
        as a kernel (``[realtime] compiled_cycle``); needs ``kernel="numba"``.
    kernel
        ``"numba"`` (the compiled kernels of :mod:`nsbc_rt.rt.cycle`) or
        ``"python"`` (their plain-Python references).

    Attributes
    ----------
    on_command
        Called when the status record's ``cmd_seq`` differs from
        :attr:`seen_seq`, between the read and the step; returns True if the
        pacing must re-anchor.  None: commands are not polled.
    """

    def __init__(self, driver: Driver, safety: Any, sample_rate_hz: float,
                 samples: SampleRing, words: np.ndarray, *,
                 emit: Callable[[dict], None], pacing: Pacing = Pacing.NONE,
                 spin_ns: int = 20_000, prewarm_ns: int = 0, compiled: bool = False,
                 kernel: str = "numba"):
        if kernel not in ("numba", "python"):
            raise ValueError(f"kernel must be 'numba' or 'python', not {kernel!r}")
        if pacing is Pacing.HARDWARE and not driver.hardware_paced:
            raise ValueError(f"{driver!r} does not pace the loop")
        self.kernel = kernel
        self.driver = driver
        self.samples = samples
        self.words = words
        self._status = words[0]
        self._cmd_seq = words["cmd_seq"]  # int64 views: one compare each per sample
        self._stop_seq = words["stop_seq"]
        self._abort_seq = words["abort_seq"]
        self._log_fault = words["log_fault"]
        self._emit = emit
        self.pacing = pacing  # (a property: also sets the flags the cycle tests)
        self.fs = float(sample_rate_hz)
        self.period_ns = round(1e9 / self.fs)
        self.pacer = Pacer(self.period_ns, spin_ns)
        self.supervisor = Supervisor(safety, self.fs, kernel=kernel)
        self.ramp = RampDown(safety, self.fs)
        self.settle = SettleWatch(safety, self.fs)  # the run ends with the table at rest
        #: a wake-up later than this is a stall [ns] (``[safety] max_late_periods``)
        self.max_late_ns = int(safety.max_late_periods) * self.period_ns
        self.on_log_fault = str(safety.on_log_fault)
        self.state = State.IDLE
        self.row = np.zeros(N_FIELDS)
        self.seen_seq = int(self._status["cmd_seq"])
        self.stop_seen = int(self._status["stop_seq"])
        self.abort_seen = int(self._status["abort_seq"])
        self.log_fault_seen = 0
        self._excuse_late = True   # the first wake-up, and the one after a command
        self._expected_ns = 0      # hardware pacing: when the next reading is due [ns]
        self.on_command: Callable[[], bool] | None = None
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
        # what the two per-sample kernels work on (bound once; the controller's at load)
        self._running_step = running_step if kernel == "numba" else running_step_reference
        self._finish_sample = finish_sample if kernel == "numba" else finish_sample_reference
        self._ring_rows = samples.rows
        self._ring_header = samples.header
        self._step_arrays: tuple = ()
        # scratch copies the pre-warm steps instead of the real state
        self.prewarm_ns = min(max(0, int(prewarm_ns)), self.period_ns // 2)
        self._shadow_arrays: tuple = ()
        self._shadow_row = np.zeros(N_FIELDS)
        self._shadow_rows = np.zeros((2, N_FIELDS))
        self._shadow_header = np.zeros_like(samples.header)
        self._shadow_words = scratch_words()
        # the compiled RUNNING cycle (nsbc_rt.rt.compiled_cycle): its state record
        self.compiled = bool(compiled) and kernel == "numba"
        self.chunk_cycles = max(1, round(CHUNK_S * self.fs))
        self._io: CompiledIo | None = None
        self._chunk_call: Callable | None = None
        self._chunk_args: tuple = ()
        self._loop = np.zeros(1, dtype=cc.CHUNK_DTYPE)
        self._timespec = np.zeros(2, dtype=np.int64)

    @property
    def pacing(self) -> Pacing:
        """What keeps time (settable between runs)."""
        return self._pacing

    @pacing.setter
    def pacing(self, pacing: Pacing) -> None:
        self._pacing = Pacing(pacing)
        self._paced = self._pacing is Pacing.REALTIME
        self._hardware = self._pacing is Pacing.HARDWARE
        self._closes = self._pacing is not Pacing.NONE

    # ------------------------------------------------------------------ set-up (not per sample)
    def warm_up(self, scratch: NsbcController | None) -> None:
        """Compile or load every kernel before the first paced cycle; changes nothing.

        ``scratch`` is a controller of the kind the runs will use (its state is
        stepped); None skips the running kernels.
        """
        arrays: tuple = ()
        if scratch is not None:
            scratch.step(0.0, 0.0, 0.0, 0.0)
            arrays = self._arrays_of(scratch)
            self._running_step(*arrays, np.zeros((3, 1)), 0, 0.0, 0.0, True, 0,
                               np.zeros_like(self.row))
        self._finish_sample(np.zeros((2, N_FIELDS)), np.zeros_like(self._ring_header),
                            np.zeros_like(self.row), scratch_words(), self.fs, 0, 0.0, 0.0,
                            0.0, 0, 0, 0, 0)
        io = self.driver.compiled_io() if self.compiled and scratch is not None else None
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
    def emit(self, kind: str, **fields: Any) -> None:
        """Send one event (state changes and faults only; allocates)."""
        fields.update(type=kind, sample=int(self.samples.write_count), run_id=self.run_id,
                      state=self.state.name, wall_time=time.time())
        self._emit(fields)

    def _set_state(self, state: State, **fields: Any) -> None:
        previous = self.state
        self.state = state
        self._status["state"] = int(state)
        self.pacer.strict = state == State.RAMP_DOWN  # the ramp holds against wall time
        self.emit("state", previous=previous.name, **fields)

    # ------------------------------------------------------------------ transitions
    def load(self, controller: NsbcController, reference: np.ndarray, **fields: Any) -> None:
        """LOAD: take ``controller`` and ``reference`` (float64[3, n], checked) for the next run.

        Raises IllegalTransitionError unless IDLE or LOADED.  Not per sample.
        """
        target = next_state(self.state, Command.LOAD)
        self.controller = controller
        self.reference = np.ascontiguousarray(reference, dtype=np.float64)
        self._step_arrays = self._arrays_of(controller)
        if self.kernel == "numba":  # the compiled overloads for these types, resolved once
            self._running_step = _entry_point(running_step, *self._step_arrays,
                                              self.reference, 0, 0.0, 0.0, True, 0, self.row)
            self._finish_sample = _entry_point(finish_sample, self._ring_rows,
                                               self._ring_header, self.row, self.words,
                                               self.fs, 0, 0.0, 0.0, 0.0, 0, 0, 0, 0)
        # the pre-warm's copies: the state arrays copied, the parameters shared
        self._shadow_arrays = tuple(a.copy() if i in _STATE_ARRAYS else a
                                    for i, a in enumerate(self._step_arrays))
        self.n_reference = int(self.reference.shape[1])
        self._status["total"] = self.n_reference
        self._set_state(target, samples=self.n_reference, **fields)

    def unload(self) -> None:
        """UNLOAD: forget the reference (an ARMED table is disarmed first)."""
        target = next_state(self.state, Command.UNLOAD)
        if self.state == State.ARMED:
            self.driver.deactivate()
        self.controller = None
        self.n_reference = 0
        self._set_state(target)

    def arm(self) -> None:
        """ARM: activate the driver (amplifier, watchdog, interlocks), then ARMED.

        Raises
        ------
        IllegalTransitionError
            Unless LOADED.
        DriverError
            If the driver refuses to activate; the state is unchanged.
        """
        target = next_state(self.state, Command.ARM)
        self.driver.activate()
        self._set_state(target)

    def disarm(self) -> None:
        """DISARM: deactivate the driver (at rest, zero drive), then LOADED."""
        target = next_state(self.state, Command.DISARM)
        self.driver.deactivate()
        self._set_state(target)

    def start(self, run_info: dict | None = None) -> None:
        """START: begin run ``run_info["run_id"]`` with this cycle's reading as sample 0.

        Real-time enough for the loop (no I/O but the driver's hook); resets the
        controller, the supervisor, the ring and the run's counters.
        """
        target = next_state(self.state, Command.START)
        self.run_info = dict(run_info or {})
        self.run_id = int(self.run_info.get("run_id", self.run_id + 1))
        self.controller.reset()
        self.supervisor.reset()
        self.k = 0
        self.fault_flags = 0
        self.samples.reset(self.run_id)
        status = self._status
        status["run_id"] = self.run_id
        status["sample"] = 0
        status["fault_flags"] = 0
        self.pacer.overruns = self.pacer.missed = 0
        self.driver.mark_run_start()  # this cycle's reading is the run's sample 0
        self._io = (self.driver.compiled_io()
                    if self.compiled and self.pacing is not Pacing.HARDWARE else None)
        if self._io is not None:
            self._chunk_args = self._chunk_arguments(self._io, self._step_arrays,
                                                     self.reference)
            self._chunk_call = self._bind_chunk()
        self.emit("run_start", sample_rate_hz=self.fs, samples_planned=self.n_reference,
                  **self.run_info)
        self._set_state(target)

    def clear(self) -> None:
        """CLEAR: leave FAULT for IDLE."""
        target = next_state(self.state, Command.CLEAR)
        self.fault_flags = 0
        self._status["fault_flags"] = 0
        self._set_state(target)

    # ------------------------------------------------------------------ the cycle
    def prewarm(self) -> None:
        """Run this cycle's kernels on scratch copies shortly before the deadline.

        Real-time: no allocation, no I/O; nothing observable changes (the
        driver's :meth:`~nsbc_rt.hardware.driver.Driver.prewarm`, then the
        controller and supervisor stepped on copies of their states, then a row
        pushed into a scratch ring).  The cycle after the deadline then starts
        with warm caches; docs/BENCHMARKS.md (c) measures what that is worth.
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
        if self._hardware:  # the sample is due when it arrives; late if long after the last
            now = time.monotonic_ns()
            self.pacer.deadline_ns = now
            if self._expected_ns:
                latency_ns = max(0, now - self._expected_ns)
            self._expected_ns = now + self.period_ns
        excused = self._excuse_late
        self._excuse_late = False
        if self._abort_seq[0] != self.abort_seen or self._stop_seq[0] != self.stop_seen:
            self.serve_halts()  # the priority channel: ahead of any command
            self._excuse_late = True
        if self._cmd_seq[0] != self.seen_seq and self.on_command is not None:
            self._excuse_late = True  # the next wake-up may be late by this command's work
            if self.on_command():
                self.pacer.start()  # commands outside a run may take milliseconds
                self._expected_ns = 0
                self._status["resyncs"] += 1
        if self._log_fault[0] != self.log_fault_seen:
            self._on_log_fault()
        if latency_ns > self.max_late_ns and self._closes and not excused:
            self._on_stall(latency_ns)
        # read after the commands: a START's mark_run_start may deliver the reading anew
        table_accel = measurement[MEAS_TABLE_ACCEL]
        table_disp = measurement[MEAS_TABLE_DISP]
        reading = measurement[MEAS_SAMPLE]
        new_reading = reading != self.last_reading
        self.last_reading = reading
        if int(measurement[MEAS_STATUS]) & STATUS_FATAL_MASK and self.running:
            self._on_driver_fault(int(measurement[MEAS_STATUS]))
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
            if not self.ramp.done:
                self.settle.reset()
            elif self.settle.update(table_disp):  # the drive rests: wait for the table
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
        self.row[_START] = start_ns * 1e-9
        self._finish_sample(self._ring_rows, self._ring_header, self.row, self.words, self.fs,
                            int(state), table_accel, table_disp, drive, latency_ns,
                            pacer.overruns, pacer.missed, self.k)
        self.row[_COMPUTE] = (time.monotonic_ns() - start_ns) * 1e-3

    def python_cycle(self, paced: bool, close: bool = True) -> None:
        """One sample through the Python cycle: pre-warm, wait, :meth:`cycle`, close.

        Real-time as :meth:`cycle` is.  Unpaced there is no pre-warm and no
        wait; ``close=False`` also leaves the pacer alone (nobody keeps time).
        """
        if paced and self.prewarm_ns:
            self.pacer.sleep_before(self.prewarm_ns)
            self.prewarm()
        if paced:
            latency = self.pacer.wait()
            self.cycle(latency, self.pacer.wake_ns)  # the cycle starts when the wait ends
        else:
            self.cycle(0, time.monotonic_ns())
        if close:
            self._close_cycle()

    def _close_cycle(self) -> None:
        """Advance the pacer; record the longest run of overruns.  Real-time."""
        pacer = self.pacer
        if pacer.finish_cycle() and pacer.consecutive_overruns >= 1:
            status = self._status
            status["max_consecutive_overruns"] = max(int(status["max_consecutive_overruns"]),
                                                     pacer.consecutive_overruns)

    def _chunk_arguments(self, io: CompiledIo, step_arrays: tuple, reference) -> tuple:
        """:func:`~nsbc_rt.rt.compiled_cycle.running_chunk`'s arguments after
        ``max_cycles, paced``: the same objects for a whole run.  Not per sample."""
        return (self._loop, io.advance, io.buffer, io.record, io.measurement, *step_arrays,
                reference, self.row, self._ring_rows, self._ring_header, self.words, self.fs,
                self._timespec)

    def _bind_chunk(self) -> Callable:
        """The compiled chunk for this run's argument types, resolved once.

        numba's dispatcher types every argument on every call; for the
        driver's kernel (a compiled function as an argument) that alone takes
        ~13 us hot and several times that cold, between two samples.  The
        types do not change during a run, so the overload is looked up here,
        at START, and its entry point is called directly; if there is none
        for these types (no warm-up), the dispatcher is used.  Not per sample.
        """
        return _entry_point(cc.running_chunk, 0, True, *self._chunk_args)

    def run_compiled_chunk(self, paced: bool) -> None:
        """Up to :attr:`chunk_cycles` RUNNING samples in compiled code, then what Python must do.

        ``paced=False`` runs them back to back and leaves the pacer alone.

        Real-time: the executor's state goes into and out of one preallocated
        record; the samples themselves run in
        :func:`~nsbc_rt.rt.compiled_cycle.running_chunk`.  A pending command, a
        fault, the reference's end and the driver's own Python work (its budget
        runs out) are handled here in the Python cycle, the same as without the
        compiled cycle.
        """
        io = self._io
        budget = min(self.chunk_cycles, io.budget(), self.n_reference - self.k)
        if budget <= 0 or self._excuse_late:  # the driver needs its Python side for this
            # sample, or a command was just handled (the Python cycle excuses its lateness)
            self.python_cycle(paced, close=paced)
            return
        pacer, s = self.pacer, self._loop[0]
        s["deadline_ns"] = pacer.deadline_ns
        s["period_ns"] = pacer.period_ns
        s["spin_ns"] = pacer.spin_ns
        s["cycles"] = pacer.cycles
        s["missed"] = pacer.missed
        s["overruns"] = pacer.overruns
        s["consecutive_overruns"] = pacer.consecutive_overruns
        s["k"] = self.k
        s["n_reference"] = self.n_reference
        s["driver_sample"] = io.sample()
        s["seen_seq"] = self.seen_seq
        s["stop_seen"] = self.stop_seen
        s["abort_seen"] = self.abort_seen
        s["log_fault_seen"] = self.log_fault_seen
        s["max_late_ns"] = self.max_late_ns
        s["last_reading"] = self.last_reading
        s["last_drive"] = self.last_drive
        s["prev_drive"] = self.prev_drive
        code, done = self._chunk_call(budget, paced, *self._chunk_args)
        pacer.deadline_ns = int(s["deadline_ns"])
        pacer.cycles = int(s["cycles"])
        pacer.missed = int(s["missed"])
        pacer.overruns = int(s["overruns"])
        pacer.consecutive_overruns = int(s["consecutive_overruns"])
        self.k = int(s["k"])
        self.last_reading = float(s["last_reading"])
        self.last_drive = float(s["last_drive"])
        self.prev_drive = float(s["prev_drive"])
        if done:
            io.commit(done, self.last_drive)
        if code == cc.CHUNK_WAITED:  # waited, not started: the Python cycle runs it
            self.cycle(int(s["latency_ns"]), int(s["start_ns"]))
            if paced:
                self._close_cycle()
        elif code == cc.CHUNK_TAIL:  # stepped: finish it here (ramp, write, push)
            drive = self._after_step(float(s["drive"]), int(s["flags"]))
            self._write_and_push(State.RUNNING, drive, float(s["table_accel"]),
                                 float(s["table_disp"]), int(s["latency_ns"]),
                                 int(s["start_ns"]))
            if paced:
                self._close_cycle()

    def run_once(self) -> None:
        """One scheduling step: a compiled stretch while RUNNING (if offered), else a cycle.

        Real-time as the cycle is.
        """
        if self._io is not None and self.state == State.RUNNING and not self._hardware:
            self.run_compiled_chunk(self._paced)
        else:
            self.python_cycle(self._paced, self._closes)

    def start_clock(self) -> None:
        """Anchor the pacer: the first deadline is one period from now."""
        self.pacer.start()

    @property
    def running(self) -> bool:
        """True while the drive may be non-zero (RUNNING or RAMP_DOWN)."""
        return self.state in (State.RUNNING, State.RAMP_DOWN)
