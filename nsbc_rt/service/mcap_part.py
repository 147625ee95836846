"""One MCAP file of a run: the encoding of sample blocks, the part names and the part writer.

:class:`_PartWriter` writes one part file of a run (metadata, attachments,
sample blocks, decimated samples, events) for the logger of
:mod:`nsbc_rt.service.mcap_log`, which documents the file layout;
:func:`fresh_base` and :func:`next_part_number` pick names no file has.  Not
real-time: it runs in the logger process.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from nsbc_rt.errors import NsbcError
from nsbc_rt.rt.ring import F_SAMPLE, FIELD_INDEX, N_FIELDS, SAMPLE_FIELDS
from nsbc_rt.service.mcap_read import (
    CDR_LE,
    DECIMATED_TOPIC,
    EVENTS_TOPIC,
    FORMAT,
    SAMPLES_TOPIC,
    SCHEMA_DIR,
    LogPart,
)

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
               "none": CompressionType.NONE}
_MAX_FIELDS = [FIELD_INDEX["wake_latency_us"], FIELD_INDEX["compute_us"]]
_INT_FIELDS = {"sample", "state", "fault_flags", "overruns"}
_U32 = 0xFFFFFFFF
log = logging.getLogger(__name__)


class LogError(NsbcError, RuntimeError):
    """The logger cannot run (rings missing or incompatible, schema files missing)."""


# ---------------------------------------------------------------- encoding

def encode_block(rows: np.ndarray) -> bytes:
    """CDR bytes of a ``SampleBlock`` of ``rows`` (n, N_FIELDS) float64 (see the .msg)."""
    n = rows.shape[0]
    buf = np.empty((N_FIELDS, n + 1), dtype="<f8")
    buf.view("<i8")[:, 0] = n  # uint32 length + 4 zero bytes aligning the float64s to 8
    buf[:, 1:] = rows.T
    return CDR_LE + buf.tobytes()


def _schema_file(name: str) -> bytes:
    try:
        return (SCHEMA_DIR / name).read_bytes()
    except FileNotFoundError:
        raise LogError(f"schema file {SCHEMA_DIR / name} is missing (package data not "
                       "installed?)") from None


def sample_block_msgdef() -> str:
    """The ``ros2msg`` text of ``/nsbc/samples``, checked against ``SAMPLE_FIELDS``."""
    text = _schema_file("SampleBlock.msg").decode()
    names = tuple(m.group(1) for m in re.finditer(r"^float64\[\]\s+(\w+)", text, re.M))
    if names != SAMPLE_FIELDS:
        raise LogError("schemas/SampleBlock.msg does not match ring.SAMPLE_FIELDS")
    return text


def _finite(value: Any) -> Any:
    """``value`` with NaN/inf floats replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def _parse_event(raw: bytes) -> tuple[dict, bytes]:
    """(event, bytes to store): verbatim when it is strict JSON, else made strict."""
    def strict(_constant: str) -> None:
        raise ValueError("non-finite number")
    try:
        event = json.loads(raw, parse_constant=strict)
        if isinstance(event, dict):
            return event, raw
    except ValueError:
        try:
            event = _finite(json.loads(raw))
        except ValueError:
            event = None
        if isinstance(event, dict):
            return event, json.dumps(event).encode()
    event = {"type": "invalid_event", "source": "logger",
             "raw": raw.decode("utf-8", "replace")}
    return event, json.dumps(event).encode()


def _resume_point(part: LogPart) -> tuple[int, int]:
    """(next sample, next event count) after what ``part`` holds."""
    if part.blocks:
        next_sample = int(part.blocks[-1][-1, F_SAMPLE]) + 1
    else:
        next_sample = int(part.run.get("first_sample", 0))
    seqs = [s for s, _, _ in part.events] + part.block_seqs[-1:]
    return next_sample, max(seqs, default=0)


# ---------------------------------------------------------------- file names

#: names of the parts the logger writes: ``run_<id:06d>[-<n>][_part<k>]`` (stem)
PART_NAME = re.compile(r"run_\d{6,}(?:-\d+)?(?:_part\d+)?")


