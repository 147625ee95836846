"""The control block's priority channel without numpy: ``nsbc-rt estop`` bumps ``abort_seq``.

:class:`~nsbc_rt.rt.control_block.ControlBlock` maps its record as a numpy
structured array, and importing numpy costs a fresh process a tenth of a second
or more (much more on a loaded rig PC with a cold page cache).  An emergency stop
should not wait for that, so :class:`HaltChannel` maps the same file and reads
and writes its int64 fields with :mod:`struct` at ``8 * index``: the layout
:data:`~nsbc_rt.rt.control_block.CONTROL_DTYPE` declares.

There is one layout: the field names, the magic and the version are read from
the literal assignments in ``control_block.py`` itself (parsed with :mod:`ast`,
not executed), and ``tests/test_cli_fast.py`` checks the offsets against
``CONTROL_DTYPE``.  Not real-time.
"""

from __future__ import annotations

import ast
import mmap
import os
import struct
import time
from pathlib import Path

from nsbc_rt.errors import NsbcError

_SOURCE = Path(__file__).with_name("control_block.py")
_INT64 = struct.Struct("<q")


def _layout(source: Path = _SOURCE) -> dict[str, object]:
    """``CONTROL_FIELDS``, ``MAGIC``, ``VERSION`` and ``RECORD_BYTES`` of ``control_block.py``."""
    wanted = {"CONTROL_FIELDS", "MAGIC", "VERSION", "RECORD_BYTES"}
    found: dict[str, object] = {}
    for node in ast.parse(source.read_text()).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1:
            target = node.targets[0]
            if isinstance(target, ast.Name) and target.id in wanted:
                found[target.id] = ast.literal_eval(node.value)
    missing = wanted - found.keys()
    if missing:
        raise ImportError(f"{source}: no literal {', '.join(sorted(missing))}")
    return found


_LAYOUT = _layout()
#: the control record's fields, in memory order (each an int64 at 8 * index)
CONTROL_FIELDS: tuple[str, ...] = tuple(_LAYOUT["CONTROL_FIELDS"])
#: byte offset of each field in the control block
OFFSETS: dict[str, int] = {name: 8 * i for i, name in enumerate(CONTROL_FIELDS)}
MAGIC = int(_LAYOUT["MAGIC"])
VERSION = int(_LAYOUT["VERSION"])
RECORD_BYTES = int(_LAYOUT["RECORD_BYTES"])


def control_block_path(shm_dir: str | Path, rig: str) -> Path:
    """The control block of rig ``rig``: ``<shm_dir>/nsbc-<rig>-control`` (the daemon's name)."""
    return Path(shm_dir) / f"nsbc-{rig}-control"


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
