"""The executor's RUNNING cycle, and the wait before it, compiled: many samples per call.

With a driver whose per-sample I/O is itself a compiled kernel (the simulated
plant, :meth:`nsbc_rt.hardware.driver.Driver.compiled_io`), the executor can
leave the interpreter for whole stretches of a run.  :func:`running_chunk`
does, for up to ``max_cycles`` samples, exactly what
:meth:`~nsbc_rt.rt.executor.Executor.cycle` does in Python for a RUNNING
sample, and the pacing around it: sleep to the deadline (``clock_nanosleep``
TIMER_ABSTIME until ``spin_ns`` before it, then spin, and re-anchor after a
missed deadline, as :meth:`~nsbc_rt.rt.loop.Pacer.wait`), read, controller step and supervisor
(:func:`~nsbc_rt.rt.cycle.running_step`), write (the driver's kernel), push
(:func:`~nsbc_rt.rt.cycle.finish_sample`), and close the cycle as
:meth:`~nsbc_rt.rt.loop.Pacer.finish_cycle`.  No interpreter runs between the
wake-up and the push, so the cycle costs what its arithmetic costs, also with
the caches cold after a sleep (docs/BENCHMARKS.md (c)).

It hands back to Python, before doing anything Python must do, when:

* the current cycle has waited but must not start here (``CHUNK_WAITED``): a
  command, a stop or abort request, or a log fault is pending, the wake-up
  was a stall (more than ``max_late_ns`` late), or the driver's reading carries
  a fatal status bit; the executor runs the cycle in Python, which handles them
  first;
* the step tripped a fault or played the last reference sample
  (``CHUNK_TAIL``): the executor finishes that cycle (ramp start, write, push);
* ``max_cycles`` are done (``CHUNK_DONE``): the executor asks the driver for
  its next budget (the sim plant refills its noise block there, between
  samples) and goes on.

The executor's state that the chunk reads and updates travels in one record
of :data:`CHUNK_DTYPE` (named fields: the pacer's, the run's, and the
hand-back's), copied in and out once per call.

The driver's kernel is a C-callable function of signature :data:`IO_SIGNATURE`
(a numba ``cfunc``), called through its address: the chunk is compiled once
for that signature, whatever the driver, and cached like every other kernel;
a change to the driver's kernel never leaves a stale copy inside it.

Real-time: no allocation, no exceptions, no I/O but the driver's kernel and
the clock; the only system calls are ``clock_gettime`` and
``clock_nanosleep``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

from nsbc_rt.hardware.driver import (
    MEAS_SAMPLE,
    MEAS_STATUS,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    STATUS_FATAL_MASK,
)
from nsbc_rt.rt.cycle import finish_sample, running_step
from nsbc_rt.rt.ring import FIELD_INDEX
from nsbc_rt.rt.states import State

# libc's clock, called by symbol name (so the compiled code can be cached)
_clock_gettime = types.ExternalFunction("clock_gettime",
                                        types.int32(types.int32, types.voidptr))
_clock_nanosleep = types.ExternalFunction(
    "clock_nanosleep", types.int32(types.int32, types.int32, types.voidptr, types.voidptr))
_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_EINTR = 4

#: the record the chunk works on (shape (1,) array of it): pacer, run, hand-back
CHUNK_DTYPE = np.dtype([
    # the pacer (nsbc_rt.rt.loop.Pacer's fields) [ns] and counts [-]
    ("deadline_ns", np.int64), ("period_ns", np.int64), ("spin_ns", np.int64),
    ("cycles", np.int64), ("missed", np.int64), ("overruns", np.int64),
    ("consecutive_overruns", np.int64),
    # the run: reference sample k, its length, the driver's sample, the command handled
    ("k", np.int64), ("n_reference", np.int64), ("driver_sample", np.int64),
    ("seen_seq", np.int64),
    # the priority channel and the log fault as last handled; a stall's lateness [ns]
    ("stop_seen", np.int64), ("abort_seen", np.int64), ("log_fault_seen", np.int64),
    ("max_late_ns", np.int64),
    # the last reading's counter, the last and previous drive [m]
    ("last_reading", np.float64), ("last_drive", np.float64), ("prev_drive", np.float64),
    # hand-back: the current cycle's latency and start [ns]; for a tail, its
    # measurement [m/s^2, m], drive [m] and flags
    ("latency_ns", np.int64), ("start_ns", np.int64), ("table_accel", np.float64),
    ("table_disp", np.float64), ("drive", np.float64), ("flags", np.int64),
], align=True)

#: the driver's compiled I/O: ``advance(buffer, buffer_len, record, record_rows,
#: record_cols, sample, drive_m)`` over float64 C arrays (see
#: :class:`nsbc_rt.hardware.driver.CompiledIo`)
IO_SIGNATURE = types.void(types.voidptr, types.int64, types.voidptr, types.int64, types.int64,
                          types.int64, types.float64)

CHUNK_DONE, CHUNK_WAITED, CHUNK_TAIL = 0, 1, 2
_RUNNING = int(State.RUNNING)
_COMPUTE = FIELD_INDEX["compute_us"]
_START = FIELD_INDEX["cycle_start_s"]


@intrinsic
def address_of(typingctx, array):
    """The address of a C-contiguous array's first element, as ``void*`` (no copy)."""
    def codegen(context, builder, signature, args):
        view = context.make_array(signature.args[0])(context, builder, args[0])
        return builder.bitcast(view.data, context.get_value_type(types.voidptr))
    return types.voidptr(array), codegen


