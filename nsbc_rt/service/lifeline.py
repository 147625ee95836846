"""Process lifelines: one hard loop per rig, and children that never outlive the daemon.

* :class:`RigLock` is an exclusive ``flock`` on a file in the rig's run folder,
  held by a process for its whole life (the kernel releases it when the
  process dies, however it dies) and naming its holder's PID.  The hard loop
  holds ``.hardloop.lock``, the daemon ``.daemon.lock``: a second daemon for
  the rig, or a daemon started while the hard loop of a dead one still
  ramps down, finds the lock taken and refuses, naming the PID.
* :class:`DaemonWatch` tells a logger when the daemon has died and its hard
  loop has left (so it can log the loop's last ramp-down, then leave).
* :func:`die_with_parent` asks the kernel to signal this process when its
  parent dies (``prctl(PR_SET_PDEATHSIG)``) and closes the race with a parent
  that died before the call.

Nothing here runs per sample.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

from nsbc_rt.errors import NsbcError

PR_SET_PDEATHSIG = 1
_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)

#: the lock files in a rig's run folder
HARDLOOP_LOCK = ".hardloop.lock"
DAEMON_LOCK = ".daemon.lock"


class RigBusyError(NsbcError, RuntimeError):
    """Another live process holds the rig's lock (the message names its PID)."""

    exit_code = 1


class RigLock:
    """An exclusive lock on ``path`` for this process's life, naming its PID.

    Parameters
    ----------
    path
        The lock file (created 0600 if missing).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self) -> RigLock:
        """Take the lock without waiting and write this PID into the file.

        Raises
        ------
        RigBusyError
            If a live process holds it (its PID in the message).
        """
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise
            raise RigBusyError(f"{self.path} is held by process {holder_pid(self.path)}") \
                from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Give the lock up (idempotent); the file stays."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        """True while this object holds the lock."""
        return self._fd is not None

    def __enter__(self) -> RigLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def holder_pid(path: str | Path) -> int | None:
    """The PID written in lock file ``path`` (None if there is none)."""
    try:
        text = Path(path).read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def lock_is_held(path: str | Path) -> int | None:
    """If a live process holds lock ``path``, its PID (0 if unknown); else None.

    Probes with a non-blocking ``flock`` that is released at once.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return holder_pid(path) or 0
    finally:
        os.close(fd)
    return None


def die_with_parent(signum: int, parent_pid: int) -> bool:
    """Have the kernel send ``signum`` to this process when its parent dies.

    Returns False if the parent ``parent_pid`` is already gone (the caller then
    acts as if the signal had come).
    """
    if _libc.prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(signum), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    return os.getppid() == parent_pid


class DaemonWatch:
    """Set once the daemon has died and its hard loop has left, and the rings are drained.

    A logger must outlive the daemon long enough to log the hard loop's
    ramp-down after the daemon's death, and then leave: this flag turns true
    ``drain_s`` after both processes are gone (the logger polls meanwhile).
    """

    def __init__(self, daemon_pid: int, loop_pid: int | None, drain_s: float = 0.3):
        self.daemon_pid = daemon_pid
        self.loop_pid = loop_pid
        self.drain_s = drain_s
        self.gone_at: float | None = None

    @staticmethod
    def _alive(pid: int | None) -> bool:
        if pid is None:
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        try:  # a zombie (the dead daemon's child not yet reaped) has left
            return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
        except (OSError, IndexError):
            return False

    def ended(self) -> bool:
        if self.gone_at is None:
            if os.getppid() == self.daemon_pid or self._alive(self.loop_pid):
                return False
            self.gone_at = time.monotonic()
        return time.monotonic() - self.gone_at >= self.drain_s


def no_restore() -> None:
    """Nothing to restore (no signal handler was installed)."""


def stop_on_signals(stop: threading.Event) -> Callable[[], None]:
    """Set ``stop`` on SIGINT and SIGTERM (main thread only); return a restorer.

    A view (``monitor``, ``foxglove``) then leaves its loop by itself, rather than by a
    KeyboardInterrupt raised wherever the main thread happens to be (or
    never, if a library has taken SIGINT over).
    """
    if threading.current_thread() is not threading.main_thread():
        return no_restore
    previous = {sig: signal.signal(sig, lambda signum, frame: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore
