"""The simulated plant's per-sample I/O as one compiled, C-callable kernel.

:meth:`nsbc_rt.drivers.sim.backend.SimPlantDriver.compiled_io` offers
:func:`advance_io` to the executor, whose compiled RUNNING cycle
(:mod:`nsbc_rt.rt.compiled_cycle`) calls it through its address in place of
``write``: it records the sample as ``write`` does, then advances the plant
(:func:`~nsbc_rt.drivers.sim.plant.advance_numba`).  Real-time: no allocation.
"""

from __future__ import annotations

import numpy as np
from numba import carray, cfunc, njit

from nsbc_rt.drivers.sim.layout import P_OFF_OUT
from nsbc_rt.drivers.sim.plant import advance_numba
from nsbc_rt.rt.compiled_cycle import IO_SIGNATURE


@njit(cache=True, nogil=True, error_model="numpy")
def advance_recording_numba(buf: np.ndarray, record: np.ndarray, sample: int,
                            drive: float) -> None:
    """:func:`advance_numba`, after storing sample ``sample`` in ``record`` if it has its row.

    Row ``sample`` of ``record`` receives the drive u[k] in column 0 and the
    report of sample k (measurement first, layout ``R_*``) after it, exactly
    as ``SimPlantDriver.write`` records it; a record with fewer rows records
    nothing more.  Real-time: no allocation.
    """
    if 0 <= sample < record.shape[0]:
        out = int(buf[P_OFF_OUT])
        row = record[sample]
        row[0] = drive
        for i in range(record.shape[1] - 1):
            row[1 + i] = buf[out + i]
    advance_numba(buf, sample, drive)


@cfunc(IO_SIGNATURE, cache=True, nogil=True, error_model="numpy")
def advance_io(buffer, buffer_len, record, record_rows, record_cols, sample, drive):
    """:func:`advance_recording_numba` as the executor's compiled I/O (C-callable).

    The arguments are the addresses and shapes of the plant's buffer and of the
    driver's recording (float64, C order); see
    :data:`nsbc_rt.rt.compiled_cycle.IO_SIGNATURE`.  Real-time: no allocation.
    """
    advance_recording_numba(carray(buffer, (buffer_len,), dtype=np.float64),
                            carray(record, (record_rows, record_cols), dtype=np.float64),
                            sample, drive)
