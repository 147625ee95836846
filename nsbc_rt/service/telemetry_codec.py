"""Wire format of the telemetry: key expressions, the binary sample batch and the JSON
messages, with their encoders and decoders.

The publisher (:mod:`nsbc_rt.service.telemetry`) encodes with :func:`encode_batch` and serves
:func:`telemetry_schema`.  A subscriber needs only this module: :func:`key_expressions`
names the keys of a rig, :func:`decode_header` and :func:`decode_batch` read a
``nsbc/<rig>/telemetry`` batch, :func:`decode_status` and :func:`decode_event` the JSON
messages, and :class:`BatchTracker` counts lost or duplicated batches and samples.  Nothing
here imports Zenoh.  Layouts: docs/TELEMETRY.md.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nsbc_rt.errors import ConfigError, NsbcError
from nsbc_rt.rt.ring import F_SAMPLE, SAMPLE_FIELDS

ENCODING_VERSION = 1  #: version of the batch header and of the status/event JSON
BATCH_MAGIC = b"NSBT"
#: magic, version, header_bytes, seq, stream_id, fields_crc32, n_samples, n_fields,
#: reserved, run_id, first_sample, dropped_before (little-endian, 56 bytes)
_HEADER = struct.Struct("<4sHHQIIIHHqqQ")
HEADER_BYTES = _HEADER.size
FIELDS_CRC32 = zlib.crc32(",".join(SAMPLE_FIELDS).encode())
FIELD_UNITS = {
    "sample": "-", "time_s": "s", "state": "-", "reference_accel": "m/s^2",
    "reference_vel": "m/s", "reference_disp": "m", "table_accel": "m/s^2", "table_disp": "m",
    "model_accel": "m/s^2", "sigma": "m/s^2", "drive": "m", "u_r": "m", "u_sigma": "m",
    "u_e": "m", "wake_latency_us": "us", "compute_us": "us", "fault_flags": "-",
    "overruns": "-", "cycle_start_s": "s",
}
TELEMETRY_ENCODING = "application/octet-stream;nsbc.telemetry.v1"
JSON_ENCODING = "application/json"


class TelemetryError(NsbcError, ValueError):
    """A telemetry payload cannot be decoded (wrong magic, version, size or schema)."""


def key_expressions(rig: str) -> dict[str, str]:
    """Key expressions of ``rig``: ``telemetry``, ``status``, ``events``, ``schema``.

    Raises
    ------
    ConfigError
        If ``rig`` is not one key chunk of letters, digits, ``-``, ``_``, ``.``.
    """
    if not rig or not all(c.isalnum() or c in "-_." for c in rig):
        raise ConfigError(f"rig name {rig!r} must be letters, digits, '-', '_' or '.'",
                          key="rig")
    base = f"nsbc/{rig}"
    return {"telemetry": f"{base}/telemetry", "status": f"{base}/status",
            "events": f"{base}/events", "schema": f"{base}/telemetry/schema"}


@dataclass(frozen=True)
class BatchHeader:
    """The fixed header of a telemetry batch (see docs/TELEMETRY.md)."""

    version: int
    header_bytes: int
    seq: int            #: batch number of this stream, from 0
    stream_id: int      #: random per publisher process: a new value restarts ``seq``
    fields_crc32: int   #: CRC-32 of the comma-joined field names
    n_samples: int
    n_fields: int
    run_id: int
    first_sample: int   #: ``sample`` of the first row
    dropped_before: int  #: samples lost (ring overrun) just before this batch


def encode_batch(rows: np.ndarray, *, seq: int, stream_id: int, run_id: int,
                 dropped_before: int = 0) -> bytes:
    """One telemetry batch: header + little-endian float64, column-major (field by field).

    Parameters
    ----------
    rows
        ``(n_samples, N_FIELDS)`` rows of :data:`SAMPLE_FIELDS`, oldest first.
    seq, stream_id, run_id, dropped_before
        Header values (see :class:`BatchHeader`).
    """
    n = rows.shape[0]
    first = int(rows[0, F_SAMPLE]) if n else 0
    header = _HEADER.pack(BATCH_MAGIC, ENCODING_VERSION, HEADER_BYTES, seq, stream_id,
                          FIELDS_CRC32, n, rows.shape[1], 0, run_id, first, dropped_before)
    return header + np.ascontiguousarray(rows.T, dtype="<f8").tobytes()


def decode_header(payload: bytes | memoryview) -> BatchHeader:
    """The :class:`BatchHeader` of a batch.

    Raises
    ------
    TelemetryError
        On a wrong magic, an unknown version or a size that does not match.
    """
    if len(payload) < HEADER_BYTES:
        raise TelemetryError(f"telemetry batch of {len(payload)} bytes is shorter than its "
                             f"{HEADER_BYTES}-byte header")
    (magic, version, header_bytes, seq, stream_id, crc, n, n_fields, _, run_id, first,
     dropped) = _HEADER.unpack_from(payload)
    if magic != BATCH_MAGIC:
        raise TelemetryError(f"not an nsbc telemetry batch (magic {magic!r})")
    if version != ENCODING_VERSION or header_bytes < HEADER_BYTES:
        raise TelemetryError(f"telemetry batch version {version} is not supported "
                             f"(this decoder reads version {ENCODING_VERSION})")
    if len(payload) != header_bytes + 8 * n * n_fields:
        raise TelemetryError(f"telemetry batch is {len(payload)} bytes, expected "
                             f"{header_bytes + 8 * n * n_fields} for {n} x {n_fields} values")
    return BatchHeader(version, header_bytes, seq, stream_id, crc, n, n_fields, run_id, first,
                       dropped)


def decode_batch(payload: bytes | memoryview,
                 fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Field name -> values of the batch's samples (read-only float64 views).

    Parameters
    ----------
    payload
        The bytes of one ``nsbc/<rig>/telemetry`` sample.
    fields
        Field names of the publisher, if they differ from this version's
        :data:`SAMPLE_FIELDS` (e.g. from the schema queryable).

    Raises
    ------
    TelemetryError
        As :func:`decode_header`, or if the field list does not match the batch.
    """
    header = decode_header(payload)
    names = tuple(fields) if fields is not None else SAMPLE_FIELDS
    if zlib.crc32(",".join(names).encode()) != header.fields_crc32 or \
            len(names) != header.n_fields:
        raise TelemetryError("the batch's field list differs from the decoder's; pass the "
                             "publisher's fields (query nsbc/<rig>/telemetry/schema)")
    data = np.frombuffer(payload, dtype="<f8", offset=header.header_bytes,
                         count=header.n_fields * header.n_samples)
    data = data.reshape(header.n_fields, header.n_samples)
    return {name: data[i] for i, name in enumerate(names)}


