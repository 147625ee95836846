"""Reports of daemon runs from their MCAP logs alone.

Everything a report needs is in the log: the samples, the events and the
manifest (config, record metadata, reference, linear model and controller
design).  A report names the run's outcome (:mod:`nsbc_rt.service.outcome`):
COMPLETED, STOPPED or ABORTED at its percentage, or FAULT with the flags and
the sample; the metrics of a run that did not complete cover the samples that
ran, and say so.  :func:`format_report` is its text.  Nothing here runs in the
real-time loop.
"""

from __future__ import annotations

import time
import tomllib
from pathlib import Path

import numpy as np

from nsbc_rt.config import MetricsConfig, parse_config
from nsbc_rt.errors import NsbcError
from nsbc_rt.metrics import (
    format_similarity,
    fourier_similarity,
    running_prefix,
    time_similarity,
)
from nsbc_rt.rt.states import State
from nsbc_rt.service.mcap_read import LogReadError, read_run, run_parts
from nsbc_rt.service.outcome import COMPLETED, FAULT, INCOMPLETE, Outcome, RunEvents

#: ``metrics_scope`` of a report: what the S_t and S_f cover
SCOPE_WHOLE = "the whole reference"
SCOPE_PLAYED = "the samples that ran"
SCOPE_FINITE = "the samples before the first non-finite reading"


class RunLogError(NsbcError, FileNotFoundError):
    """A run's log cannot be found or is incomplete."""

    exit_code = 2


def find_run_logs(run_dir: str | Path, run_id: int) -> list[Path]:
    """The part files of run ``run_id`` in ``run_dir`` (first part first)."""
    first = Path(run_dir) / f"run_{int(run_id):06d}.mcap"
    return run_parts(first) if first.exists() else []


