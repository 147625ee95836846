"""The outcome of a run, from its events, and ``nsbc-rt report``'s summary and text.

Runs are made up as :func:`nsbc_rt.service.mcap_read.read_run` returns them
(``read_run`` is replaced), with the events the hard loop emits: a FAULT, a
stop, an abort, a shutdown, a completed run and a log cut before its end.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from nsbc_rt.rt.ring import SAMPLE_FIELDS
from nsbc_rt.rt.states import State
from nsbc_rt.service import report
from nsbc_rt.service.outcome import (
    ABORTED,
    COMPLETED,
    FAULT,
    INCOMPLETE,
    STOPPED,
    RunEvents,
    run_outcome,
)

FS = 1000.0
TOTAL = 4000


def events_of(end: str, at: int, *, total: int = TOTAL, faults: tuple[str, ...] = (),
              ended: bool = True) -> list[dict]:
    """The events of run 3 that leaves RUNNING at sample ``at`` for reason ``end``.

    The run's log begins with the events before its start (the earlier run's
    clear, this run's load and arm), as a daemon's log does.
    """
    events = [
        {"type": "fault", "faults": ["SENSOR_NAN"], "flags": 16, "sample": 5, "run_id": 2},
        {"type": "state", "previous": "RUNNING", "state": "RAMP_DOWN", "reason": "fault",
         "sample": 5, "run_id": 2},
        {"type": "state", "previous": "FAULT", "state": "IDLE", "sample": 900, "run_id": 2},
        {"type": "state", "previous": "IDLE", "state": "LOADED", "samples": total,
         "sample": 950, "run_id": 2},
        {"type": "state", "previous": "LOADED", "state": "ARMED", "sample": 960, "run_id": 2},
        {"type": "run_start", "run_id": 3, "sample_rate_hz": FS, "samples_planned": total,
         "sample": 0},
        {"type": "state", "previous": "ARMED", "state": "RUNNING", "sample": 0, "run_id": 3},
    ]
    if faults:
        events.append({"type": "fault", "faults": list(faults), "flags": 128, "sample": at,
                       "trip_sample": at, "trip_time_s": at / FS, "run_id": 3})
    if end in ("stop", "abort"):
        events.append({"type": "halt", "command": end, "outcome": "ramping down",
                       "sample": at, "run_id": 3})
    events.append({"type": "state", "previous": "RUNNING", "state": "RAMP_DOWN",
                   "reason": end, "sample": at, "run_id": 3})
    final = "FAULT" if faults else "IDLE"
    if ended:
        events += [{"type": "state", "previous": "RAMP_DOWN", "state": final,
                    "sample": at + 200, "run_id": 3},
                   {"type": "run_end", "samples": at + 201, "reference_samples": total,
                    "completed": end == "end of reference", "faults": list(faults),
                    "final_state": final, "sample": at + 200, "run_id": 3}]
    return events


# --------------------------------------------------------------------------- outcomes
def test_a_fault_names_its_flags_its_sample_and_time():
    outcome = run_outcome(events_of("fault", 339, faults=("DIVERGENCE",)), played=340)
    assert outcome.kind == FAULT and outcome.run_id == 3
    assert outcome.fault_names == ("DIVERGENCE",) and outcome.fault_sample == 339
    assert outcome.fault_time_s == pytest.approx(0.339)
    assert outcome.text() == "FAULT DIVERGENCE at sample 339 (t = 0.339 s)"
    fields = outcome.as_dict()
    assert fields["outcome"] == "FAULT" and fields["fault_sample"] == 339
    assert fields["progress"] == pytest.approx(340 / TOTAL)


def test_the_earlier_runs_events_in_the_log_do_not_count():
    """The log of run 3 holds run 2's SENSOR_NAN and clear: run 3 stopped cleanly."""
    outcome = run_outcome(events_of("stop", 1480), played=1480)
    assert outcome.kind == STOPPED and outcome.fault_names == ()
    assert outcome.text() == "STOPPED at 37.0 % (sample 1480 of 4000)"