def fresh_base(out_dir: Path, run_id: int) -> str:
    """The first base name of run ``run_id`` with no part in ``out_dir``: ``run_<id:06d>``,
    then ``run_<id:06d>-2`` ... (a reused run id)."""
    n = 1
    while True:
        base = f"run_{run_id:06d}" + (f"-{n}" if n > 1 else "")
        if not (out_dir / f"{base}.mcap").exists() and not any(
                out_dir.glob(f"{base}_part*.mcap")):
            return base
        n += 1


def next_part_number(out_dir: Path, base: str) -> int:
    """One more than the highest part number of ``base`` in ``out_dir``, readable or not."""
    numbers = [1 if m.group(1) is None else int(m.group(1))
               for p in out_dir.glob(f"{base}*.mcap")
               if (m := re.fullmatch(re.escape(base) + r"(?:_part(\d+))?", p.stem))]
    return max(numbers, default=0) + 1


# ---------------------------------------------------------------- writing

@dataclass
class _Run:
    run_id: int
    sample_rate_hz: float
    manifest_path: str
    key: str
    start: dict
    t0_ns: int | None = None
    t0_source: str = "producer"
    base: str = ""
    seen_in_ring: bool = False

    @classmethod
    def from_event(cls, ev: dict) -> _Run:
        """The run a ``run_start`` event or the run file describes: fs from the manifest when
        the description lacks it, t0 from ``t0_unix_ns`` or ``wall_time`` [s] at ``sample``."""
        run_id, manifest = int(ev["run_id"]), str(ev["manifest"])
        fs = float(ev.get("sample_rate_hz") or
                   json.loads(Path(manifest).read_bytes())["sample_rate_hz"])
        t0 = ev.get("t0_unix_ns")
        if t0 is None and isinstance(ev.get("wall_time"), (int, float)):
            t0 = (ev["wall_time"] - float(ev.get("sample", 0)) / fs) * 1e9
        return cls(run_id, fs, manifest, f"{run_id}/{manifest}", dict(ev),
                   None if t0 is None else round(t0))

    def time_ns(self, sample: float) -> int:
        """log_time of sample ``sample`` [ns]."""
        return max(0, self.t0_ns + round(sample * 1e9 / self.sample_rate_hz))


