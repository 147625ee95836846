"""Bounded Zenoh session shutdown, so a stopping process never waits on zenoh for long.

Zenoh's blocking calls can hold a thread for up to its transport timeouts
(``transport/unicast/open_timeout``, 10 s by default): ``zenoh.open`` against an
endpoint that accepts TCP but does not finish the handshake (measured: 7.5 s
before SIGTERM took effect), and ``Session.close`` while a link is being
re-established or is losing packets (zenoh issues #2012 and #2675: about 10 s,
then "close operation timed out").  A Python signal handler runs only when the
main thread is back in the interpreter, so during such a call SIGTERM waits.

:func:`plain_error` turns a zenoh error into text for a user: zenoh's messages
end with the Rust source location of the error (``at .../orchestrator.rs:447.``),
which says nothing to an operator.

Two tools keep a process's stop bounded:

* :func:`close_session` closes a session on a helper thread and waits at most
  a given time;
* :func:`run_until_stopped` runs a process's work on a worker thread while the
  main thread waits for the stop event (set by the signal handler), then gives
  the worker a grace period to finish.

Nothing here runs in the real-time loop.
"""

from __future__ import annotations

import re
import sys
import threading
from collections.abc import Callable, Sequence

import zenoh

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (about 3 ms at start-up)
if TYPE_CHECKING:
    from typing import Any

#: how long a stopping process waits for ``Session.close`` [s]
CLOSE_TIMEOUT_S = 3.0
#: the Rust source location zenoh appends to its messages (`` at /root/.cargo/...rs:447.``)
#: (patterns, compiled by :mod:`re` when an error is first shown, not at every start)
_RUST_LOCATION = r"\s+at\s+\S+\.rs(?::\d+){1,2}\.?"
#: zenoh's debug form of an endpoint list entry: ``Single(tcp/127.0.0.1:7447)``
_SINGLE = r"Single\(([^()]*)\)"


def plain_error(exc: BaseException) -> str:
    """The text of a zenoh error without its Rust source location, on one line.

    ``Unable to connect to any of [Single(tcp/127.0.0.1:7999)]!  at
    /root/.cargo/.../orchestrator.rs:447.`` becomes ``Unable to connect to any
    of [tcp/127.0.0.1:7999]``.  Other exceptions' texts pass through the same
    way (one line, trailing ``.``/``!`` dropped); an empty text is the type's name.
    """
    text = re.sub(_SINGLE, r"\1", re.sub(_RUST_LOCATION, "", str(exc)))
    text = " ".join(text.split()).rstrip(".! ")
    return text or type(exc).__name__


def close_session(session: Any, timeout_s: float = CLOSE_TIMEOUT_S,
                  undeclare: Sequence[Any] = ()) -> bool:
    """Close a Zenoh session, waiting at most ``timeout_s``.

    The close runs on a daemon thread; if zenoh has not returned in time the
    caller goes on (the operating system releases the sockets when the process
    ends).  A :class:`zenoh.ZError` from the close is swallowed: the session is
    being abandoned either way.

    Parameters
    ----------
    session
        A :class:`zenoh.Session` (or anything with ``close()``).
    timeout_s
        Longest wait [s], for the undeclares and the close together.
    undeclare
        Subscribers, publishers or queryables to undeclare first, on the same
        thread (an undeclare can block like a close).

    Returns
    -------
    bool
        True if the session closed within ``timeout_s``.
    """
    closed = threading.Event()

    def closer() -> None:
        for entity in undeclare:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        try:
            session.close()
        except zenoh.ZError:
            pass
        finally:
            closed.set()

    threading.Thread(target=closer, name="zenoh-close", daemon=True).start()
    return closed.wait(timeout_s)


def run_until_stopped(work: Callable[[], Any], stop: threading.Event, *,
                      grace_s: float = CLOSE_TIMEOUT_S + 2.0, name: str = "worker") -> Any:
    """Run ``work()`` on a worker thread until it returns or ``stop`` is set.

    The main thread stays in :meth:`threading.Event.wait`, where signal
    handlers run at once, so a SIGTERM handler that sets ``stop`` takes effect
    even while the worker is blocked inside zenoh.  ``work`` must itself watch
    ``stop`` and return soon after it is set.

    Parameters
    ----------
    work
        The process's job; its return value is returned, its exception re-raised.
    stop
        Set by the caller's signal handlers (and by this function when
        ``work`` ends on its own).
    grace_s
        How long the worker may take to finish after ``stop`` is set [s].
    name
        Thread name and the prefix of the warning printed on stderr.

    Returns
    -------
    Any
        What ``work`` returned, or None if it did not finish within the grace
        period (it is abandoned: a daemon thread ends with the process).
    """
    outcome: dict[str, Any] = {}

    def target() -> None:
        try:
            outcome["value"] = work()
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            outcome["error"] = exc
        finally:
            stop.set()

    worker = threading.Thread(target=target, name=name, daemon=True)
    worker.start()
    while not stop.is_set():
        stop.wait(0.5)
    worker.join(grace_s)
    if worker.is_alive():
        print(f"{name}: still blocked in zenoh {grace_s:.0f} s after the stop; leaving "
              "without it", file=sys.stderr, flush=True)
        return None
    if "error" in outcome:
        raise outcome["error"]
    return outcome.get("value")
