"""The control block's priority channel without numpy: ``nsbc-rt estop`` bumps ``abort_seq``.

:class:`~nsbc_rt.rt.control_block.ControlBlock` maps its record as a numpy
structured array, and importing numpy costs a fresh process a tenth of a second
or more (much more on a loaded rig PC with a cold page cache).  An emergency stop
should not wait for that, so :class:`HaltChannel` maps the same file and reads
and writes its int64 fields with :mod:`struct` at ``8 * index``: the layout
:data:`~nsbc_rt.rt.control_block.CONTROL_DTYPE` declares.

The layout is :mod:`nsbc_rt.rt.control_layout`'s, the same module the
control block takes its fields from.  Not real-time.
"""

from __future__ import annotations

import mmap
import os
import struct
import time
from pathlib import Path

from nsbc_rt.errors import NsbcError
from nsbc_rt.rt.control_layout import (  # noqa: F401 - control_block_path re-exported
    CONTROL_FIELDS,
    MAGIC,
    OFFSETS,
    RECORD_BYTES,
    VERSION,
    control_block_path,
)

_INT64 = struct.Struct("<q")


class NoControlBlockError(NsbcError, FileNotFoundError):
    """The rig has no control block (no daemon is running for it)."""


class ControlBlockAccessError(NsbcError, PermissionError):
    """The control block is not writable by this user (it is 0600, the daemon's)."""


class NotAControlBlockError(NsbcError, ValueError):
    """The file is not an nsbc-rt control block of this version."""


class HaltChannel:
    """The priority channel of an existing control block (attach only).

    Parameters
    ----------
    path
        File of the block (``<shm_dir>/nsbc-<rig>-control``).

    Raises
    ------
    NoControlBlockError
        If there is no such file.
    ControlBlockAccessError
        If this user may not open it for writing.
    NotAControlBlockError
        If it is too short or its magic or version differ.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            fd = os.open(self.path, os.O_RDWR)
        except FileNotFoundError:
            raise NoControlBlockError(f"no control block at {self.path}") from None
        except PermissionError:
            raise ControlBlockAccessError(f"permission denied on {self.path}") from None
        try:
            if os.fstat(fd).st_size < RECORD_BYTES:
                raise NotAControlBlockError(f"{self.path} is not an nsbc-rt control block")
            self._mmap = mmap.mmap(fd, RECORD_BYTES)
        finally:
            os.close(fd)
        if self.get("magic") != MAGIC or self.get("version") != VERSION:
            self.close()
            raise NotAControlBlockError(f"{self.path} is not an nsbc-rt control block of "
                                        f"version {VERSION}")

    def get(self, field: str) -> int:
        """One int64 field of the record (a name of :data:`CONTROL_FIELDS`)."""
        return _INT64.unpack_from(self._mmap, OFFSETS[field])[0]

    def request_halt(self, abort: bool = True) -> int:
        """Bump ``abort_seq`` (or ``stop_seq``); return the new sequence number.

        The same request as
        :meth:`~nsbc_rt.rt.control_block.ControlBlock.request_halt`: one
        aligned 8-byte store, which the hard loop compares with what it served
        every cycle, ahead of the command mailbox.
        """
        field = "abort_seq" if abort else "stop_seq"
        seq = self.get(field) + 1
        _INT64.pack_into(self._mmap, OFFSETS[field], seq)
        return seq

    def halt_served(self, seq: int, abort: bool = True) -> bool:
        """True once the loop has acted on halt request ``seq``."""
        return self.get("abort_served" if abort else "stop_served") >= seq

    def wait_served(self, seq: int, timeout_s: float, abort: bool = True) -> float | None:
        """Wait up to ``timeout_s`` [s] for request ``seq``; the wait [s], or None if unserved."""
        start = time.monotonic()
        while True:
            waited = time.monotonic() - start
            if self.halt_served(seq, abort):
                return waited
            if waited > timeout_s:
                return None
            time.sleep(0.0005)

    def close(self) -> None:
        """Unmap (never unlinks: the daemon owns the file).  Idempotent."""
        if self._mmap is not None:
            self._mmap.close()
            self._mmap = None

    def __enter__(self) -> HaltChannel:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