class _Decimator:
    """One row in D, with the max latencies over the D rows ending at it."""

    def __init__(self, factor: int):
        self.factor = factor
        self.carry_seg, self.carry = -1, np.full(len(_MAX_FIELDS), -np.inf)

    def __call__(self, rows: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        s = rows[:, F_SAMPLE].astype(np.int64)
        seg = (s + self.factor - 1) // self.factor
        starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
        maxes = np.maximum.reduceat(rows[:, _MAX_FIELDS], starts, axis=0)
        if seg[0] == self.carry_seg:
            maxes[0] = np.maximum(maxes[0], self.carry)
        ends = np.r_[starts[1:], len(s)] - 1
        done = s[ends] % self.factor == 0
        self.carry_seg, self.carry = (-1, self.carry) if done[-1] else (seg[-1], maxes[-1])
        return [(rows[e], maxes[j]) for j, e in enumerate(ends) if done[j]]


class _PartWriter:
    """One MCAP part file being written.

    The file is created with ``O_EXCL`` (``FileExistsError`` if the name is taken). Every
    method that writes may raise ``OSError`` (disk full, I/O error); the part is then
    finished: :meth:`abandon` closes the file and leaves on disk what the OS holds.
    """

    def __init__(self, path: Path, run: _Run, part: int, first_sample: int, opts: dict):
        self.path, self.run = path, run
        self.block_size = opts["block_size"]
        self.max_age = opts["max_chunk_age_s"]
        self.pending = np.empty((0, N_FIELDS))
        self.written = self.dropped = self.events_dropped = 0
        self.first: int | None = None
        self.last: int | None = None
        self.unflushed, self.last_flush = 0, time.monotonic()
        self.event_seq = 0  # events consumed when the last block was written
        self.pending_errors: list[str] = []  # problems to note once the channels exist
        self.decimate = _Decimator(max(1, round(run.sample_rate_hz / opts["decimated_rate_hz"])))
        self.sync_s = opts.get("sync_s", 0.0)
        self.last_sync = time.monotonic()
        self.file = open(path, "xb")  # noqa: SIM115 - closed in close() or abandon()
        try:
            self._start(part, first_sample, opts)
        except BaseException:
            self.abandon()
            raise

    def _start(self, part: int, first_sample: int, opts: dict) -> None:
        """Header, metadata, attachments, schemas and channels; flushed to the OS."""
        run, fs = self.run, self.run.sample_rate_hz
        w = self.writer = Writer(self.file, chunk_size=opts["chunk_size"],
                                 compression=COMPRESSION[opts["compression"]])
        w.start(profile="", library=f"nsbc-rt mcap_log ({FORMAT})")
        w.add_metadata("nsbc_run", {
            "format": FORMAT, "run_id": str(run.run_id), "run_key": run.key, "part": str(part),
            "first_sample": str(first_sample), "sample_rate_hz": repr(fs),
            "t0_unix_ns": str(run.t0_ns), "t0_source": run.t0_source,
            "manifest_path": run.manifest_path, "block_size": str(self.block_size),
            "fields": ",".join(SAMPLE_FIELDS), "decimation": str(self.decimate.factor),
            "run_start": json.dumps(run.start), "logger": f"pid {os.getpid()}"})
        self._manifest()
        ids = [w.register_schema("nsbc_rt/msg/SampleBlock", "ros2msg",
                                 sample_block_msgdef().encode()),
               w.register_schema("nsbc_rt.SampleDecimated", "jsonschema",
                                 _schema_file("samples_decimated.schema.json")),
               w.register_schema("nsbc_rt.Event", "jsonschema",
                                 _schema_file("events.schema.json"))]
        self.ch_samples = w.register_channel(SAMPLES_TOPIC, "cdr", ids[0], {
            "fields": ",".join(SAMPLE_FIELDS), "block_size": str(self.block_size)})
        self.ch_decimated = w.register_channel(DECIMATED_TOPIC, "json", ids[1], {
            "decimation": str(self.decimate.factor),
            "rate_hz": repr(fs / self.decimate.factor)})
        self.ch_events = w.register_channel(EVENTS_TOPIC, "json", ids[2])
        self.file.flush()

    def _manifest(self) -> None:
        w, run = self.writer, self.run
        try:
            data = Path(run.manifest_path).read_bytes()
            manifest = json.loads(data)
            if not isinstance(manifest, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as exc:
            self.pending_errors.append(f"manifest {run.manifest_path}: {exc}")
            return
        ctime = os.stat(run.manifest_path).st_mtime_ns
        w.add_attachment(ctime, run.t0_ns, "manifest.json", "application/json", data)
        if isinstance(manifest.get("config_toml"), str):
            w.add_attachment(ctime, run.t0_ns, "config.toml", "application/toml",
                             manifest["config_toml"].encode())
        ref = manifest.get("reference")
        try:
            arr = np.column_stack([np.asarray(ref.get(k, ref.get(f"reference_{k}")), dtype="<f8")
                                   for k in ("accel", "vel", "disp")])
            buf = io.BytesIO()
            np.save(buf, arr)
            w.add_attachment(ctime, run.t0_ns, "reference.npy", "application/x-npy",
                             buf.getvalue())
        except (AttributeError, TypeError, ValueError):
            self.pending_errors.append("manifest has no reference accel/vel/disp arrays")
        flat = {}
        for key, value in manifest.items():
            if key not in ("reference", "config_toml"):
                text = value if isinstance(value, str) else json.dumps(value)
                if len(text) <= 4096:
                    flat[key] = text
        w.add_metadata("nsbc_manifest", flat)

    def event(self, ev: dict, data: bytes, seq: int = 0, log_time: int | None = None) -> None:
        """Write an event: ``seq`` = ring count + 1 for a producer event, 0 for the logger's."""
        if log_time is None:
            r = self.run
            sample = ev.get("sample")
            if isinstance(sample, (int, float)) and math.isfinite(sample):
                log_time = r.time_ns(sample)
            elif isinstance(ev.get("time_s"), (int, float)) and math.isfinite(ev["time_s"]):
                log_time = r.time_ns(ev["time_s"] * r.sample_rate_hz)
            else:
                log_time = time.time_ns()
        self.writer.add_message(self.ch_events, log_time, data, log_time, seq & _U32)
        self.unflushed += 1

    def note(self, kind: str, **fields: Any) -> None:
        """Write a logger event ``logger_<kind>``."""
        ev = {"type": f"logger_{kind}", "source": "logger", **fields}
        self.event(ev, json.dumps(_finite(ev)).encode())

    def lost(self, first: int, count: int) -> None:
        """Record ``count`` samples from ``first`` on as dropped."""
        self.dropped += count
        self.note("dropped", first=first, count=count, total=self.dropped)
        log.warning("%s: %d samples dropped from %d", self.path.name, count, first)

    def add_rows(self, rows: np.ndarray, event_seq: int) -> None:
        """Queue ``rows`` (n, N_FIELDS) in sample order; write full blocks and decimated rows."""
        if rows.shape[0] == 0:
            return
        self.event_seq = event_seq
        if self.first is None:
            self.first = int(rows[0, F_SAMPLE])
        self.last = int(rows[-1, F_SAMPLE])
        self.written += rows.shape[0]
        for row, maxes in self.decimate(rows):
            msg = {name: (int(v) if name in _INT_FIELDS else v) if math.isfinite(v) else None
                   for name, v in zip(SAMPLE_FIELDS, row.tolist(), strict=True)}
            msg["wake_latency_us_max"], msg["compute_us_max"] = _finite(maxes.tolist())
            t = self.run.time_ns(row[F_SAMPLE])
            self.writer.add_message(self.ch_decimated, t, json.dumps(msg).encode(), t)
        self.pending = np.concatenate([self.pending, rows]) if self.pending.size else rows
        while self.pending.shape[0] >= self.block_size:
            self._block(self.block_size)

    def _block(self, n: int) -> None:
        block, self.pending = self.pending[:n], self.pending[n:]
        t = self.run.time_ns(block[0, F_SAMPLE])
        self.writer.add_message(self.ch_samples, t, encode_block(block), t,
                                self.event_seq & _U32)
        self.unflushed += 1

    def flush(self) -> None:
        """Push finished chunks to the OS; close the open chunk when it is old enough.

        With ``sync_s`` > 0, the file's data also goes to the disk (``fdatasync``) after a
        chunk was written, at most once every ``sync_s`` seconds: a power cut then loses
        at most about ``max_chunk_age_s + sync_s`` of samples, and a file system that only
        finds out at write-back that it is full reports it here.

        Raises
        ------
        OSError
            The write or the sync failed (ENOSPC, EIO ...); the part cannot go on.
        """
        now = time.monotonic()
        if self.pending.shape[0] or self.unflushed:
            if now - self.last_flush >= self.max_age:
                if self.pending.shape[0]:
                    self._block(self.pending.shape[0])
                self.writer.flush()  # ends the chunk and flushes the file
                self.unflushed, self.last_flush = 0, now
                if self.sync_s > 0 and now - self.last_sync >= self.sync_s:
                    os.fdatasync(self.file.fileno())
                    self.last_sync = now
                return
        self.file.flush()

    def close(self, reason: str, run_end: dict | None = None) -> None:
        """Write the summary and the footer; fsync and close."""
        if self.pending.shape[0]:
            self._block(self.pending.shape[0])
        summary = {"samples_written": self.written, "first_sample": self.first,
                   "last_sample": self.last, "dropped_samples": self.dropped,
                   "dropped_events": self.events_dropped, "ended": run_end is not None,
                   "reason": reason}
        self.note("summary", **summary)
        md = {k: "" if v is None else str(v).lower() if isinstance(v, bool) else str(v)
              for k, v in summary.items()}
        md["run_end"] = json.dumps(run_end) if run_end else ""
        self.writer.add_metadata("nsbc_summary", md)
        self.writer.finish()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        log.info("%s closed (%s): %d samples, %d dropped", self.path.name, reason,
                 self.written, self.dropped)

    def abandon(self) -> None:
        """Close the file after a write error, writing nothing more (what the OS already
        holds stays: ``nsbc-rt log recover`` reads it)."""
        try:
            self.file.close()  # flushes the buffer: fails again on a full disk, closes anyway
        except OSError:
            pass


