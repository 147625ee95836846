"""Retention of the run folder: prune the oldest runs beyond ``[daemon] keep_runs`` and
``keep_bytes``.

A run's files in the folder are its plan ``run-<id>.plan.npz``, its manifest
``run-<id>.manifest.json`` and its MCAP files ``run_<id:06d>*.mcap`` (every part, a reused
id's ``run_<id:06d>-2...``, the output of ``nsbc-rt log recover``). Runs are ordered by id
(the daemon numbers them upwards). The logger (:mod:`nsbc_rt.service.mcap_log`) calls
:func:`prune_runs` after each run's log is closed. Other files are never touched. Not
real-time.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

from nsbc_rt.errors import NsbcError

#: the files of run ``id``: plan and manifest (``run-<id>.``), MCAP files (``run_<id>``)
_RUN_FILE = re.compile(r"run-(\d+)\.(?:plan\.npz|manifest\.json)|run_(\d+)(?:[-_.].*)?\.mcap")
_MIB = 1024 * 1024
log = logging.getLogger(__name__)


class RetentionError(NsbcError, ValueError):
    """An impossible retention policy (a limit below 1)."""

    exit_code = 2


@dataclass(frozen=True)
class RunFiles:
    """The files of one run in the run folder.

    Attributes
    ----------
    run_id
        The run's id [-].
    files
        Its files, sorted by name.
    size
        Their total size [bytes].
    """

    run_id: int
    files: tuple[Path, ...]
    size: int


def runs_in(run_dir: str | Path) -> list[RunFiles]:
    """The runs with files in ``run_dir``, oldest (smallest id) first; [] if it is missing."""
    found: dict[int, list[tuple[Path, int]]] = {}
    try:
        entries = list(Path(run_dir).iterdir())
    except FileNotFoundError:
        return []
    for path in entries:
        m = _RUN_FILE.fullmatch(path.name)
        if m is None:
            continue
        try:
            st = path.lstat()
        except FileNotFoundError:
            continue  # removed while we looked
        if path.is_symlink() or not path.is_file():
            continue
        found.setdefault(int(m.group(1) or m.group(2)), []).append((path, st.st_size))
    return [RunFiles(run_id, tuple(sorted(p for p, _ in files)), sum(n for _, n in files))
            for run_id, files in sorted(found.items())]


def plan_pruning(runs: list[RunFiles], *, keep_runs: int | None, keep_bytes: int | None,
                 protect: tuple[int, ...] = ()) -> list[RunFiles]:
    """The runs to remove, oldest first, so that at most ``keep_runs`` runs and
    ``keep_bytes`` bytes remain.

    The newest run (largest id) and the runs in ``protect`` are never removed, even when
    the rest cannot be brought under the limits.

    Parameters
    ----------
    runs
        The folder's runs, oldest first (:func:`runs_in`).
    keep_runs
        Most runs to keep [-] (>= 1), None for no limit.
    keep_bytes
        Most bytes of run files to keep [bytes] (>= 1), None for no limit.
    protect
        Ids of runs to keep whatever the limits (the run being logged or loaded).

    Raises
    ------
    RetentionError
        If a limit is below 1.
    """
    for name, limit in (("keep_runs", keep_runs), ("keep_bytes", keep_bytes)):
        if limit is not None and (isinstance(limit, bool) or limit < 1):
            raise RetentionError(f"{name} must be >= 1 (or None for no limit), not {limit!r}")
    if not runs:
        return []
    kept = set(protect) | {runs[-1].run_id}
    count, total = len(runs), sum(r.size for r in runs)
    doomed = []
    for run in runs:
        over_count = keep_runs is not None and count > keep_runs
        over_bytes = keep_bytes is not None and total > keep_bytes
        if not (over_count or over_bytes):
            break
        if run.run_id in kept:
            continue
        doomed.append(run)
        count, total = count - 1, total - run.size
    return doomed


def prune_runs(run_dir: str | Path, *, keep_runs: int | None, keep_bytes: int | None,
               protect: tuple[int, ...] = ()) -> list[RunFiles]:
    """Remove the oldest runs' files from ``run_dir`` beyond the policy; one log line per
    run removed (logger ``nsbc_rt.service.retention``, level INFO).

    Parameters are those of :func:`plan_pruning`. A file that cannot be removed is named
    in a warning and left; the others go on.

    Returns
    -------
    list of RunFiles
        The runs removed, oldest first.
    """
    runs = runs_in(run_dir)
    doomed = plan_pruning(runs, keep_runs=keep_runs, keep_bytes=keep_bytes, protect=protect)
    count, total = len(runs), sum(r.size for r in runs)
    for run in doomed:
        for path in run.files:
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                log.warning("retention: cannot remove %s: %s", path, exc.strerror or exc)
        count, total = count - 1, total - run.size
        log.info("retention: pruned run %d (%d files, %.1f MiB); %d runs, %.1f MiB left "
                 "(keep_runs = %s, keep_bytes = %s)", run.run_id, len(run.files),
                 run.size / _MIB, count, total / _MIB, keep_runs, keep_bytes)
    return doomed
