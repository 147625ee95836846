"""The control block: the daemon's mailbox to the hard loop, and the loop's status.

A small shared-memory file (``mmap``) with int64 words and two text areas.
The daemon writes a command (code and an argument text, e.g. the path of a
plan file) and then bumps ``cmd_seq``; the hard loop sees the new sequence
number at the top of its next cycle (one integer compare per sample), acts,
writes the result and the reason, and sets ``ack_seq``.  The loop also keeps
its state, progress and counters here for the daemon and telemetry.
"""

from __future__ import annotations

import mmap
import os
import time
from pathlib import Path

import numpy as np

from nsbc_rt.errors import NsbcError

MAGIC = 0x4E5342434354524C  # "NSBCCTRL"
VERSION = 1
WORDS = 64
TEXT_BYTES = 4096

# word indices
(C_MAGIC, C_VERSION, C_CMD_SEQ, C_CMD_CODE, C_ACK_SEQ, C_ACK_OK, C_STATE, C_RUN_ID,
 C_SAMPLE, C_TOTAL, C_OVERRUNS, C_MISSED, C_FAULT_FLAGS, C_HEARTBEAT, C_LOOP_PID,
 C_TRIP_SAMPLE, C_RESYNCS, C_MAX_CONSECUTIVE_OVERRUNS) = range(18)

_ARG = 8 * WORDS
_REPLY = _ARG + TEXT_BYTES
SIZE = _REPLY + TEXT_BYTES


class CommandTimeoutError(NsbcError, TimeoutError):
    """The hard loop did not acknowledge a command in time."""


class ControlBlock:
    """The shared control block (create in the daemon, attach in the loop).

    Parameters
    ----------
    path
        File of the block (e.g. ``/dev/shm/nsbc-rig1-control``).
    create
        Create (daemon) or attach (hard loop, telemetry).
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
        self.words = np.frombuffer(self._mmap, dtype=np.int64, count=WORDS)
        if create:
            self.words[:] = 0
            self.words[C_MAGIC] = MAGIC
            self.words[C_VERSION] = VERSION
        elif self.words[C_MAGIC] != MAGIC or self.words[C_VERSION] != VERSION:
            self.close()
            raise ValueError(f"{self.path} is not an nsbc-rt control block")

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
        self._write_text(_ARG, argument)
        self.words[C_CMD_CODE] = code
        seq = int(self.words[C_CMD_SEQ]) + 1
        self.words[C_CMD_SEQ] = seq
        deadline = time.monotonic() + timeout_s
        while int(self.words[C_ACK_SEQ]) != seq:
            if time.monotonic() > deadline:
                raise CommandTimeoutError(f"the hard loop did not answer command {code} within "
                                     f"{timeout_s} s (is it running?)")
            time.sleep(0.0005)
        return bool(self.words[C_ACK_OK]), self._read_text(_REPLY)

    # ------------------------------------------------------------------ loop side
    def pending(self, seen_seq: int) -> bool:
        """True if a command newer than ``seen_seq`` waits.  Real-time: one compare."""
        return self.words[C_CMD_SEQ] != seen_seq

    def take(self) -> tuple[int, int, str]:
        """Read the pending command: ``(seq, code, argument)`` (not per sample)."""
        return int(self.words[C_CMD_SEQ]), int(self.words[C_CMD_CODE]), self._read_text(_ARG)

    def acknowledge(self, seq: int, ok: bool, reply: str) -> None:
        """Answer command ``seq`` (the reply text first, then the sequence number)."""
        self._write_text(_REPLY, reply)
        self.words[C_ACK_OK] = 1 if ok else 0
        self.words[C_ACK_SEQ] = seq

    # ------------------------------------------------------------------ common
    def get(self, index: int) -> int:
        """One status word."""
        return int(self.words[index])

    def close(self) -> None:
        """Unmap (and unlink, for the creator).  Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.words = None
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
