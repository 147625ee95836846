"""The simulated plant's per-sample I/O as one compiled, C-callable kernel.

:meth:`nsbc_rt.drivers.sim.backend.SimPlantDriver.compiled_io` offers
:func:`advance_io` to the executor, whose compiled RUNNING cycle
(:mod:`nsbc_rt.rt.compiled_cycle`) calls it through its address in place of
``write``: it records the sample as ``write`` does, then advances the plant (the kernel of
:func:`~nsbc_rt.drivers.sim.plant.advance_numba`, compiled into it).  Real-time: no allocation.
"""

from __future__ import annotations

import numpy as np
from numba import carray, cfunc, njit

from nsbc_rt.drivers.sim.layout import P_OFF_OUT
from nsbc_rt.drivers.sim.plant import advance_python
from nsbc_rt.rt.compiled_cycle import IO_SIGNATURE

#: the plant's step compiled into its caller (one function on the per-sample path)
_advance_inline = njit(inline="always", error_model="numpy")(advance_python)


@cfunc(IO_SIGNATURE, cache=True, nogil=True, error_model="numpy")
def advance_io(buffer, buffer_len, record, record_rows, record_cols, sample, drive):
    """What ``SimPlantDriver.write`` does, as the executor's compiled I/O (C-callable).

    Row ``sample`` of the recording receives the drive u[k] in column 0 and the
    report of sample k (measurement first, layout ``R_*``) after it, as
    ``write`` records it (a recording with fewer rows records nothing more);
    then the plant advances to (k + 1) T.  The new reading's noise is counted from
    the noise origin in the buffer (``XB_NOISE_BASE``), as in ``Plant.advance``; the
    noise block is refilled on the Python side, between compiled stretches (see
    ``Plant.compiled_budget``).  The arguments are the addresses and shapes of the
    plant's buffer and of the recording (float64, C order); see
    :data:`nsbc_rt.rt.compiled_cycle.IO_SIGNATURE`.  The recording and the plant's step
    are compiled into this one function.  Real-time: no allocation.
    """
    buf = carray(buffer, (buffer_len,), dtype=np.float64)
    if 0 <= sample < record_rows:
        rec = carray(record, (record_rows, record_cols), dtype=np.float64)
        out = int(buf[P_OFF_OUT])
        row = rec[sample]
        row[0] = drive
        for i in range(record_cols - 1):
            row[1 + i] = buf[out + i]
    _advance_inline(buf, sample, drive)
