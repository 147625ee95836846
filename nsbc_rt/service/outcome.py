"""How a run ended, from the hard loop's events: COMPLETED, STOPPED, ABORTED or FAULT.

One reading of a run's events for every place that names its outcome: the
daemon's ``status`` reply, its log lines, ``nsbc-rt report`` (text, JSON and
plots) and the monitor.  The events are the ones the hard loop emits
(:meth:`nsbc_rt.rt.executor.Executor.emit`): ``run_start``, ``state`` (with the
ramp-down's ``reason``), ``fault`` (the flags latched and the sample), ``halt``,
``ramp`` and ``run_end``.  A run's log also holds the events before its
``run_start`` (the LOAD and ARM of that run, the CLEAR of the one before);
they are skipped.

The outcome, first rule that applies:

* ``FAULT``: a fault latched during the run (its names, and the sample of the
  first ``fault`` event: the logged row that tripped, at ``t = sample / fs``);
* ``COMPLETED``: the whole reference was played;
* ``ABORTED``: an abort (or the daemon's death) brought the table to rest;
* ``STOPPED``: a stop, a shutdown or SIGTERM did, at ``played / total`` of the
  reference;
* ``INCOMPLETE``: the events end before ``run_end`` (a log cut short).

``played`` (the reference samples the run played, its RUNNING samples) is
given by the caller, who knows it exactly: the log's RUNNING rows, or the
control block's ``sample``.  Pure Python (no numpy): the client side may use it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import MISSING, dataclass, field, fields
from typing import Any

COMPLETED, STOPPED, ABORTED, FAULT, INCOMPLETE = (
    "COMPLETED", "STOPPED", "ABORTED", "FAULT", "INCOMPLETE")
#: every outcome, in the order the rules above try them
OUTCOMES = (FAULT, COMPLETED, ABORTED, STOPPED, INCOMPLETE)
#: ramp-down reasons of an abort (the faster ramp)
ABORT_REASONS = ("abort", "the daemon died")
#: the reasons a stop may carry without saying more than "STOPPED"
PLAIN_STOP = "stop"
#: ramp-down reasons that start after the sample's step (that sample is RUNNING)
AFTER_STEP_REASONS = ("fault", "end of reference")


@dataclass(frozen=True)
class Outcome:
    """How one run ended (see the module docstring).

    Attributes
    ----------
    kind
        One of :data:`OUTCOMES`.
    run_id
        The run [-] (None if its ``run_start`` is not among the events).
    played, total
        Reference samples played (RUNNING samples) and loaded [-]; None if unknown.
    sample_rate_hz
        fs [Hz] of the run (None if unknown).
    fault_names
        Names of the fault flags latched in the run, first latched first.
    fault_sample
        The logged sample (row index from the run's start) of the first fault [-].
    reason
        Why the table was brought to rest (the RUNNING -> RAMP_DOWN ``reason``,
        e.g. ``stop``, ``fault``, ``end of reference``), None if it never left RUNNING.
    ramp_sample
        The logged sample at which the run left RUNNING [-] (None if it did not).
    """

    kind: str
    run_id: int | None = None
    played: int | None = None
    total: int | None = None
    sample_rate_hz: float | None = None
    fault_names: tuple[str, ...] = ()
    fault_sample: int | None = None
    reason: str | None = None
    ramp_sample: int | None = None

    @property
    def progress(self) -> float | None:
        """``played / total`` [-], None if either is unknown."""
        if self.played is None or not self.total:
            return None
        return self.played / self.total

    @property
    def fault_time_s(self) -> float | None:
        """Time of the first fault from the run's start [s] (None without one)."""
        if self.fault_sample is None or not self.sample_rate_hz:
            return None
        return self.fault_sample / self.sample_rate_hz

    def text(self) -> str:
        """One line, e.g. ``FAULT DIVERGENCE at sample 339 (t = 0.339 s)`` or
        ``STOPPED at 59.1 % (sample 6800 of 11500)``."""
        if self.kind == FAULT:
            where = ""
            if self.fault_sample is not None:
                where = f" at sample {self.fault_sample}"
                if self.fault_time_s is not None:
                    where += f" (t = {self.fault_time_s:.3f} s)"
            return f"FAULT {', '.join(self.fault_names) or '(unnamed)'}{where}"
        if self.kind == COMPLETED:
            return COMPLETED if self.total is None else f"COMPLETED ({self.total} samples)"
        text = f"{self.kind} {_where(self.played, self.total)}"
        if self.kind == INCOMPLETE:
            return text + ": the events end before the run's end"
        if self.reason and self.reason not in (PLAIN_STOP, "abort"):
            text += f": {self.reason}"
        return text

    def as_dict(self) -> dict[str, Any]:
        """The JSON fields: ``outcome``, ``outcome_text``, ``fault_names``,
        ``fault_sample``, ``fault_time_s``, ``played_samples``, ``reference_samples``,
        ``progress``, ``end_reason``, ``ramp_down_sample``."""
        return {"outcome": self.kind, "outcome_text": self.text(),
                "fault_names": list(self.fault_names), "fault_sample": self.fault_sample,
                "fault_time_s": self.fault_time_s, "played_samples": self.played,
                "reference_samples": self.total, "progress": self.progress,
                "end_reason": self.reason, "ramp_down_sample": self.ramp_sample}


def _where(played: int | None, total: int | None) -> str:
    """``at 59.1 % (sample 6800 of 11500)``; a stop short of the end never reads 100.0 %."""
    if played is None:
        return "(sample unknown)"
    if not total:
        return f"at sample {played}"
    percent = 100.0 * played / total
    if played < total:
        percent = min(percent, 99.9)
    return f"at {percent:.1f} % (sample {played} of {total})"


@dataclass
class RunEvents:
    """What the events of one run say so far; :meth:`feed` them in order.

    Events before the first ``run_start`` are ignored; a later ``run_start``
    begins a new run (everything is reset).
    """

    run_id: int | None = None
    started: bool = False
    sample_rate_hz: float | None = None
    total: int | None = None
    fault_names: list[str] = field(default_factory=list)
    fault_sample: int | None = None
    reason: str | None = None
    ramp_sample: int | None = None
    aborted: bool = False
    run_end: dict | None = None

    def feed(self, event: Mapping[str, Any]) -> None:
        """Take one event (a dict as the hard loop emits it)."""
        kind = event.get("type")
        if kind == "run_start":
            self._reset()  # a new run: forget the last one
            self.started = True
            self.run_id = _int(event.get("run_id"))
            self.sample_rate_hz = _float(event.get("sample_rate_hz"))
            self.total = _int(event.get("samples_planned"))
            return
        if not self.started or self.run_end is not None:
            return
        if kind == "fault":
            for name in event.get("faults") or ():
                if name not in self.fault_names:
                    self.fault_names.append(str(name))
            if self.fault_sample is None:
                self.fault_sample = _int(event.get("sample"))
        elif kind == "state" and event.get("previous") == "RUNNING" and self.reason is None:
            self.reason = str(event.get("reason") or "")
            self.ramp_sample = _int(event.get("sample"))
            self.aborted |= self.reason in ABORT_REASONS
        elif (kind == "halt" and event.get("command") == "abort") or (
                kind == "ramp" and event.get("abort")):
            self.aborted = True
        elif kind == "run_end":
            self.run_end = dict(event)
            for name in event.get("faults") or ():
                if name not in self.fault_names:
                    self.fault_names.append(str(name))
            if self.total is None:
                self.total = _int(event.get("reference_samples"))

    def _reset(self) -> None:
        for item in fields(self):
            setattr(self, item.name, item.default_factory() if item.default is MISSING
                    else item.default)

    def played_from_events(self) -> int | None:
        """Reference samples played, from the sample at which the run left RUNNING.

        A fault the supervisor finds and the reference's end start the ramp
        after that sample's step (the sample is RUNNING: one more played);
        a stop, an abort, a stall, a driver or log fault before it.  None if the
        run has not left RUNNING.  For callers without an exact count.
        """
        if self.ramp_sample is None:
            return None
        return self.ramp_sample + (1 if self.reason in AFTER_STEP_REASONS else 0)

    @property
    def ended(self) -> bool:
        """True once the run's ``run_end`` was fed."""
        return self.run_end is not None

    def outcome(self, played: int | None) -> Outcome | None:
        """The outcome with ``played`` reference samples (None before a ``run_start``)."""
        if not self.started:
            return None
        if self.fault_names:
            kind = FAULT
        elif self.run_end is None:
            kind = INCOMPLETE
        elif self.run_end.get("completed"):
            kind = COMPLETED
        else:
            kind = ABORTED if self.aborted else STOPPED
        return Outcome(kind=kind, run_id=self.run_id, played=played, total=self.total,
                       sample_rate_hz=self.sample_rate_hz,
                       fault_names=tuple(self.fault_names), fault_sample=self.fault_sample,
                       reason=self.reason, ramp_sample=self.ramp_sample)


def run_outcome(events: Iterable[Mapping[str, Any]], played: int | None) -> Outcome | None:
    """The outcome of the last run among ``events`` (a run's log holds one run).

    Parameters
    ----------
    events
        The events in order, e.g. ``read_run(...)["events"]``.
    played
        Reference samples the run played [-] (its RUNNING rows).

    Returns
    -------
    Outcome or None
        None if no ``run_start`` is among the events.
    """
    run = RunEvents()
    for event in events:
        if isinstance(event, Mapping):
            run.feed(event)
    return run.outcome(played)


def _int(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _float(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) \
        else None
