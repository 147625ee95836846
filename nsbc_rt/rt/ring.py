"""Shared-memory rings from the hard loop to its consumers (telemetry, logger).

One producer (the hard loop) pushes one fixed-size row of float64 per sample
into :class:`SampleRing`; any number of consumers in other processes read
behind it, each with its own cursor, and never slow it down.  A consumer that
falls more than ``capacity`` samples behind loses the oldest ones and counts
them as dropped.  :class:`EventRing` carries rare, variable-size messages
(state changes, faults) the same way.

Both live in a file mapped with ``mmap`` (by default under ``/dev/shm``), so
any process that knows the path can attach; the creator unlinks it.  With no
path a ring lives in this process's memory only (offline runs of the
executor).  Layout of a sample ring file::

    int64 header[16]:  MAGIC, VERSION, capacity, n_fields, write_count, run_id, ...
    float64 rows[capacity, n_fields]

Row ``i`` (sample count ``i``) lives in slot ``i % capacity``; its field
``sample`` holds ``i``, so a reader can verify that a row was not overwritten
while it copied it.  ``write_count`` is stored after the row (x86-64 keeps
stores in order), so a reader never sees a count ahead of its row.
"""

from __future__ import annotations

import mmap
import os
from pathlib import Path

import numpy as np
from numba import njit

MAGIC_SAMPLES = 0x4E53424352494E47  # "NSBCRING"
MAGIC_EVENTS = 0x4E53424345564E54  # "NSBCEVNT"
VERSION = 1
HEADER_WORDS = 16
H_MAGIC, H_VERSION, H_CAPACITY, H_WIDTH, H_WRITE_COUNT, H_RUN_ID = range(6)

#: fields of one sample row, in order; telemetry and MCAP use these names
SAMPLE_FIELDS = (
    "sample",            # sample counter k since the start of the run [-]
    "time_s",            # k / fs [s]
    "state",             # daemon state code (see nsbc_rt.rt.states) [-]
    "reference_accel",   # r_acc [m/s^2]
    "reference_vel",     # r_vel [m/s]
    "reference_disp",    # r_disp [m]
    "table_accel",       # measured table acceleration [m/s^2]
    "table_disp",        # measured table displacement [m]
    "model_accel",       # linear-model acceleration y_bar [m/s^2]
    "sigma",             # nonlinear signal [m/s^2]
    "drive",             # drive written to the driver u [m]
    "u_r",               # feedforward part [m]
    "u_sigma",           # nonlinear-signal feedback part [m]
    "u_e",               # error feedback part [m]
    "wake_latency_us",   # wake-up time minus deadline [us]
    "compute_us",        # read -> step -> write -> push time of the previous sample [us]
    "fault_flags",       # supervisor flags of this sample (bit field) [-]
    "overruns",          # overruns counted so far in this run [-]
    "cycle_start_s",     # CLOCK_MONOTONIC when the sample's cycle started (after its wait) [s]
)
FIELD_INDEX = {name: i for i, name in enumerate(SAMPLE_FIELDS)}
N_FIELDS = len(SAMPLE_FIELDS)
F_SAMPLE = FIELD_INDEX["sample"]

DEFAULT_DIR = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path("/tmp")


def _map(path: Path | None, size: int, create: bool) -> tuple[mmap.mmap, int]:
    if path is None:  # anonymous: this process only
        return mmap.mmap(-1, size), size
    if create:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
        try:
            os.ftruncate(fd, size)
            mapping = mmap.mmap(fd, size)
        finally:
            os.close(fd)
    else:
        fd = os.open(path, os.O_RDWR)
        try:
            size = os.fstat(fd).st_size
            mapping = mmap.mmap(fd, size)
        finally:
            os.close(fd)
    return mapping, size


