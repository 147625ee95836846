"""MCAP logger of the hard loop's rings (:mod:`nsbc_rt.service.mcap_read` reads its files).

The logger runs in its own process (``python -m nsbc_rt.service.mcap_log --samples RING
--events RING --out DIR [--control BLOCK]``, or :func:`run_logger`). It attaches to the
rings of :mod:`nsbc_rt.rt.ring`, polls them every 20 ms and writes one MCAP file per run.
It never slows the producer down. If it falls more than the ring's capacity behind, it loses
samples, and it counts them.

Protocol. The event ring carries UTF-8 JSON objects. ``run_start`` (``run_id``,
``sample_rate_hz``, ``manifest``, optionally ``t0_unix_ns``) opens a run; the sample ring's
``run_id`` header then equals ``run_id``, and its ``write_count`` restarts at 0.
``run_end`` (``run_id``, ``samples``) closes the run once its ``samples`` rows are on file.
Every other event goes to ``/nsbc/events``. The producer also keeps
``<sample ring>.run.json`` (``schemas/run_file.schema.json``) for a logger that starts
while a run is in progress.

Files. ``DIR/run_<id:06d>.mcap`` is the first part. ``run_<id:06d>_part2.mcap`` and so on
are written by loggers restarted during the run. A reused id gets ``run_<id:06d>-2...``, and
no file is ever overwritten. Before its first chunk, each part holds the metadata record
``nsbc_run`` (run, part, first sample, fs, t0, ...), ``nsbc_manifest`` (the manifest's
scalar fields) and the attachments ``manifest.json`` (the manifest, byte for byte),
``config.toml`` and ``reference.npy`` (float64 (n, 3): accel, vel, disp). A part closed
cleanly also ends with the ``nsbc_summary`` metadata and the summary and index section.
``schemas/`` has every layout.

Channels. ``/nsbc/samples`` carries blocks of ``block_size`` (50) consecutive rows, schema
``nsbc_rt/msg/SampleBlock`` (``ros2msg``), message encoding ``cdr``. Every field is a
``float64[]``, so a block is, per field, a 4-byte length plus 4 bytes of padding, then the raw
little-endian float64 column (one numpy copy encodes it). ``ros2msg`` with ``cdr`` is a
documented pair of the MCAP format registry. Foxglove and ``mcap-ros2-support`` decode it
from the text schema alone. The ``mcap`` CLI lists and checks it, but its ``cat --json``
does not decode ros2msg. The alternatives cost more: a JSON
object of arrays per block would turn 90,000 floats a second into text, about 2.5x the bytes
at 5 kHz, and protobuf needs a compiled descriptor set. Foxglove does not plot a block as a
time series. ``/nsbc/samples_decimated`` (JSON, ``jsonschema``) is there for that: one sample
in D (100 Hz) carrying the maximum latencies over those D samples. ``/nsbc/events`` is JSON.
``log_time`` is ``t0 + k/fs``; for a block it is the time of its first sample.

Durability. Chunks are compressed (zstd by default) and closed at ``chunk_size`` (256 KiB)
or at most ``max_chunk_age_s`` (0.5 s) after the last one. The file is flushed after every
poll, and synced to the disk (``fdatasync``) at most every ``sync_s`` (1 s) after a chunk.
After a SIGKILL, the file is readable up to its last complete chunk
(:func:`~nsbc_rt.service.mcap_read.read_run` tolerates the missing footer and a truncated
tail), and ``nsbc-rt log recover`` (:mod:`nsbc_rt.service.log_recover`) turns it into a
finished MCAP file for any reader. A restarted logger finds the run's earlier parts. It
reads only their last chunks, then opens a new part at the sample after the last one on
disk, so the parts together hold every sample exactly once. For that, the ring must hold
more than ``max_chunk_age_s`` plus the restart time. A part number already taken on disk
(a part another logger left, readable or not) is never reused.

Write errors. When writing a part fails (ENOSPC, EIO, any ``OSError``), the logger writes
the errno into the control block's ``log_fault`` (with ``--control``), logs one line, closes
the file and writes nothing more of that run, but keeps consuming the rings. The next
``run_start`` opens a new file; once its header is written, ``log_fault`` goes back to 0.

Retention. With ``keep_runs`` / ``keep_bytes``, the logger prunes the oldest runs' files
after each run's log is closed (:mod:`nsbc_rt.service.retention`).
"""

