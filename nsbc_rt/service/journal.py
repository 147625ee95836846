"""The daemon's own log lines: one line per lifecycle step, each with a level, on stderr.

:func:`setup_logging` gives the logger :data:`LOGGER_NAME` one handler on
stderr.  Each record is one line (a message's newlines become spaces):

* under systemd, when ``$JOURNAL_STREAM`` names the stderr it writes to, the
  line starts with the syslog priority journald reads (``<3>`` error, ``<4>``
  warning, ``<6>`` info, ``<7>`` debug; sd-daemon(3)), so ``journalctl -p
  warning -u nsbc-rt`` shows the faults;
* elsewhere it reads ``nsbc-rt daemon: LEVEL message``.

:func:`event_line` turns a hard-loop event (:meth:`nsbc_rt.rt.executor.Executor.emit`)
into the line the daemon logs for it, or None for events whose news another
line gives (``run_start`` and ``halt``: the state change; the change that ends
a run: its ``run_end``, with the outcome; a LOAD: the daemon's own line,
which names the run).
Nothing here runs in the real-time loop.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import Any, TextIO

from nsbc_rt.service.outcome import Outcome

LOGGER_NAME = "nsbc_rt.daemon"
#: syslog priority of each logging level (sd-daemon(3) prefixes)
SYSLOG_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4,
                   logging.INFO: 6, logging.DEBUG: 7}

log = logging.getLogger(LOGGER_NAME)


def writes_to_journal(stream: TextIO) -> bool:
    """True if ``stream`` is the journal stream systemd passed (``$JOURNAL_STREAM``)."""
    expected = os.environ.get("JOURNAL_STREAM", "")
    try:
        device, inode = (int(part) for part in expected.split(":"))
        info = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (info.st_dev, info.st_ino) == (device, inode)


class JournalFormatter(logging.Formatter):
    """One line per record: ``<N>message`` for journald, else ``nsbc-rt daemon: LEVEL ...``."""

    def __init__(self, journal: bool):
        super().__init__()
        self.journal = journal

    def format(self, record: logging.LogRecord) -> str:
        text = " ".join(super().format(record).split())
        if self.journal:
            level = max((lv for lv in SYSLOG_PRIORITY if lv <= record.levelno), default=0)
            return f"<{SYSLOG_PRIORITY.get(level, 7)}>{text}"
        return f"nsbc-rt daemon: {record.levelname} {text}"


def setup_logging(stream: TextIO | None = None, level: int = logging.INFO) -> logging.Logger:
    """Give the daemon's logger one stderr handler (replacing any earlier one); return it."""
    stream = sys.stderr if stream is None else stream
    handler = logging.StreamHandler(stream)
    handler.setFormatter(JournalFormatter(writes_to_journal(stream)))
    for old in list(log.handlers):
        log.removeHandler(old)
    log.addHandler(handler)
    log.setLevel(level)
    log.propagate = False
    return log


def event_line(event: Mapping[str, Any], outcome: Outcome | None = None,
               sample_rate_hz: float | None = None) -> tuple[int, str] | None:
    """The level and line the daemon logs for hard-loop ``event``, or None.

    Parameters
    ----------
    event
        The event as the hard loop emits it (``type``, ``run_id``, ``sample``, ...).
    outcome
        The run's outcome, for its ``run_end`` (the line that says how it ended).
    sample_rate_hz
        fs [Hz], for the time of a fault (``sample / fs`` from the run's start).
    """
    kind = event.get("type")
    run = f"run {event.get('run_id')}"
    if kind == "fault":
        names = ", ".join(event.get("faults") or ()) or f"flags {event.get('flags')}"
        sample = event.get("sample")
        when = (f" (t = {sample / sample_rate_hz:.3f} s)"
                if isinstance(sample, int) and sample_rate_hz else "")
        return logging.ERROR, f"fault latched: {names} at sample {sample} of {run}{when}"
    if kind == "run_end":
        final = event.get("final_state")
        text = outcome.text() if outcome is not None else "?"
        return (logging.ERROR if final == "FAULT" else logging.INFO,
                f"{run} ended: {text}; the table is at rest, state {final}")
    if kind == "state":
        return _state_line(event, run)
    if kind == "refused":
        return logging.INFO, f"command refused by the hard loop: {event.get('reason')}"
    if kind == "stall":
        return logging.WARNING, (f"the loop woke {_ms(event.get('late_ms'))} late (limit "
                                 f"{_ms(event.get('max_late_ms'))}), at rest in "
                                 f"{event.get('state')}")
    if kind == "log_fault":
        return logging.ERROR, (f"the logger cannot write (errno {event.get('errno')}), in "
                               f"{event.get('state')}")
    if kind == "not_settled":
        return logging.WARNING, f"{run}: the table had not settled when the run ended"
    if kind == "ramp" and event.get("abort"):
        return logging.WARNING, f"{run}: the ramp-down now uses the abort limits"
    return None


def _state_line(event: Mapping[str, Any], run: str) -> tuple[int, str] | None:
    previous, state = event.get("previous"), event.get("state")
    if state == "LOADED" and previous == "ARMED":
        return logging.INFO, "disarmed"
    if state == "LOADED":  # a LOAD: the daemon logs it, with the run it loaded
        return None
    if state == "ARMED":
        return logging.INFO, "armed: the driver is active"
    if state == "RUNNING":
        return logging.INFO, f"started {run}"
    if state == "RAMP_DOWN":
        return logging.INFO, (f"{run}: ramping down ({event.get('reason') or '?'}) at "
                              f"sample {event.get('sample')}")
    if previous == "RAMP_DOWN":  # the run's end: its run_end event says how it ended
        return None
    if previous == "FAULT" and state == "IDLE":
        return logging.INFO, "fault cleared: IDLE"
    if state == "IDLE" and previous == "LOADED":
        return logging.INFO, "unloaded: IDLE"
    return logging.INFO, f"state {previous} -> {state}"


def _ms(value: Any) -> str:
    return f"{value:.1f} ms" if isinstance(value, (int, float)) else "? ms"