@pytest.mark.parametrize(("end", "kind", "text"), [
    ("end of reference", COMPLETED, "COMPLETED (4000 samples)"),
    ("abort", ABORTED, "ABORTED at 50.0 % (sample 2000 of 4000)"),
    ("the daemon died", ABORTED, "ABORTED at 50.0 % (sample 2000 of 4000): the daemon died"),
    ("shutdown", STOPPED, "STOPPED at 50.0 % (sample 2000 of 4000): shutdown"),
])
def test_each_way_a_run_ends_is_named(end, kind, text):
    played = TOTAL if kind == COMPLETED else 2000
    outcome = run_outcome(events_of(end, played - (kind == COMPLETED)), played=played)
    assert outcome.kind == kind and outcome.text() == text


def test_an_abort_during_a_stops_ramp_is_an_abort():
    events = events_of("stop", 2000)
    events.insert(-2, {"type": "ramp", "reason": "abort", "abort": True, "run_id": 3})
    assert run_outcome(events, played=2000).kind == ABORTED


def test_a_stop_one_sample_short_of_the_end_does_not_read_100_percent():
    outcome = run_outcome(events_of("stop", TOTAL - 1), played=TOTAL - 1)
    assert outcome.text() == f"STOPPED at 99.9 % (sample {TOTAL - 1} of {TOTAL})"


def test_a_log_cut_before_the_end_is_incomplete_but_keeps_its_fault():
    cut = events_of("stop", 1000, ended=False)
    assert run_outcome(cut, played=1000).kind == INCOMPLETE
    assert "the events end before the run's end" in run_outcome(cut, 1000).text()
    faulted = events_of("fault", 1000, faults=("DRIVE_STROKE",), ended=False)
    assert run_outcome(faulted, played=1001).kind == FAULT
    assert run_outcome([{"type": "state", "state": "IDLE"}], played=0) is None


def test_played_from_events_counts_the_sample_that_tripped():
    run = RunEvents()
    for event in events_of("fault", 339, faults=("DIVERGENCE",)):
        run.feed(event)
    assert run.played_from_events() == 340      # the tripping sample was RUNNING
    run = RunEvents()
    for event in events_of("stop", 1480):
        run.feed(event)
    assert run.played_from_events() == 1480     # served before that sample's step


# --------------------------------------------------------------------------- report_run
def make_run(events: list[dict], played: int, samples: int | None = None,
             reference: np.ndarray | None = None) -> dict:
    """A run as read_run returns it: RUNNING for ``played`` samples, then the ramp."""
    n = samples or played + 200
    t = np.arange(n) / FS
    rows = np.zeros((n, len(SAMPLE_FIELDS)))
    run = {name: rows[:, i].copy() for i, name in enumerate(SAMPLE_FIELDS)}
    ref = np.sin(2 * np.pi * 2.0 * t) if reference is None else reference
    run.update(sample=np.arange(n), time_s=t, reference_accel=ref, table_accel=0.9 * ref,
               sigma=np.full(n, 0.3), drive=0.01 * ref)
    run["state"] = np.where(np.arange(n) < played, float(State.RUNNING),
                            float(State.RAMP_DOWN))
    run_end = next((e for e in events if e["type"] == "run_end"), None)
    run.update(manifest={"controller": "nsbc", "model": {"name": "UNSTABLE"},
                         "record": {"scale": 1.0}},
               events=events, dropped=0, run_id=3, sample_rate_hz=FS, run_end=run_end,
               complete=run_end is not None, parts=["run_000003.mcap"])
    return run


@pytest.fixture
def log(monkeypatch):
    """``log(run)``: report_run reads ``run`` instead of a file."""
    def use(run: dict) -> None:
        monkeypatch.setattr(report, "read_run", lambda paths, siblings: run)
    return use