from __future__ import annotations

import argparse
import errno
import fcntl
import json
import logging
import os
import re
import struct
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from nsbc_rt.errors import NsbcError
from nsbc_rt.rt.control_block import ControlBlock
from nsbc_rt.rt.ring import F_SAMPLE, FIELD_INDEX, EventRing, SampleRing
from nsbc_rt.service import retention
from nsbc_rt.service.lifeline import DaemonWatch
from nsbc_rt.service.mcap_part import (  # noqa: F401 - re-exported for the logger's users
    COMPRESSION,
    PART_NAME,
    LogError,
    _Decimator,
    _parse_event,
    _PartWriter,
    _resume_point,
    _Run,
    encode_block,
    fresh_base,
    next_part_number,
    sample_block_msgdef,
)
from nsbc_rt.service.mcap_read import (
    LogPart,
    LogReadError,
    read_part,
)

_STATE = FIELD_INDEX["state"]
#: states of the rows that belong to a run (nsbc_rt.rt.states: RUNNING, RAMP_DOWN)
_RUN_STATES = (3.0, 4.0)
log = logging.getLogger(__name__)


# ---------------------------------------------------------------- the logger

class McapLogger:
    """The logger's state between polls; :func:`run_logger` drives it.

    Parameters
    ----------
    ring_path, events_path
        Files of the :class:`SampleRing` and :class:`EventRing` (attached, never created).
    out_dir
        Folder of the MCAP files (created if missing).
    block_size
        Samples per ``/nsbc/samples`` message [-].
    decimated_rate_hz
        Rate of ``/nsbc/samples_decimated`` [Hz].
    chunk_size
        Uncompressed size at which a chunk is closed [bytes].
    max_chunk_age_s
        Longest time samples stay in memory before their chunk is written [s].
    compression
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    sync_s
        Shortest time between two ``fdatasync`` of the part, after a chunk was written [s];
        0 never syncs before the part is closed.
    control_path
        File of the :class:`~nsbc_rt.rt.control_block.ControlBlock` (attached, never
        created): the logger keeps its write error in ``log_fault`` (an errno, 0 while the
        log is well). None: no control block.
    keep_runs, keep_bytes
        Retention (:func:`nsbc_rt.service.retention.prune_runs`) after each run's log is
        closed: the most runs [-] and bytes [bytes] of run files ``out_dir`` keeps; None
        for no limit.

    Raises
    ------
    LogError
        An unknown compression, a size or limit below 1, or ``schemas/`` that do not match
        the ring's fields.
    """

    def __init__(self, ring_path: str | Path, events_path: str | Path, out_dir: str | Path, *,
                 block_size: int = 50, decimated_rate_hz: float = 100.0,
                 chunk_size: int = 256 * 1024, max_chunk_age_s: float = 0.5,
                 compression: str = "zstd", sync_s: float = 1.0,
                 control_path: str | Path | None = None, keep_runs: int | None = None,
                 keep_bytes: int | None = None):
        if compression not in COMPRESSION:
            raise LogError(f"unknown compression {compression!r} (zstd, lz4 or none)")
        if block_size < 1 or decimated_rate_hz <= 0:
            raise LogError("block_size and decimated_rate_hz must be positive")
        if any(v is not None and v < 1 for v in (keep_runs, keep_bytes)):
            raise LogError(f"keep_runs and keep_bytes must be >= 1, not {keep_runs}, "
                           f"{keep_bytes}")
        sample_block_msgdef()  # LogError now, not at the first run, if the schemas are off
        self.ring_path, self.events_path = Path(ring_path), Path(events_path)
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.opts = {"block_size": block_size, "decimated_rate_hz": decimated_rate_hz,
                     "chunk_size": chunk_size, "max_chunk_age_s": max_chunk_age_s,
                     "compression": compression, "sync_s": sync_s}
        self.control_path = None if control_path is None else Path(control_path)
        self.control: ControlBlock | None = None
        self.keep_runs, self.keep_bytes = keep_runs, keep_bytes
        self.samples: SampleRing | None = None
        self.events: EventRing | None = None
        self.run: _Run | None = None
        self.part: _PartWriter | None = None
        self.cursor = self.ev_cursor = 0
        self.idle: deque = deque(maxlen=256)  # events between runs, written into the next run
        self.files: list[Path] = []
        self.log_fault = 0  # the errno of the last write error, 0 once a part was written
        self._opening: Path | None = None
        self._inodes: tuple[int, int] | None = None
        self._next_check = 0.0

    # -- rings
    def attach(self) -> bool:
        """Try once to attach both rings; True on success."""
        self.detach()
        try:
            self.samples = SampleRing(self.ring_path)
            self.events = EventRing(self.events_path)
            self._inodes = (os.stat(self.ring_path).st_ino, os.stat(self.events_path).st_ino)
        except (FileNotFoundError, ValueError) as exc:
            log.debug("rings not ready: %s", exc)
            self.detach()
            return False
        self._attach_control()
        return True

    def _attach_control(self) -> None:
        if self.control_path is None or self.control is not None:
            return
        try:
            self.control = ControlBlock(self.control_path)
        except (OSError, ValueError) as exc:
            log.warning("control block %s: %s; write errors are not reported in log_fault",
                        self.control_path, exc)
            self.control_path = None  # warned once; the logger goes on without it

    def detach(self) -> None:
        """Unmap the rings and the control block (never unlinks them)."""
        for ring in (self.samples, self.events, self.control):
            if ring is not None:
                ring.close()
        self.samples = self.events = self.control = None

    # -- write errors
    def _set_fault(self, code: int) -> None:
        """Keep ``code`` (an errno, or 0) in the control block's ``log_fault``."""
        self.log_fault = code
        if self.control is not None:
            self.control.set("log_fault", code)

    def _write_failed(self, exc: OSError, part: _PartWriter | None = None) -> None:
        """A write of ``part`` (default: the current part) failed: report it in one line
        and in ``log_fault``, close the file, skip the rest of the run.

        The logger goes on consuming the rings; the next ``run_start`` opens a new file.
        """
        if part is None:
            part, self.part = self.part, None
        path = part.path if part is not None else self._opening
        self._opening = None
        code = exc.errno if exc.errno else errno.EIO
        self._set_fault(code)
        if part is not None:
            part.abandon()
        run = part.run if part is not None else self.run
        what = f"run {run.run_id}" if run is not None else "log"
        log.error("%s: writing %s failed: %s (errno %d); the rest of this run is not logged, "
                  "log_fault = %d; the next run_start opens a new file", what, path,
                  exc.strerror or exc, code, code)

    def _rings_ok(self) -> bool:
        """False once the rings were removed or replaced (a new daemon: this logger is done)."""
        now = time.monotonic()
        if now < self._next_check:
            return True
        self._next_check = now + 1.0
        try:
            if self._inodes == (os.stat(self.ring_path).st_ino, os.stat(self.events_path).st_ino):
                return True
        except FileNotFoundError:
            pass
        log.warning("the rings were removed or replaced: stopping")
        self._close_run("rings removed or replaced")
        return False

    # -- runs
    def _run_file(self) -> dict | None:
        try:
            info = json.loads(Path(f"{self.ring_path}.run.json").read_text())
        except (OSError, ValueError):
            return None
        return info if isinstance(info, dict) else None

    def start(self) -> None:
        """Find the run in progress (run file, else the event ring) and resume it."""
        ring, ev = self.samples, self.events
        oldest = max(0, ev.write_count - ev.capacity)
        self.ev_cursor, start_seq = oldest, None
        info = None
        msgs, end, _ = ev.read(oldest)
        for i, raw in enumerate(msgs):
            e, _ = _parse_event(raw)
            if e.get("type") == "run_start" and e.get("run_id") == ring.run_id:
                info, start_seq = e, end - len(msgs) + i
        if info is None:
            info = self._run_file()
            if info is not None and info.get("run_id") != ring.run_id:
                info = None
        try:
            run = _Run.from_event(info) if info is not None else None
        except (KeyError, TypeError, ValueError, OSError):
            log.warning("cannot use run description %r", info)
            run = None
        prev = self._previous_parts(run) if run else []
        if run is None or any(p.ended for p in prev):
            self.ev_cursor = ev.write_count  # nothing to resume: wait for the next run
            return
        try:
            if prev:
                run.base = re.sub(r"_part\d+$", "", prev[0].path.stem)
                run.t0_ns, run.t0_source = int(prev[0].run["t0_unix_ns"]), "previous_part"
                points = [_resume_point(p) for p in prev]
                first, ev_next = max(s for s, _ in points), max(e for _, e in points)
                self.ev_cursor = ev_next if ev_next <= ev.write_count else oldest
                self._open(run, next_part_number(self.out_dir, run.base), first,
                           [p.path.name for p in prev])
            else:
                run.base = fresh_base(self.out_dir, run.run_id)
                self.ev_cursor = start_seq if start_seq is not None else oldest
                self._open(run, 1, 0, [])
        except OSError as exc:
            self._write_failed(exc)
            return
        log.info("resuming run %d in %s from sample %d", run.run_id, self.part.path.name,
                 self.cursor)

    def _previous_parts(self, run: _Run) -> list[LogPart]:
        """Parts on disk of ``run`` (same run key), of its latest base name."""
        parts: dict[str, list[LogPart]] = {}
        for path in self.out_dir.glob(f"run_{run.run_id:06d}*.mcap"):
            if not PART_NAME.fullmatch(path.stem):
                continue  # e.g. a file written by nsbc-rt log recover
            try:
                part = read_part(path, tail=True)
            except (LogReadError, OSError, struct.error):
                continue
            if part.run.get("run_key") == run.key:
                parts.setdefault(re.sub(r"_part\d+$", "", path.stem), []).append(part)
        if not parts:
            return []
        def rank(base: str) -> int:
            m = re.search(r"-(\d+)$", base)
            return int(m.group(1)) if m else 1
        return parts[max(parts, key=rank)]

    def _open(self, run: _Run, part_no: int, first: int, previous: list[str]) -> None:
        """Open part ``part_no`` of ``run`` from sample ``first``; a name already taken
        (a part left by an earlier logger) moves on to the next free one.

        Raises
        ------
        OSError
            The file cannot be written; ``self.run`` is ``run`` and ``self.part`` None, so
            the run is skipped.
        """
        ring = self.samples
        if run.t0_ns is None:
            count = ring.write_count if ring.run_id == run.run_id else 0
            run.t0_ns = time.time_ns() - round(count * 1e9 / run.sample_rate_hz)
            run.t0_source = "estimated"
        self.run, self.cursor, self.part = run, first, None
        while True:
            path = self.out_dir / (f"{run.base}.mcap" if part_no == 1 else
                                   f"{run.base}_part{part_no}.mcap")
            self._opening = path
            try:
                self.part = _PartWriter(path, run, part_no, first, self.opts)
                break
            except FileExistsError:
                log.warning("%s exists already (left by an earlier logger): not touched",
                            path.name)
                if part_no == 1:
                    run.base = fresh_base(self.out_dir, run.run_id)
                else:
                    part_no = next_part_number(self.out_dir, run.base)
        self._opening = None
        self.files.append(path)
        if previous:
            self.part.note("part", part=part_no, first_sample=first, previous_parts=previous)
        for message in self.part.pending_errors:
            self.part.note("error", message=message)
        for seq, ev, data, t in self.idle:
            self.part.event(ev, data, seq + 1, t)
        self.idle.clear()
        self.part.file.flush()
        if self.log_fault:
            log.info("run %d: %s is written; log_fault cleared", run.run_id, path.name)
            self._set_fault(0)
        log.info("run %d: writing %s", run.run_id, path)

    def _close_run(self, reason: str, run_end: dict | None = None) -> None:
        part, run = self.part, self.run
        self.part = self.run = None
        if part is not None:
            try:
                part.close(reason, run_end)
            except OSError as exc:
                self._write_failed(exc, part)
        if run is not None:
            self._prune(run.run_id)

    def _prune(self, run_id: int) -> None:
        """Apply the retention policy, keeping run ``run_id`` (whose log just closed)."""
        if self.keep_runs is None and self.keep_bytes is None:
            return
        retention.prune_runs(self.out_dir, keep_runs=self.keep_runs,
                             keep_bytes=self.keep_bytes, protect=(run_id,))

    # -- polling
    def poll(self) -> bool:
        """Read what the rings hold since the last poll and write it; False when the rings
        are gone."""
        if not self._rings_ok():
            return False
        try:
            self._drain()
            if self.part is not None:
                self.part.flush()
        except OSError as exc:
            self._write_failed(exc)
        return True

    def _drain(self) -> None:
        msgs, end, dropped = self.events.read(self.ev_cursor)
        if dropped:
            log.warning("%d events dropped", dropped)
            if self.part is not None:
                self.part.events_dropped += dropped
                self.part.note("events_dropped", count=dropped)
        for i, raw in enumerate(msgs):
            seq = end - len(msgs) + i
            self._on_event(seq, raw)
            self.ev_cursor = seq + 1
        self._pull()

    def _on_event(self, seq: int, raw: bytes) -> None:
        ev, data = _parse_event(raw)
        kind = ev.get("type")
        if kind == "run_start":
            try:
                run = _Run.from_event(ev)
            except (KeyError, TypeError, ValueError, OSError):
                run = None
            if run is not None and (self.run is None or run.key != self.run.key):
                self._close_run(f"new run_start (run {run.run_id})")
                run.base = fresh_base(self.out_dir, run.run_id)
                self._open(run, 1, 0, [])
        if self.run is None:
            self.idle.append((seq, ev, data, time.time_ns()))
            return
        if self.part is None:  # this run's log failed: its events are not written
            if kind == "run_end" and ev.get("run_id") == self.run.run_id:
                self._close_run("run_end")
            return
        if kind == "run_end" and ev.get("run_id") == self.run.run_id:
            self._pull()
            samples = ev.get("samples")
            if isinstance(samples, int) and self.cursor < samples:
                self.part.lost(self.cursor, samples - self.cursor)
                self.cursor = samples
            self.part.event(ev, data, seq + 1)
            self._close_run("run_end", ev)
            return
        self.part.event(ev, data, seq + 1)

    def _pull(self) -> None:
        run, ring = self.run, self.samples
        if run is None:
            return
        if ring.run_id != run.run_id:
            if run.seen_in_ring:
                if self.part is not None:
                    self.part.note("error", message=f"sample ring reset to run {ring.run_id} "
                                                    "without run_end")
                self._close_run("ring reset")
            return
        run.seen_in_ring = True
        if self.part is None:  # this run's log failed: keep up with the ring, write nothing
            self.cursor = max(self.cursor, ring.write_count)
            return
        rows, nxt, dropped = ring.read(self.cursor)
        if ring.run_id != run.run_id:
            return  # reset while we copied: these rows may be the next run's
        if dropped:
            self.part.lost(self.cursor, dropped)
        # a run is its RUNNING and RAMP_DOWN rows: the first row in another state is
        # the loop back at rest after the run; it and what follows are not logged
        after = np.flatnonzero(~np.isin(rows[:, _STATE], _RUN_STATES))
        if after.size:
            nxt = int(rows[after[0], F_SAMPLE])
            rows = rows[: after[0]]
        self.cursor = nxt
        self.part.add_rows(rows, self.ev_cursor)

    def close(self, reason: str = "logger stopped") -> None:
        """Write what the rings still hold, finish the open file, detach."""
        if self.part is not None and self.samples is not None:
            try:
                self._drain()
            except OSError as exc:
                self._write_failed(exc)
        self._close_run(reason)
        self.detach()


