"""The executor's per-sample work as two compiled kernels around the driver's write.

A RUNNING sample of :class:`~nsbc_rt.rt.executor.Executor` is::

    drive, flags = running_step(...)   # controller step + supervisor + row fields
    driver.write(drive)
    finish_sample(...)                 # common row fields + ring push + status record

Both are real-time: no allocation, no I/O, no exceptions.  Each has a
plain-Python reference (same arithmetic, same order) that the tests compare
with it.  The controller and the supervisor inside are the very kernels of
:mod:`nsbc_rt.rt.controller` and :mod:`nsbc_rt.rt.supervisor`, and the push is
:func:`nsbc_rt.rt.ring.ring_push`.  Two kernels rather than thirty Python
operations matter because after every sleep the interpreter runs with cold
caches (docs/BENCHMARKS.md (c)).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from nsbc_rt.rt.controller import (
    OUT_MODEL_ACCEL,
    OUT_SIGMA,
    OUT_U_E,
    OUT_U_R,
    OUT_U_SIGMA,
    nsbc_step,
    nsbc_step_reference,
)
from nsbc_rt.rt.ring import FIELD_INDEX, H_WRITE_COUNT, ring_push, ring_push_reference
from nsbc_rt.rt.supervisor import supervise, supervise_reference

# row fields (module constants: numba compiles them in)
_SAMPLE = FIELD_INDEX["sample"]
_TIME = FIELD_INDEX["time_s"]
_STATE = FIELD_INDEX["state"]
_REF_ACC = FIELD_INDEX["reference_accel"]
_REF_VEL = FIELD_INDEX["reference_vel"]
_REF_DISP = FIELD_INDEX["reference_disp"]
_TABLE_ACC = FIELD_INDEX["table_accel"]
_TABLE_DISP = FIELD_INDEX["table_disp"]
_MODEL_ACC = FIELD_INDEX["model_accel"]
_SIGMA = FIELD_INDEX["sigma"]
_DRIVE = FIELD_INDEX["drive"]
_U_R = FIELD_INDEX["u_r"]
_U_SIGMA = FIELD_INDEX["u_sigma"]
_U_E = FIELD_INDEX["u_e"]
_LATENCY = FIELD_INDEX["wake_latency_us"]
_FLAGS = FIELD_INDEX["fault_flags"]
_OVERRUNS = FIELD_INDEX["overruns"]


@njit(cache=True, nogil=True)
def running_step(sos: np.ndarray, zi: np.ndarray, sections: np.ndarray, gains: np.ndarray,
                 drive_history: np.ndarray, history_pos: np.ndarray, out: np.ndarray,
                 supervisor_state: np.ndarray, limits: np.ndarray, reference: np.ndarray,
                 k: int, table_accel: float, table_disp: float, new_reading: bool,
                 overrun: int, row: np.ndarray) -> tuple[float, int]:
    """One RUNNING sample: NSBC step (eq 11, 14-15), safety checks, row fields.

    Real-time: no allocation, no I/O, no exceptions; updates the controller's
    and the supervisor's states, ``out`` and ``row`` in place.

    Parameters
    ----------
    sos, zi, sections, gains, drive_history, history_pos, out
        The controller's arrays (see :func:`nsbc_rt.rt.controller.nsbc_step`).
    supervisor_state, limits
        The supervisor's arrays (see :func:`nsbc_rt.rt.supervisor.supervise`).
    reference
        float64[3, n]: reference acceleration [m/s^2], velocity [m/s] and
        displacement [m] at the loop rate.
    k
        Reference sample of this cycle [-], ``0 <= k < n``.
    table_accel, table_disp
        This sample's measured table acceleration [m/s^2] and displacement [m].
    new_reading
        False if the driver delivered no new measurement (sensor timeout check).
    overrun
        Consecutive overruns of the pacer so far [-].
    row
        float64[N_FIELDS] ring row; receives the reference, controller and
        flag fields (:func:`finish_sample` fills the rest).

    Returns
    -------
    drive, flags
        The drive u [m] (not yet written) and its ``FAULT_*`` bit field.
    """
    r_acc = reference[0, k]
    r_vel = reference[1, k]
    r_disp = reference[2, k]
    drive = nsbc_step(sos, zi, sections, gains, drive_history, history_pos, out,
                      r_acc, r_vel, r_disp, table_accel)
    flags = supervise(supervisor_state, limits, table_accel, table_disp, drive,
                      out[OUT_SIGMA], r_acc, new_reading, overrun)
    row[_REF_ACC] = r_acc
    row[_REF_VEL] = r_vel
    row[_REF_DISP] = r_disp
    row[_MODEL_ACC] = out[OUT_MODEL_ACCEL]
    row[_SIGMA] = out[OUT_SIGMA]
    row[_U_R] = out[OUT_U_R]
    row[_U_SIGMA] = out[OUT_U_SIGMA]
    row[_U_E] = out[OUT_U_E]
    row[_FLAGS] = flags
    return drive, flags


@njit(cache=True, nogil=True)
def finish_sample(rows: np.ndarray, header: np.ndarray, row: np.ndarray, words: np.ndarray,
                  sample_rate_hz: float, state: int, table_accel: float, table_disp: float,
                  drive: float, latency_ns: int, overruns: int, missed: int,
                  reference_sample: int) -> int:
    """Fill the fields every sample has, push the row, publish the counters.

    Real-time: no allocation, no system call; the write count is stored after
    the row (see :func:`nsbc_rt.rt.ring.ring_push`).

    Parameters
    ----------
    rows, header
        The sample ring's rows and header.
    row
        float64[N_FIELDS]: this sample's row, state-specific fields already set.
    words
        The control block's status record, shape (1,)
        (:data:`nsbc_rt.rt.control_block.CONTROL_DTYPE`).
    sample_rate_hz
        fs [Hz].
    state
        State this sample was computed in (``State`` code) [-].
    table_accel, table_disp, drive
        Measured table acceleration [m/s^2], displacement [m], written drive [m].
    latency_ns
        Wake-up latency of this cycle [ns].
    overruns, missed
        The pacer's overrun and missed-deadline counts of this run [-].
    reference_sample
        Reference samples played so far in this run [-] (the progress).

    Returns
    -------
    int
        The sample count of the pushed row.
    """
    count = header[H_WRITE_COUNT]
    row[_SAMPLE] = count
    row[_TIME] = count / sample_rate_hz
    row[_STATE] = state
    row[_TABLE_ACC] = table_accel
    row[_TABLE_DISP] = table_disp
    row[_DRIVE] = drive
    row[_LATENCY] = latency_ns * 1e-3
    row[_OVERRUNS] = overruns
    ring_push(rows, header, row)
    status = words[0]
    status.sample = reference_sample
    status.heartbeat += 1
    status.overruns = overruns
    status.missed = missed
    return count


# --------------------------------------------------------------------------- references
def running_step_reference(sos: np.ndarray, zi: np.ndarray, sections: np.ndarray,
                           gains: np.ndarray, drive_history: np.ndarray,
                           history_pos: np.ndarray, out: np.ndarray,
                           supervisor_state: np.ndarray, limits: np.ndarray,
                           reference: np.ndarray, k: int, table_accel: float,
                           table_disp: float, new_reading: bool, overrun: int,
                           row: np.ndarray) -> tuple[float, int]:
    """Plain-Python reference of :func:`running_step` (same order of operations)."""
    r_acc, r_vel, r_disp = (float(reference[i, k]) for i in range(3))
    drive = nsbc_step_reference(sos, zi, sections, gains, drive_history, history_pos, out,
                                r_acc, r_vel, r_disp, table_accel)
    flags = supervise_reference(supervisor_state, limits, table_accel, table_disp, drive,
                                float(out[OUT_SIGMA]), r_acc, new_reading, overrun)
    for field, value in ((_REF_ACC, r_acc), (_REF_VEL, r_vel), (_REF_DISP, r_disp),
                         (_MODEL_ACC, out[OUT_MODEL_ACCEL]), (_SIGMA, out[OUT_SIGMA]),
                         (_U_R, out[OUT_U_R]), (_U_SIGMA, out[OUT_U_SIGMA]),
                         (_U_E, out[OUT_U_E]), (_FLAGS, flags)):
        row[field] = value
    return drive, flags


def finish_sample_reference(rows: np.ndarray, header: np.ndarray, row: np.ndarray,
                            words: np.ndarray, sample_rate_hz: float, state: int,
                            table_accel: float, table_disp: float, drive: float,
                            latency_ns: int, overruns: int, missed: int,
                            reference_sample: int) -> int:
    """Plain-Python reference of :func:`finish_sample`."""
    count = int(header[H_WRITE_COUNT])
    for field, value in ((_SAMPLE, count), (_TIME, count / sample_rate_hz), (_STATE, state),
                         (_TABLE_ACC, table_accel), (_TABLE_DISP, table_disp),
                         (_DRIVE, drive), (_LATENCY, latency_ns * 1e-3),
                         (_OVERRUNS, overruns)):
        row[field] = value
    ring_push_reference(rows, header, row)
    status = words[0]
    status["sample"] = reference_sample
    status["heartbeat"] += 1
    status["overruns"] = overruns
    status["missed"] = missed
    return count
