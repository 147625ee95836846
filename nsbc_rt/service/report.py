"""Reports of daemon runs from their MCAP logs alone.

Everything a report needs is in the log: the samples, the events and the
manifest (config, record metadata, reference, linear model and controller
design).  Nothing here runs in the real-time loop.
"""

from __future__ import annotations

import time
import tomllib
from pathlib import Path

import numpy as np

from nsbc_rt.config import MetricsConfig, parse_config
from nsbc_rt.errors import NsbcError
from nsbc_rt.metrics import fourier_similarity, running_prefix, time_similarity
from nsbc_rt.rt.states import State
from nsbc_rt.service.mcap_read import LogReadError, read_run, run_parts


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
    """S_t, S_f and counts of a run from its log.

    The metrics (eq 25) compare the reference with the measured table
    acceleration over the samples the run spent RUNNING (the reference's
    length; up to the first non-finite reading, if a sensor fault ended the
    run with one), in the ``[metrics] band_hz`` of the run's own config (the
    config the log holds; the :class:`~nsbc_rt.config.MetricsConfig` default
    for a log without one).

    Raises
    ------
    RunLogError
        If no part is given or the log holds no (finite) running samples.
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
    if not np.any(running):
        raise RunLogError(f"run {run['run_id']} has no RUNNING samples in its log")
    reference, table = running_prefix(run["reference_accel"], run["table_accel"], running)
    if not table.size:
        raise RunLogError(f"run {run['run_id']} has no finite RUNNING sample in its log")
    summary = {
        "run_id": run["run_id"],
        "S_t": time_similarity(reference, table),
        "S_f": fourier_similarity(reference, table, fs, band),
        "samples": int(run["sample"].size),
        "running_samples": int(np.count_nonzero(running)),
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
            metric_samples=table.size)]
    return summary