def call_io(io, sample: int, drive_m: float) -> None:
    """Call a driver's compiled I/O kernel from Python (tests; not real-time)."""
    buffer, record = io.buffer, io.record
    io.advance.ctypes(buffer.ctypes.data, buffer.shape[0], record.ctypes.data,
                      record.shape[0], record.shape[1], int(sample), float(drive_m))


@njit(cache=True, nogil=True)
def monotonic_ns(timespec: np.ndarray) -> int:
    """CLOCK_MONOTONIC [ns] (the clock of ``time.monotonic_ns``).

    Real-time: one ``clock_gettime``; ``timespec`` is int64[2] scratch.
    """
    _clock_gettime(_CLOCK_MONOTONIC, timespec.ctypes.data)
    return timespec[0] * 1_000_000_000 + timespec[1]


@njit(cache=True, nogil=True)
def _sleep_until(timespec: np.ndarray, target_ns: int) -> None:
    timespec[0] = target_ns // 1_000_000_000
    timespec[1] = target_ns % 1_000_000_000
    while _clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, timespec.ctypes.data,
                           timespec.ctypes.data) == _EINTR:
        pass  # a signal woke us early: sleep on to the same deadline


@njit(cache=True, nogil=True)
def running_chunk(max_cycles, paced, loop, advance, io_buffer, io_record, measurement,
                  sos, zi, sections, gains, drive_history, history_pos, out,
                  supervisor_state, limits, reference, row, ring_rows, ring_header, words,
                  sample_rate_hz, timespec):
    """Run up to ``max_cycles`` RUNNING samples; return (code, complete cycles).

    Real-time: see the module docstring.  ``code`` is ``CHUNK_DONE``,
    ``CHUNK_WAITED`` or ``CHUNK_TAIL``; on a hand-back the record holds the
    current cycle's latency and start time (and, for a tail, its measurement,
    drive and flags), and the cycle is not counted as done.

    Parameters
    ----------
    max_cycles
        Most samples to run [-].
    paced
        False: do not sleep nor close cycles on the pacer (offline runs and
        tests run a chunk as fast as it goes).
    loop
        The executor's state, a shape (1,) array of :data:`CHUNK_DTYPE`,
        updated in place.
    advance, io_buffer, io_record, measurement
        The driver's kernel (:data:`IO_SIGNATURE`), its buffer and recording
        (float64, C order), and its measurement array (``MEAS_*``), which
        ``advance`` refreshes.
    sos ... limits
        The arrays of :func:`~nsbc_rt.rt.cycle.running_step`.
    reference
        float64[3, n] reference acceleration, velocity, displacement.
    row, ring_rows, ring_header, words, sample_rate_hz
        As for :func:`~nsbc_rt.rt.cycle.finish_sample`.
    timespec
        int64[2] scratch for the clock calls.
    """
    s = loop[0]
    status = words[0]
    buffer_address = address_of(io_buffer)
    buffer_len = io_buffer.shape[0]
    record_address = address_of(io_record)
    record_rows = io_record.shape[0]
    record_cols = io_record.shape[1]
    period = s.period_ns
    spin = s.spin_ns
    running = np.int64(_RUNNING)  # not a literal: finish_sample keeps its one signature
    for done in range(max_cycles):
        deadline = s.deadline_ns
        now = monotonic_ns(timespec)
        latency = 0
        if paced:  # Pacer.wait
            if now < deadline - spin:
                _sleep_until(timespec, deadline - spin)
                now = monotonic_ns(timespec)
            while now < deadline:
                now = monotonic_ns(timespec)
            latency = now - deadline
            if latency > period // 2:  # no catch-up: the next deadline is a period from now
                s.missed += 1
                deadline = now
                s.deadline_ns = now
        start = now
        s.latency_ns = latency
        s.start_ns = start
        if (status.cmd_seq != s.seen_seq or status.abort_seq != s.abort_seen
                or status.stop_seq != s.stop_seen or status.log_fault != s.log_fault_seen
                or latency > s.max_late_ns
                or int(measurement[MEAS_STATUS]) & STATUS_FATAL_MASK != 0):
            return CHUNK_WAITED, done
        table_accel = measurement[MEAS_TABLE_ACCEL]
        table_disp = measurement[MEAS_TABLE_DISP]
        reading = measurement[MEAS_SAMPLE]
        new_reading = reading != s.last_reading
        s.last_reading = reading
        k = s.k
        drive, flags = running_step(sos, zi, sections, gains, drive_history, history_pos, out,
                                    supervisor_state, limits, reference, k, table_accel,
                                    table_disp, new_reading, s.consecutive_overruns, row)
        if flags != 0 or k + 1 >= s.n_reference:
            s.table_accel = table_accel
            s.table_disp = table_disp
            s.drive = drive
            s.flags = flags
            return CHUNK_TAIL, done
        s.k = k + 1
        advance(buffer_address, buffer_len, record_address, record_rows, record_cols,
                s.driver_sample, drive)  # driver.write
        s.driver_sample += 1
        s.prev_drive = s.last_drive
        s.last_drive = drive
        row[_START] = start * 1e-9
        finish_sample(ring_rows, ring_header, row, words, sample_rate_hz, running,
                      table_accel, table_disp, drive, latency, s.overruns, s.missed, k + 1)
        now = monotonic_ns(timespec)
        row[_COMPUTE] = (now - start) * 1e-3
        if paced:  # Pacer.finish_cycle (unpaced, nobody keeps time)
            s.cycles += 1
            s.deadline_ns = deadline + period
            if now > deadline + period:
                s.overruns += 1
                s.consecutive_overruns += 1
                if s.consecutive_overruns > status.max_consecutive_overruns:
                    status.max_consecutive_overruns = s.consecutive_overruns
            else:
                s.consecutive_overruns = 0
    return CHUNK_DONE, max_cycles