def decode_status(payload: bytes | memoryview) -> dict:
    """A status message (see docs/TELEMETRY.md); :class:`TelemetryError` if not version 1 JSON."""
    return _decode_json(payload, "status")


def decode_event(payload: bytes | memoryview) -> dict:
    """An event envelope: ``version``, ``rig``, ``stream_id``, ``seq``, ``dropped_before`` and
    ``event`` (the hard loop's JSON object) or ``raw`` (its text if it was not JSON);
    :class:`TelemetryError` if not version 1 JSON."""
    return _decode_json(payload, "event")


def _decode_json(payload: bytes | memoryview, what: str) -> dict:
    try:
        message = json.loads(bytes(payload))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TelemetryError(f"{what} message is not JSON: {exc}") from exc
    if not isinstance(message, dict) or message.get("version") != ENCODING_VERSION:
        raise TelemetryError(f"{what} message is not a version-{ENCODING_VERSION} object")
    return message


def telemetry_schema() -> dict:
    """The batch schema as JSON-able data (also served on ``nsbc/<rig>/telemetry/schema``)."""
    return {"version": ENCODING_VERSION, "magic": BATCH_MAGIC.decode(),
            "header_struct": _HEADER.format, "header_bytes": HEADER_BYTES,
            "header_fields": ["magic", "version", "header_bytes", "seq", "stream_id",
                              "fields_crc32", "n_samples", "n_fields", "reserved", "run_id",
                              "first_sample", "dropped_before"],
            "data": "float64 little-endian, column-major [n_fields][n_samples]",
            "fields": list(SAMPLE_FIELDS), "units": [FIELD_UNITS[f] for f in SAMPLE_FIELDS],
            "fields_crc32": FIELDS_CRC32}


class BatchTracker:
    """Subscriber side: checks that batches and samples arrive once, in order.

    Feed every batch header to :meth:`feed`; ``lost_batches``, ``lost_samples``
    (sample-number gaps inside a run, including ``dropped_before``) and
    ``duplicates`` count what went wrong.  A new ``stream_id`` (restarted
    publisher) or ``run_id`` (new run) starts a new sequence.
    """

    def __init__(self) -> None:
        self.batches = self.samples = self.lost_batches = self.lost_samples = self.duplicates = 0
        self._next_seq: dict[int, int] = {}
        self._next_sample: dict[tuple[int, int], int] = {}

    def feed(self, header: BatchHeader) -> None:
        """Account for one received batch."""
        self.batches += 1
        self.samples += header.n_samples
        expected = self._next_seq.get(header.stream_id)
        if expected is not None:
            if header.seq < expected:
                self.duplicates += 1
                return
            self.lost_batches += header.seq - expected
        self._next_seq[header.stream_id] = header.seq + 1
        run = (header.stream_id, header.run_id)
        expected_sample = self._next_sample.get(run)
        if expected_sample is not None:
            self.lost_samples += max(0, header.first_sample - expected_sample)
        self._next_sample[run] = header.first_sample + header.n_samples