def wait_for_log(run_dir: str | Path, run_id: int, timeout_s: float = 60.0) -> list[Path]:
    """Wait until the logger has written the run's end; return its part files.

    Raises
    ------
    RunLogError
        If the run's log is not complete within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        parts = find_run_logs(run_dir, run_id)
        if parts:
            try:
                if read_run(parts, siblings=False)["complete"]:
                    return parts
            except LogReadError:
                pass
        if time.monotonic() > deadline:
            raise RunLogError(f"the log of run {run_id} in {run_dir} is not complete after "
                              f"{timeout_s:g} s")
        time.sleep(0.2)


def report_run(paths: list[Path], plots_dir: str | Path | None = None) -> dict:
    """Outcome, S_t, S_f and counts of a run from its log.

    The outcome comes from the log's events
    (:func:`~nsbc_rt.service.outcome.run_outcome`, with the RUNNING rows as
    the reference samples played).  The metrics (eq 25) compare the reference
    with the measured table acceleration over the samples the run spent
    RUNNING (:func:`~nsbc_rt.metrics.running_prefix`: up to the first
    non-finite reading, if a sensor fault ended the run with one), in the
    ``[metrics] band_hz`` of the run's own config (the config the log holds;
    the :class:`~nsbc_rt.config.MetricsConfig` default for a log without one).
    ``metric_samples`` and ``metrics_scope`` say what they cover (the whole
    reference, or only the samples that ran); where the metrics are undefined
    (a reference that is zero over those samples) they are None, with
    ``metrics_note`` saying why.

    Raises
    ------
    RunLogError
        If no part is given, the log cannot be read or holds no RUNNING sample.
    """
    if not paths:
        raise RunLogError("no log file given")
    try:
        run = read_run(paths, siblings=len(paths) == 1)
    except (LogReadError, OSError) as exc:
        raise RunLogError(f"cannot read {paths[0]}: {exc}") from exc
    manifest = run["manifest"] or {}
    fs = float(run["sample_rate_hz"])
    band = MetricsConfig().band_hz
    if manifest.get("config_toml"):
        config = parse_config(tomllib.loads(manifest["config_toml"]),
                              manifest.get("config_path", "<log>"))
        band = config.metrics.band_hz
    running = run["state"] == State.RUNNING
    played = int(np.count_nonzero(running))
    if not played:
        raise RunLogError(f"run {run['run_id']} has no RUNNING samples in its log")
    outcome = log_outcome(run, played)
    reference, table = running_prefix(run["reference_accel"], run["table_accel"], running)
    summary = {
        "run_id": run["run_id"],
        **outcome.as_dict(),
        **_metrics(reference, table, fs, band, played, outcome),
        "samples": int(run["sample"].size),
        "running_samples": played,
        "dropped": int(run["dropped"]),
        "complete": bool(run["complete"]),
        # the whole reference was played (False after a stop, abort, fault or shutdown)
        "reference_completed": bool((run["run_end"] or {}).get("completed", False)),
        "sample_rate_hz": fs,
        "controller": manifest.get("controller"),
        "model": (manifest.get("model") or {}).get("name"),
        "scale": (manifest.get("record") or {}).get("scale"),
        "faults": [e for e in run["events"] if e.get("type") == "fault"],
        "max_abs_drive_m": float(np.max(np.abs(run["drive"]), initial=0.0)),
        "parts": run["parts"],
    }
    gaps = np.diff(run["sample"])
    summary["sample_gaps"] = int(np.count_nonzero(gaps != 1))
    if plots_dir is not None:
        from nsbc_rt.plots import plot_log

        summary["plots"] = [str(p) for p in plot_log(
            run, Path(plots_dir), band_hz=band, S_t=summary["S_t"], S_f=summary["S_f"],
            metric_samples=table.size, outcome=outcome.text(),
            marks=outcome_marks(outcome, fs), cover=_cover(summary, short=True),
            alarm=outcome.kind == FAULT)]
    return summary


def log_outcome(run: dict, played: int) -> Outcome:
    """The outcome of the run :func:`~nsbc_rt.service.mcap_read.read_run` read.

    A log without a ``run_start`` event (written by hand, or cut before its
    first events) is read as if it began with one for its run, rate and
    reference length.
    """
    events = RunEvents()
    if not any(e.get("type") == "run_start" for e in run["events"]):
        reference = ((run.get("manifest") or {}).get("reference") or {}).get("reference_accel")
        events.feed({"type": "run_start", "run_id": int(run["run_id"]),
                     "sample_rate_hz": float(run["sample_rate_hz"]),
                     "samples_planned": len(reference) if reference is not None else None})
    for event in run["events"]:
        events.feed(event)
    if run["run_end"] is not None and not events.ended:
        events.feed(run["run_end"])
    return events.outcome(played) or Outcome(INCOMPLETE, run_id=int(run["run_id"]),
                                             played=played)


def _metrics(reference: np.ndarray, table: np.ndarray, fs: float,
             band: tuple[float, float], played: int, outcome: Outcome) -> dict:
    """``S_t``, ``S_f``, ``metric_samples``, ``metrics_scope`` (and ``metrics_note``)."""
    n = int(table.size)
    if n < played:
        scope = SCOPE_FINITE
    elif outcome.kind == COMPLETED and (outcome.total is None or n >= outcome.total):
        scope = SCOPE_WHOLE
    else:
        scope = SCOPE_PLAYED
    fields: dict = {"S_t": None, "S_f": None, "metric_samples": n, "metrics_scope": scope}
    if not n:
        return {**fields, "metrics_note": "no finite RUNNING sample"}
    try:
        fields["S_t"] = time_similarity(reference, table)
        fields["S_f"] = fourier_similarity(reference, table, fs, band)
    except ValueError as exc:  # the reference is zero (or has no energy in the band) there
        return {**fields, "S_t": None, "S_f": None, "metrics_note": str(exc)}
    return fields


def outcome_marks(outcome: Outcome, sample_rate_hz: float) -> list[tuple[float, str, str]]:
    """The moments a report's plots mark: ``(time [s], label, kind)``.

    ``kind`` is ``fault`` (the first fault, its flags), ``stop`` (a stop, abort
    or shutdown began the ramp-down) or ``end`` (the reference's end).
    """
    marks: list[tuple[float, str, str]] = []
    if outcome.ramp_sample is not None and outcome.reason not in (None, "fault"):
        kind = "end" if outcome.reason == "end of reference" else "stop"
        label = outcome.reason if kind == "end" else outcome.reason.upper()
        marks.append((outcome.ramp_sample / sample_rate_hz, label, kind))
    if outcome.kind == FAULT and outcome.fault_sample is not None:
        marks.append((outcome.fault_sample / sample_rate_hz,
                      f"FAULT {', '.join(outcome.fault_names)}", "fault"))
    return marks


def _cover(summary: dict, short: bool = False) -> str:
    """What a summary's metrics cover, e.g. ``on the 340 samples that ran (0.340 s of
    11.500 s)``; ``short`` leaves out the reference's length."""
    fs = float(summary["sample_rate_hz"])
    n = int(summary["metric_samples"])
    total = summary.get("reference_samples")
    span = f"{n / fs:.3f} s" + (f" of {total / fs:.3f} s" if total and not short else "")
    return {SCOPE_WHOLE: f"over the whole reference ({n} samples, {n / fs:.3f} s)",
            SCOPE_PLAYED: f"on the {n} samples that ran ({span})",
            SCOPE_FINITE: f"on the {n} samples before the first non-finite "
                          f"{'value' if short else 'reading'} ({span})"}[summary["metrics_scope"]]


def format_report(summary: dict) -> str:
    """The text of ``nsbc-rt report`` for a :func:`report_run` summary (lines, no newline at
    the end): the outcome, the metrics with what they cover, the counts and the plots."""
    metrics = (f"S_t = {format_similarity(summary['S_t'])}, "
               f"S_f = {format_similarity(summary['S_f'])} {_cover(summary)}")
    if summary.get("metrics_note"):
        metrics += f" ({summary['metrics_note']})"
    lines = [f"run {summary['run_id']}: {summary['outcome_text']}", metrics,
             f"{summary['samples']} samples logged, {summary['dropped']} dropped"
             + ("" if summary["complete"] else ", the log has no run end")]
    if summary.get("plots"):
        lines.append("plots: " + ", ".join(summary["plots"]))
    return "\n".join(lines)