def test_report_of_a_fault_names_it_and_labels_its_metrics(log):
    log(make_run(events_of("fault", 339, faults=("DIVERGENCE",)), played=340))
    summary = report.report_run([Path("run_000003.mcap")])
    assert summary["outcome"] == "FAULT" and summary["fault_names"] == ["DIVERGENCE"]
    assert summary["fault_sample"] == 339 and summary["fault_time_s"] == pytest.approx(0.339)
    assert summary["played_samples"] == 340 and summary["reference_samples"] == TOTAL
    assert summary["metric_samples"] == 340
    assert summary["metrics_scope"] == report.SCOPE_PLAYED
    assert summary["S_t"] == pytest.approx(100 / (1 + 0.01))
    json.dumps(summary)                                   # the --json output
    text = report.format_report(summary)
    first, metrics, counts = text.splitlines()
    assert first == "run 3: FAULT DIVERGENCE at sample 339 (t = 0.339 s)"
    assert metrics.endswith("on the 340 samples that ran (0.340 s of 4.000 s)")
    assert counts == "540 samples logged, 0 dropped"


def test_report_of_a_stopped_run_says_where_it_stopped(log):
    log(make_run(events_of("stop", 1480), played=1480))
    summary = report.report_run([Path("run_000003.mcap")])
    assert summary["outcome"] == "STOPPED" and summary["progress"] == pytest.approx(0.37)
    text = report.format_report(summary)
    assert text.startswith("run 3: STOPPED at 37.0 % (sample 1480 of 4000)\n")
    assert "on the 1480 samples that ran" in text


def test_report_of_a_completed_run_covers_the_whole_reference(log):
    log(make_run(events_of("end of reference", TOTAL - 1), played=TOTAL))
    summary = report.report_run([Path("run_000003.mcap")])
    assert summary["outcome"] == "COMPLETED" and summary["reference_completed"]
    assert summary["metrics_scope"] == report.SCOPE_WHOLE
    assert "over the whole reference (4000 samples, 4.000 s)" in report.format_report(summary)


def test_small_similarities_are_never_a_bare_zero(log):
    """A diverging run's S_t of 0.004 % is printed with its digits, labelled."""
    run = make_run(events_of("fault", 99, faults=("DIVERGENCE",)), played=100)
    run["table_accel"] = 150.0 * run["reference_accel"] + 1.0
    log(run)
    summary = report.report_run([Path("run_000003.mcap")])
    assert 0 < summary["S_t"] < 0.005
    text = report.format_report(summary)
    assert "0.00 %" not in text
    assert re.search(r"S_t = 0\.00[1-9]\d* %", text), text


def test_metrics_undefined_on_a_zero_reference_are_said_so(log):
    """A trip inside the reference's leading zeros: no S_t, S_f to show, and why."""
    run = make_run(events_of("fault", 9, faults=("SENSOR_RANGE",)), played=10,
                   reference=np.zeros(210))
    log(run)
    summary = report.report_run([Path("run_000003.mcap")])
    assert summary["S_t"] is None and summary["S_f"] is None
    assert "all zero" in summary["metrics_note"]
    text = report.format_report(summary)
    assert "S_t = undefined, S_f = undefined on the 10 samples that ran" in text
    assert text.splitlines()[0] == "run 3: FAULT SENSOR_RANGE at sample 9 (t = 0.009 s)"


def test_a_nan_reading_ends_the_metrics_before_it(log):
    run = make_run(events_of("fault", 300, faults=("SENSOR_NAN",)), played=301)
    run["table_accel"][300] = np.nan
    log(run)
    summary = report.report_run([Path("run_000003.mcap")])
    assert summary["metric_samples"] == 300 and summary["metrics_scope"] == report.SCOPE_FINITE
    assert "on the 300 samples before the first non-finite reading" in \
        report.format_report(summary)


def test_a_log_without_run_start_still_has_an_outcome(log):
    """Hand-made logs (and ones cut before their first events) read as one run."""
    run = make_run([], played=TOTAL)
    run["run_end"] = {"type": "run_end", "completed": True, "faults": []}
    run["manifest"]["reference"] = {"reference_accel": [0.0] * TOTAL}
    log(run)
    summary = report.report_run([Path("run_000003.mcap")])
    assert summary["outcome"] == "COMPLETED" and summary["reference_samples"] == TOTAL