class _MappedRing:
    """Common part of the rings: the mapped file, its header and cleanup."""

    magic = 0

    def __init__(self, path: str | Path | None, capacity: int, width: int, dtype,
                 create: bool):
        if path is None and not create:
            raise ValueError("a ring in this process's memory must be created, not attached")
        self.path = None if path is None else Path(path)
        self.owner = create
        itemsize = np.dtype(dtype).itemsize
        size = 8 * HEADER_WORDS + capacity * width * itemsize
        self._mmap, size = _map(self.path, size, create)
        self._closed = False
        self.header = np.frombuffer(self._mmap, dtype=np.int64, count=HEADER_WORDS)
        if create:
            self.header[:] = 0
            self.header[H_MAGIC] = self.magic
            self.header[H_VERSION] = VERSION
            self.header[H_CAPACITY] = capacity
            self.header[H_WIDTH] = width
        elif self.header[H_MAGIC] != self.magic or self.header[H_VERSION] != VERSION:
            self.close()
            raise ValueError(f"{self.path} is not an nsbc-rt ring of version {VERSION}")
        self.capacity = int(self.header[H_CAPACITY])
        self.width = int(self.header[H_WIDTH])
        self.rows = np.frombuffer(self._mmap, dtype=dtype, offset=8 * HEADER_WORDS,
                                  count=self.capacity * self.width).reshape(
                                      self.capacity, self.width)

    @property
    def write_count(self) -> int:
        """Rows pushed since the ring was created (or reset)."""
        return int(self.header[H_WRITE_COUNT])

    @property
    def run_id(self) -> int:
        """Identifier of the run the producer is writing (set with :meth:`reset`)."""
        return int(self.header[H_RUN_ID])

    def reset(self, run_id: int) -> None:
        """Producer side, between runs: start counting from zero for ``run_id``."""
        self.header[H_WRITE_COUNT] = 0
        self.header[H_RUN_ID] = run_id

    def close(self) -> None:
        """Unmap (and, for the creator, unlink the file).  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.header = None  # drop the views before closing the map
        self.rows = None
        try:
            self._mmap.close()
        except BufferError:  # a caller still holds a view; the OS unmaps at exit
            pass
        if self.owner and self.path is not None:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@njit(cache=True, nogil=True)
def ring_push(rows: np.ndarray, header: np.ndarray, row: np.ndarray) -> None:
    """Append ``row`` to the ring (producer side).

    Real-time: no allocation, no system call; copies one row and then
    publishes the new write count.
    """
    count = header[H_WRITE_COUNT]
    slot = count % rows.shape[0]
    for i in range(row.shape[0]):
        rows[slot, i] = row[i]
    header[H_WRITE_COUNT] = count + 1


def ring_push_reference(rows: np.ndarray, header: np.ndarray, row: np.ndarray) -> None:
    """Plain-Python reference of :func:`ring_push`."""
    count = int(header[H_WRITE_COUNT])
    rows[count % rows.shape[0], :] = row
    header[H_WRITE_COUNT] = count + 1


class SampleRing(_MappedRing):
    """Ring of per-sample rows (:data:`SAMPLE_FIELDS`) in shared memory.

    Parameters
    ----------
    path
        File of the ring (e.g. ``/dev/shm/nsbc-rig1-samples``); None: in this
        process's memory only (``create`` must be True).
    capacity
        Rows held [samples]; choose several seconds of samples.
    create
        ``True`` in the producer (creates the file, fails if it exists);
        ``False`` in consumers (attaches).
    """

    magic = MAGIC_SAMPLES

    def __init__(self, path: str | Path | None, capacity: int = 0, *, create: bool = False):
        if create and capacity < 2:
            raise ValueError("a ring needs a capacity of at least 2 rows")
        super().__init__(path, capacity, N_FIELDS, np.float64, create)
        if self.width != N_FIELDS:
            self.close()
            raise ValueError(f"{self.path} holds rows of {self.width} fields, not {N_FIELDS}")

    def push(self, row: np.ndarray) -> None:
        """Append one row (producer).  Real-time: see :func:`ring_push`."""
        ring_push(self.rows, self.header, row)

    def read(self, cursor: int, max_rows: int | None = None) -> tuple[np.ndarray, int, int]:
        """Copy the rows from sample count ``cursor`` on (consumer).

        Returns
        -------
        rows, next_cursor, dropped
            A copy of the rows (oldest first, verified against overwrite), the
            cursor to pass next time, and the number of samples lost because
            the reader fell more than ``capacity`` behind.
        """
        end = self.write_count
        dropped = 0
        if end - cursor > self.capacity:
            dropped = end - cursor - self.capacity
            cursor = end - self.capacity
        if max_rows is not None:
            end = min(end, cursor + max_rows)
        if end <= cursor:
            return np.empty((0, self.width)), cursor, dropped
        slots = np.arange(cursor, end) % self.capacity
        block = self.rows[slots].copy()
        # rows overwritten while we copied carry a later sample number: drop them
        valid = block[:, F_SAMPLE] == np.arange(cursor, end)
        if not np.all(valid):
            first_good = int(np.argmax(valid)) if np.any(valid) else block.shape[0]
            dropped += first_good
            block = block[first_good:]
        return block, end, dropped


class EventRing(_MappedRing):
    """Ring of variable-size messages (bytes, e.g. UTF-8 JSON) in shared memory.

    Each slot holds an 8-byte length and up to ``slot_bytes - 8`` bytes.
    Pushing is for state changes and faults, not for the steady-state cycle.
    """

    magic = MAGIC_EVENTS

    def __init__(self, path: str | Path | None, capacity: int = 0, slot_bytes: int = 1024, *,
                 create: bool = False):
        super().__init__(path, capacity, slot_bytes, np.uint8, create)

    def push(self, message: bytes) -> None:
        """Append a message (producer); longer ones are truncated to the slot."""
        count = self.write_count
        slot = self.rows[count % self.capacity]
        payload = message[: self.width - 8]
        slot[:8] = np.frombuffer(len(payload).to_bytes(8, "little"), dtype=np.uint8)
        slot[8:8 + len(payload)] = np.frombuffer(payload, dtype=np.uint8)
        self.header[H_WRITE_COUNT] = count + 1

    def read(self, cursor: int) -> tuple[list[bytes], int, int]:
        """Messages from count ``cursor`` on: ``(messages, next_cursor, dropped)``."""
        end = self.write_count
        dropped = 0
        if end - cursor > self.capacity:
            dropped = end - cursor - self.capacity
            cursor = end - self.capacity
        messages = []
        for count in range(cursor, end):
            slot = self.rows[count % self.capacity]
            length = int.from_bytes(slot[:8].tobytes(), "little")
            messages.append(slot[8:8 + length].tobytes())
        return messages, end, dropped
