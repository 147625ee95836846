"""The RUNNING cycle, and the wait before it, compiled: many samples per call.

With a driver whose per-sample I/O is itself a compiled kernel (the simulated
plant, :meth:`nsbc_rt.hardware.driver.Driver.compiled_io`), the hard loop can leave the
interpreter for whole stretches of a run.  :func:`running_chunk` then does,
for up to ``max_cycles`` samples, exactly what
:meth:`~nsbc_rt.service.hardloop.HardLoop.run` and ``cycle`` do in Python for
a RUNNING sample: sleep to the deadline (``clock_nanosleep`` TIMER_ABSTIME
until ``spin_ns`` before it, then spin), read, controller step and supervisor
(:func:`~nsbc_rt.rt.cycle.running_step`), write (the driver's kernel), push
(:func:`~nsbc_rt.rt.cycle.finish_sample`) and close the cycle like
:meth:`~nsbc_rt.rt.loop.Pacer.finish_cycle`.  No interpreter runs between
the wake-up and the push, so the cycle costs what its arithmetic costs, also
with the caches cold after a sleep (docs/BENCHMARKS.md (c), session 4).

It hands back to Python, before doing anything Python must do, when:

* a command is pending (``CHUNK_COMMAND``): the current cycle has waited but
  not started; Python runs it (``HardLoop.cycle``), command first;
* the step tripped a fault or played the last reference sample
  (``CHUNK_TAIL``): Python finishes that cycle (ramp start, write, push);
* ``max_cycles`` are done (``CHUNK_DONE``): Python checks signals, asks the
  driver for its next budget (the sim plant refills its noise block there,
  between samples) and goes on.

The state that Python keeps in attributes travels in three small arrays, laid
out by the ``P_*``, ``I_*`` and ``F_*`` constants, copied in and out once per
call (:class:`~nsbc_rt.service.hardloop.HardLoop` does that).

Real-time: no allocation, no exceptions, no I/O but the driver's kernel and
the clock; the only system calls are ``clock_gettime`` and
``clock_nanosleep``.

``running_chunk`` takes the driver's kernel as an argument, and numba does not
cache a function specialised on another compiled function: each hard-loop
process compiles it once in ``HardLoop.warm_up`` (about 2 s on this VM),
before it reports ready.  The kernels it calls are cached as usual.
"""

from __future__ import annotations

import numpy as np
from numba import njit, types

from nsbc_rt.hardware.driver import MEAS_SAMPLE, MEAS_TABLE_ACCEL, MEAS_TABLE_DISP
from nsbc_rt.rt.control_block import C_CMD_SEQ, C_MAX_CONSECUTIVE_OVERRUNS
from nsbc_rt.rt.cycle import finish_sample, running_step
from nsbc_rt.rt.ring import FIELD_INDEX

# libc's clock, called by symbol name (so the compiled code can be cached)
_clock_gettime = types.ExternalFunction("clock_gettime",
                                        types.int32(types.int32, types.voidptr))
_clock_nanosleep = types.ExternalFunction(
    "clock_nanosleep", types.int32(types.int32, types.int32, types.voidptr, types.voidptr))
_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1
_EINTR = 4

#: pacer array (int64): the :class:`~nsbc_rt.rt.loop.Pacer`'s fields
P_DEADLINE, P_PERIOD, P_SPIN, P_CYCLES, P_MISSED, P_OVERRUNS, P_CONSECUTIVE = range(7)
PACER_SIZE = 7
#: integer loop state (int64): reference sample k, reference length, driver sample,
#: the command sequence number the loop has handled
I_K, I_N_REFERENCE, I_DRIVER_SAMPLE, I_SEEN_SEQ = range(4)
INT_STATE_SIZE = 4
#: float loop state (float64): last reading's counter, last and previous drive [m]
F_LAST_READING, F_LAST_DRIVE, F_PREV_DRIVE = range(3)
FLOAT_STATE_SIZE = 3
#: result array (float64) of a hand-back: latency [ns], start [ns], table accel
#: [m/s^2], table disp [m], drive [m], flags
R_LATENCY, R_START, R_TABLE_ACCEL, R_TABLE_DISP, R_DRIVE, R_FLAGS = range(6)
RESULT_SIZE = 6