def run_logger(ring_path: str | Path, events_path: str | Path, out_dir: str | Path,
               stop_event: Any = None, *, poll_s: float = 0.02,
               attach_timeout_s: float | None = None, **options: Any) -> list[Path]:
    """Log the rings to MCAP files until ``stop_event`` is set.

    Parameters
    ----------
    ring_path, events_path, out_dir
        See :class:`McapLogger`; ``options`` are its keyword arguments.
    stop_event
        Anything with ``is_set()`` and ``wait(timeout)`` (``threading.Event``,
        ``multiprocessing.Event``); None runs until the process is killed.
    poll_s
        Polling period [s].
    attach_timeout_s
        How long to wait for the rings to appear [s]; None waits forever.

    Returns
    -------
    list of Path
        The files written.
    """
    stop = stop_event if stop_event is not None else threading.Event()
    logger = McapLogger(ring_path, events_path, out_dir, **options)
    deadline = None if attach_timeout_s is None else time.monotonic() + attach_timeout_s
    with open(logger.out_dir / ".mcap_log.lock", "a") as lock:
        while True:  # one logger per folder: a second one waits (the kernel frees a dead one's)
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                log.debug("%s is locked by another logger", lock.name)
            if stop.wait(0.1):
                return []
        while not logger.attach():
            if deadline is not None and time.monotonic() > deadline:
                raise LogError(f"rings {ring_path} / {events_path} did not appear within "
                               f"{attach_timeout_s} s")
            if stop.wait(0.1):
                return []
        log.info("attached to %s and %s; writing to %s", ring_path, events_path, out_dir)
        try:
            logger.start()
            next_poll = time.monotonic()
            while not stop.is_set() and logger.poll():
                next_poll = max(next_poll + poll_s, time.monotonic())
                stop.wait(max(0.0, next_poll - time.monotonic()))
        finally:
            logger.close()
    return logger.files


