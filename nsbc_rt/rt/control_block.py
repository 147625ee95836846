"""The control block: the daemon's mailbox to the hard loop, and the loop's status.

A small shared-memory file (``mmap``): one record of named int64 fields
(:data:`CONTROL_FIELDS`, numpy structured dtype :data:`CONTROL_DTYPE`, read by
name in Python and in the compiled cycle) and two text areas.  The daemon
writes a command (code and an argument text, e.g. the path of a plan file) and
then bumps ``cmd_seq``; the hard loop sees the new sequence number at the top
of its next cycle (one integer compare per sample), acts, writes the result and
the reason, and sets ``ack_seq``.  The loop also keeps its state, progress and
counters here for the daemon and telemetry.
"""

from __future__ import annotations

import mmap
import os
import time
from pathlib import Path

import numpy as np

from nsbc_rt.errors import NsbcError
from nsbc_rt.rt.control_layout import (  # noqa: F401 - MAGIC, VERSION re-exported
    CONTROL_FIELDS,
    MAGIC,
    OFFSETS,
    RECORD_BYTES,
    TEXT_BYTES,
    VERSION,
)

#: the status record as a numpy structured dtype (int64 fields, padded to RECORD_BYTES)
CONTROL_DTYPE = np.dtype({"names": list(CONTROL_FIELDS),
                          "formats": [np.int64] * len(CONTROL_FIELDS),
                          "offsets": [OFFSETS[name] for name in CONTROL_FIELDS],
                          "itemsize": RECORD_BYTES}, align=True)

_ARG = RECORD_BYTES
_REPLY = _ARG + TEXT_BYTES
SIZE = _REPLY + TEXT_BYTES


class CommandTimeoutError(NsbcError, TimeoutError):
    """The hard loop did not acknowledge a command in time."""


def scratch_words() -> np.ndarray:
    """A control record in ordinary memory (offline runs, warm-up, pre-warm): shape (1,)."""
    return np.zeros(1, dtype=CONTROL_DTYPE)


class ControlBlock:
    """The shared control block (create in the daemon, attach in the loop).

    Parameters
    ----------
    path
        File of the block (e.g. ``/dev/shm/nsbc-rig1-control``).
    create
        Create (daemon) or attach (hard loop, telemetry).

    Attributes
    ----------
    words
        The status record: a structured array of shape (1,) over the shared
        memory (``words[0]["state"]``; the compiled cycle reads
        ``words[0].heartbeat``).
    """

    def __init__(self, path: str | Path, *, create: bool = False):
        self.path = Path(path)
        self.owner = create
        flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0)
        fd = os.open(self.path, flags, 0o600)
        try:
            if create:
                os.ftruncate(fd, SIZE)
            self._mmap = mmap.mmap(fd, SIZE)
        finally:
            os.close(fd)
        self._closed = False
        self.words = np.frombuffer(self._mmap, dtype=CONTROL_DTYPE, count=1)
        self._record = self.words[0]
        if create:
            self.words[0] = 0
            self._record["magic"] = MAGIC
            self._record["version"] = VERSION
        elif self._record["magic"] != MAGIC or self._record["version"] != VERSION:
            self.close()
            raise ValueError(f"{self.path} is not an nsbc-rt control block of version "
                             f"{VERSION}")

    # ------------------------------------------------------------------ text areas
    def _write_text(self, offset: int, text: str) -> None:
        data = text.encode()[: TEXT_BYTES - 8]
        self._mmap[offset:offset + 8] = len(data).to_bytes(8, "little")
        self._mmap[offset + 8:offset + 8 + len(data)] = data

    def _read_text(self, offset: int) -> str:
        length = int.from_bytes(self._mmap[offset:offset + 8], "little")
        return self._mmap[offset + 8:offset + 8 + min(length, TEXT_BYTES - 8)].decode(
            errors="replace")

    # ------------------------------------------------------------------ daemon side
    def post(self, code: int, argument: str = "") -> int:
        """Post a command without waiting; return its sequence number.

        The argument first, then the code, then the sequence number the loop
        watches.  Not real-time.
        """
        self._write_text(_ARG, argument)
        record = self._record
        record["cmd_code"] = int(code)
        seq = int(record["cmd_seq"]) + 1
        record["cmd_seq"] = seq
        return seq

    def send(self, code: int, argument: str = "", timeout_s: float = 5.0) -> tuple[bool, str]:
        """Post a command and wait for the loop's acknowledgement.

        Returns
        -------
        ok, reply
            Whether the loop accepted the command, and its reason or message.

        Raises
        ------
        CommandTimeoutError
            If the loop does not acknowledge within ``timeout_s``.
        """
        seq = self.post(code, argument)
        deadline = time.monotonic() + timeout_s
        while int(self._record["ack_seq"]) != seq:
            if time.monotonic() > deadline:
                raise CommandTimeoutError(f"the hard loop did not answer command {code} within "
                                          f"{timeout_s} s (is it running?)")
            time.sleep(0.0005)
        return self.answer()

    def answer(self) -> tuple[bool, str]:
        """The loop's answer to the newest acknowledged command: ``(ok, reply)``."""
        return bool(self._record["ack_ok"]), self._read_text(_REPLY)

    def request_halt(self, abort: bool = False) -> int:
        """Ask the loop to stop (ramp down) or abort, ahead of any pending command.

        Bumps ``abort_seq`` or ``stop_seq``; the loop compares both with what
        it served every cycle, before the command mailbox, so a command being
        parsed, validated or written never delays them.  Returns the new
        sequence number (see :meth:`halt_served`).  Not real-time.
        """
        field = "abort_seq" if abort else "stop_seq"
        seq = int(self._record[field]) + 1
        self._record[field] = seq
        return seq

    def halt_served(self, seq: int, abort: bool = False) -> bool:
        """True once the loop has acted on halt request ``seq`` (of :meth:`request_halt`)."""
        return int(self._record["abort_served" if abort else "stop_served"]) >= seq

    # ------------------------------------------------------------------ loop side
    def take(self) -> tuple[int, int, str]:
        """Read the pending command: ``(seq, code, argument)`` (not per sample)."""
        record = self._record
        return int(record["cmd_seq"]), int(record["cmd_code"]), self._read_text(_ARG)

    def acknowledge(self, seq: int, ok: bool, reply: str) -> None:
        """Answer command ``seq`` (the reply text first, then the sequence number)."""
        self._write_text(_REPLY, reply)
        self._record["ack_ok"] = 1 if ok else 0
        self._record["ack_seq"] = seq

    # ------------------------------------------------------------------ common
    def get(self, field: str) -> int:
        """One status field (a name of :data:`CONTROL_FIELDS`)."""
        return int(self._record[field])

    def set(self, field: str, value: int) -> None:
        """Set one status field."""
        self._record[field] = int(value)

    def close(self) -> None:
        """Unmap (and unlink, for the creator).  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.words = None
        self._record = None
        try:
            self._mmap.close()
        except BufferError:
            pass
        if self.owner:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> ControlBlock:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