CHUNK_DONE, CHUNK_COMMAND, CHUNK_TAIL = 0, 1, 2
_RUNNING = 3  # nsbc_rt.rt.states.State.RUNNING
_COMPUTE = FIELD_INDEX["compute_us"]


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
def running_chunk(max_cycles, paced, pacer, advance, io_buffer, io_record, measurement,
                  sos, zi, sections, gains, drive_history, history_pos, out,
                  supervisor_state, limits, reference, int_state, float_state, row,
                  ring_rows, ring_header, words, sample_rate_hz, result, timespec):
    """Run up to ``max_cycles`` RUNNING samples; return (code, complete cycles).

    Real-time: see the module docstring.  ``code`` is ``CHUNK_DONE``,
    ``CHUNK_COMMAND`` or ``CHUNK_TAIL``; on a hand-back ``result`` holds
    the current cycle's latency and start time (and, for a tail, its
    measurement, drive and flags), and the cycle is not counted as done.

    Parameters
    ----------
    max_cycles
        Most samples to run [-].
    paced
        False: do not sleep nor close cycles on the pacer (tests run a chunk as
        fast as it goes, as they call ``HardLoop.cycle`` directly).
    pacer, int_state, float_state
        The loop's state (layouts ``P_*``, ``I_*``, ``F_*``), updated in place.
    advance, io_buffer, measurement
        The driver's kernel ``advance(io_buffer, sample, drive)``, its buffer
        and its measurement array (``MEAS_*``), which ``advance`` refreshes.
    sos ... limits
        The arrays of :func:`~nsbc_rt.rt.cycle.running_step`.
    reference
        float64[3, n] reference acceleration, velocity, displacement.
    row, ring_rows, ring_header, words, sample_rate_hz
        As for :func:`~nsbc_rt.rt.cycle.finish_sample`.
    result
        float64[RESULT_SIZE], filled on a hand-back.
    timespec
        int64[2] scratch for the clock calls.
    """
    period = pacer[P_PERIOD]
    spin = pacer[P_SPIN]
    running = np.int64(_RUNNING)  # not a literal: finish_sample keeps its one signature
    for done in range(max_cycles):
        deadline = pacer[P_DEADLINE]
        now = monotonic_ns(timespec)
        latency = 0
        if paced:  # Pacer.wait
            if now < deadline - spin:
                _sleep_until(timespec, deadline - spin)
                now = monotonic_ns(timespec)
            while now < deadline:
                now = monotonic_ns(timespec)
            latency = now - deadline
            if latency > period // 2:
                pacer[P_MISSED] += 1
        start = now
        result[R_LATENCY] = latency
        result[R_START] = start
        if words[C_CMD_SEQ] != int_state[I_SEEN_SEQ]:
            return CHUNK_COMMAND, done
        table_accel = measurement[MEAS_TABLE_ACCEL]
        table_disp = measurement[MEAS_TABLE_DISP]
        reading = measurement[MEAS_SAMPLE]
        new_reading = reading != float_state[F_LAST_READING]
        float_state[F_LAST_READING] = reading
        k = int_state[I_K]
        drive, flags = running_step(sos, zi, sections, gains, drive_history, history_pos, out,
                                    supervisor_state, limits, reference, k, table_accel,
                                    table_disp, new_reading, pacer[P_CONSECUTIVE], row)
        if flags != 0 or k + 1 >= int_state[I_N_REFERENCE]:
            result[R_TABLE_ACCEL] = table_accel
            result[R_TABLE_DISP] = table_disp
            result[R_DRIVE] = drive
            result[R_FLAGS] = flags
            return CHUNK_TAIL, done
        int_state[I_K] = k + 1
        advance(io_buffer, io_record, int_state[I_DRIVER_SAMPLE], drive)  # driver.write
        int_state[I_DRIVER_SAMPLE] += 1
        float_state[F_PREV_DRIVE] = float_state[F_LAST_DRIVE]
        float_state[F_LAST_DRIVE] = drive
        finish_sample(ring_rows, ring_header, row, words, sample_rate_hz, running,
                      table_accel, table_disp, drive, latency, pacer[P_OVERRUNS],
                      pacer[P_MISSED], k + 1)
        now = monotonic_ns(timespec)
        row[_COMPUTE] = (now - start) * 1e-3
        if paced:  # Pacer.finish_cycle (unpaced, nobody keeps time)
            pacer[P_CYCLES] += 1
            pacer[P_DEADLINE] = deadline + period
            if now > deadline + period:
                pacer[P_OVERRUNS] += 1
                pacer[P_CONSECUTIVE] += 1
                if pacer[P_CONSECUTIVE] > words[C_MAX_CONSECUTIVE_OVERRUNS]:
                    words[C_MAX_CONSECUTIVE_OVERRUNS] = pacer[P_CONSECUTIVE]
            else:
                pacer[P_CONSECUTIVE] = 0
    return CHUNK_DONE, max_cycles