class _SignalFlag:
    """A stop flag a signal handler may set (``threading.Event.set`` takes a lock the
    interrupted thread may hold); ``wait`` sleeps, so stopping takes up to one poll."""

    def __init__(self, lifeline: DaemonWatch | None = None) -> None:
        self.flag = False
        self.lifeline = lifeline

    def set(self, *_: Any) -> None:
        self.flag = True

    def is_set(self) -> bool:
        if not self.flag and self.lifeline is not None and self.lifeline.ended():
            self.flag = True
        return self.flag

    def wait(self, timeout: float) -> bool:
        if not self.is_set():
            time.sleep(timeout)
        return self.is_set()


def main(argv: list[str] | None = None) -> int:
    """``python -m nsbc_rt.service.mcap_log``: run the logger until SIGTERM/SIGINT."""
    import signal

    parser = argparse.ArgumentParser(prog="python -m nsbc_rt.service.mcap_log",
                                     description="Log nsbc-rt rings to MCAP files.")
    parser.add_argument("--samples", required=True, help="sample ring file")
    parser.add_argument("--events", required=True, help="event ring file")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--control", default=None,
                        help="control block file: the logger reports write errors in log_fault")
    parser.add_argument("--block-size", type=int, default=50, help="samples per message")
    parser.add_argument("--decimated-hz", type=float, default=100.0)
    parser.add_argument("--chunk-kib", type=int, default=256)
    parser.add_argument("--max-chunk-age", type=float, default=0.5, help="[s]")
    parser.add_argument("--compression", choices=sorted(COMPRESSION), default="zstd")
    parser.add_argument("--sync", type=float, default=1.0, metavar="S",
                        help="fdatasync the part at most every S seconds, 0: only at its end")
    parser.add_argument("--keep-runs", type=int, default=None,
                        help="after each run, prune the oldest runs beyond this many")
    parser.add_argument("--keep-bytes", type=int, default=None,
                        help="after each run, prune the oldest runs beyond this many bytes")
    parser.add_argument("--poll-ms", type=float, default=20.0)
    parser.add_argument("--attach-timeout", type=float, default=None, help="[s]")
    parser.add_argument("--daemon-pid", type=int, default=None,
                        help="when this process (the daemon) and --loop-pid have died, "
                             "drain the rings and leave")
    parser.add_argument("--loop-pid", type=int, default=None, help="the hard loop")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="mcap_log: %(levelname)s %(message)s")
    stop = _SignalFlag(None if args.daemon_pid is None else
                       DaemonWatch(args.daemon_pid, args.loop_pid))
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, stop.set)
    try:
        run_logger(args.samples, args.events, args.out, stop, poll_s=args.poll_ms / 1e3,
                   attach_timeout_s=args.attach_timeout, block_size=args.block_size,
                   decimated_rate_hz=args.decimated_hz, chunk_size=args.chunk_kib * 1024,
                   max_chunk_age_s=args.max_chunk_age, compression=args.compression,
                   sync_s=args.sync, control_path=args.control, keep_runs=args.keep_runs,
                   keep_bytes=args.keep_bytes)
    except NsbcError as exc:
        print(f"mcap_log: {exc}", file=sys.stderr)
        return exc.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())
