"""The daemon's reading of the hard loop's events: its log lines, the latched faults and
the last run's outcome.

:class:`RunWatch` reads the event ring (as the logger and the telemetry do:
each reader keeps its own cursor, nothing is taken from the others) whenever
:meth:`RunWatch.follow` is called: every 0.2 s by the daemon's watch loop and
before each ``status`` reply, so a reply never lags the events.  For each
event it logs the line :func:`~nsbc_rt.service.journal.event_line` gives (and
sends it to systemd as ``STATUS=``), and keeps the run's
:class:`~nsbc_rt.service.outcome.RunEvents`.  :meth:`RunWatch.status_fields`
are the fields the daemon's ``status`` reply adds from them.  Not per sample.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from typing import Any

from nsbc_rt.rt.states import State
from nsbc_rt.rt.supervisor import describe_flags
from nsbc_rt.service.journal import event_line
from nsbc_rt.service.journal import log as journal
from nsbc_rt.service.outcome import Outcome, RunEvents
from nsbc_rt.service.systemd import notify


class RunWatch:
    """Follow the hard loop's events (see the module docstring).

    Parameters
    ----------
    events
        The event ring (:class:`~nsbc_rt.rt.ring.EventRing`), read from its start.
    control
        The control block (:class:`~nsbc_rt.rt.control_block.ControlBlock`): the
        latched ``fault_flags``, ``trip_sample``, and the reference samples played.
    sample_rate_hz
        fs [Hz] (the config's), for the time of a fault before a run's events give it.
    send
        Where the state lines go besides the log (default: systemd's ``STATUS=``).
    """

    def __init__(self, events: Any, control: Any, sample_rate_hz: float,
                 send: Callable[[str], object] = notify):
        self.events, self.control = events, control
        self.sample_rate_hz = float(sample_rate_hz)
        self.send = send
        self.lock = threading.Lock()
        self.cursor = 0
        self.run = RunEvents()
        #: the last run's outcome, from its run_end until ``clear`` or the next start
        self.outcome: Outcome | None = None
        self.closed = False

    def follow(self) -> None:
        """Read, log and keep the events pushed since the last call (thread-safe)."""
        with self.lock:
            if self.closed:
                return
            messages, self.cursor, dropped = self.events.read(self.cursor)
            if dropped:
                journal.warning("%d events of the hard loop were overwritten before the "
                                "daemon read them", dropped)
            for message in messages:
                try:
                    event = json.loads(message.decode())
                except (UnicodeDecodeError, json.JSONDecodeError):
                    continue  # cut at the slot size; the logger keeps what there is
                if isinstance(event, dict):
                    self._on_event(event)

    def close(self) -> None:
        """Stop reading (before the rings are unmapped); later calls do nothing."""
        with self.lock:
            self.closed = True

    def _on_event(self, event: dict) -> None:
        run, kind = self.run, event.get("type")
        run.feed(event)
        if kind == "run_start":
            self.outcome = None
        elif kind == "run_end" and run.ended:
            self.outcome = run.outcome(self._played())
        elif kind == "state" and event.get("previous") == "FAULT":
            self.outcome = None  # cleared
        line = event_line(event, self.outcome, run.sample_rate_hz or self.sample_rate_hz)
        if line is not None:
            journal.log(*line)
            if kind in ("state", "run_end"):
                self.send(f"STATUS={line[1]}")

    def _played(self) -> int | None:
        """Reference samples the run played: the control block's while it still holds that
        run (it counts them until the next START), else what the events say."""
        words, run = self.control, self.run
        if words.get("run_id") == run.run_id and \
                State(words.get("state")) not in (State.RUNNING, State.ARMED):
            return int(words.get("sample"))
        return run.played_from_events()

    def status_fields(self) -> dict[str, Any]:
        """``fault_names``, ``fault_sample``, ``fault_time_s``, ``outcome``, ``outcome_text``.

        The fault names are the flags latched in the control block (until
        ``clear`` or the next start); the sample is the first fault event's of
        the run (the control block's ``trip_sample`` if that event was not read);
        the outcome is None during a run and after ``clear``.
        """
        self.follow()
        flags = int(self.control.get("fault_flags"))
        with self.lock:
            run, outcome = self.run, self.outcome
            sample = run.fault_sample if run.started else None
            fs = run.sample_rate_hz or self.sample_rate_hz
        if not flags:
            sample = None
        elif sample is None:
            sample = int(self.control.get("trip_sample"))
        return {"fault_names": describe_flags(flags), "fault_sample": sample,
                "fault_time_s": None if sample is None else sample / fs,
                "outcome": None if outcome is None else outcome.kind,
                "outcome_text": None if outcome is None else outcome.text()}
