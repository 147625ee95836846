"""Topics, JSON schemas and message builders of the live view (``nsbc-rt foxglove``).

The live view and a run's MCAP log share their messages, so one Foxglove layout
(``configs/foxglove/nsbc-rt.json``) opens both:

* ``/nsbc/samples_decimated`` (:data:`PLOT_TOPIC`, JSON, :func:`plot_schema`): the log's plot sample
  (:func:`nsbc_rt.service.mcap_encode.plot_message`, the same fields and the same
  decimation: the samples whose number is a multiple of D), plus
  :data:`LIVE_PLOT_FIELDS`; timestamped with the sample's wall-clock time;
* ``/nsbc/log`` (:data:`LOG_TOPIC`, the well-known ``foxglove.Log``): one message
  per hard-loop event, with the log's level and text
  (:func:`~nsbc_rt.service.mcap_encode.log_level`,
  :func:`~nsbc_rt.service.mcap_encode.log_text`);
* ``/nsbc/status`` (:data:`STATUS_TOPIC`, JSON, :func:`status_schema`): the daemon's
  status as received (docs/TELEMETRY.md), or ``state`` = ``"no daemon"``.

Every property of the schemas has one JSON type (a string), as the schema parsers of
Foxglove and Lichtblick require; a value that is unknown or not finite is left out
of the message rather than sent as null.  Nothing here imports foxglove or Zenoh.
Layouts: docs/FOXGLOVE.md.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

from nsbc_rt.rt.limits import describe_flags
from nsbc_rt.service.mcap_encode import log_level, log_text, schema_file

PLOT_TOPIC = "/nsbc/samples_decimated"
LOG_TOPIC = "/nsbc/log"
STATUS_TOPIC = "/nsbc/status"
STATUS_SCHEMA_NAME = "nsbc_rt.Status"
#: the log's plot-sample schema, which :func:`plot_schema` extends
PLOT_BASE_SCHEMA = "samples_decimated.schema.json"
#: ``name`` of the Log messages: the hard loop's events, as in the log
LOG_NAME = "nsbc-rt/loop"
#: ``state`` of :data:`STATUS_TOPIC` while no status arrives from the daemon
NO_DAEMON = "no daemon"
#: foxglove.Log level of an event envelope that holds no JSON event
LOG_WARNING = 3

#: (field, JSON type, meaning) the live view adds to the log's plot sample
LIVE_PLOT_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("latched_faults", "integer", "every fault flag raised since the run began, kept until "
                                  "clear or the next run (bit field) [-]"),
    ("latched_fault_names", "string", "their names, comma-separated [-]"),
    ("S_t", "number", "running S_t of the run (eq 25), when known [%]"),
    ("S_f", "number", "running S_f of the run (eq 25, [metrics] band_hz), when known [%]"),
)

#: (key, JSON type) of the daemon's status (docs/TELEMETRY.md) sent on STATUS_TOPIC
STATUS_FIELDS: tuple[tuple[str, str], ...] = (
    ("version", "integer"), ("rig", "string"), ("seq", "integer"), ("stream_id", "integer"),
    ("wall_time", "number"), ("run_id", "integer"), ("state", "string"),
    ("state_code", "integer"), ("sample", "integer"), ("time_s", "number"),
    ("progress", "number"), ("run_samples", "integer"), ("reference_samples", "integer"),
    ("S_t", "number"), ("S_f", "number"), ("S_f_samples", "integer"),
    ("metric_samples", "integer"), ("sample_rate_hz", "number"), ("overruns", "integer"),
    ("missed_deadlines", "integer"), ("fault_flags", "integer"),
    ("dropped_samples", "integer"), ("dropped_samples_total", "integer"),
    ("dropped_events", "integer"), ("latency_max_run_us", "number"),
    ("batches", "integer"), ("samples_published", "integer"),
    ("publisher_cpu_percent", "number"),
)
#: status keys holding ``{p50, p99, max, window_samples}`` [us]
STATUS_STATS = ("latency_us", "compute_us")
#: what the live view adds to the status: (key, JSON type, meaning)
BRIDGE_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("daemon", "boolean", "a status arrived within the last 2 s"),
    ("status_age_s", "number", "time since the last status arrived [s]"),
    ("latched_faults", "integer", "fault flags raised since the run began (until clear)"),
    ("latched_fault_names", "string", "their names, comma-separated"),
    ("bridge_batches", "integer", "telemetry batches the live view received"),
    ("bridge_lost_batches", "integer", "batches it missed (seq gaps)"),
    ("bridge_lost_samples", "integer", "samples it missed (sample gaps)"),
    ("bridge_bad_payloads", "integer", "payloads it could not decode"),
    ("bridge_plot_messages", "integer", "messages it sent on /nsbc/samples_decimated"),
    ("plot_rate_hz", "number", "the plot channel's rate fs / D [Hz]"),
)
_STATUS_TYPES = dict(STATUS_FIELDS)


# --------------------------------------------------------------------------- schemas
def plot_schema() -> dict:
    """The JSON schema of :data:`PLOT_TOPIC`: the log's plot sample and
    :data:`LIVE_PLOT_FIELDS` (one string ``type`` per property)."""
    schema = json.loads(schema_file(PLOT_BASE_SCHEMA))
    schema["description"] = (
        f"Channel {PLOT_TOPIC} of nsbc-rt foxglove (live) and of the run's log: "
        + schema.get("description", "")
        + " Live only: " + "; ".join(f"{name}: {text}" for name, _, text in LIVE_PLOT_FIELDS))
    schema["properties"].update({name: {"type": kind, "description": text}
                                 for name, kind, text in LIVE_PLOT_FIELDS})
    return schema


def plot_schema_name() -> str:
    """The schema name of :data:`PLOT_TOPIC` (the log's: its ``title``)."""
    return str(json.loads(schema_file(PLOT_BASE_SCHEMA))["title"])


def status_schema() -> dict:
    """The JSON schema of :data:`STATUS_TOPIC` (one string ``type`` per property)."""
    stats = {"type": "object", "properties": {
        "p50": {"type": "number"}, "p99": {"type": "number"}, "max": {"type": "number"},
        "window_samples": {"type": "integer"}}}
    properties: dict[str, Any] = {key: {"type": kind} for key, kind in STATUS_FIELDS}
    properties.update({key: dict(stats, description="over the last 2 s of samples [us]")
                       for key in STATUS_STATS})
    properties.update({key: {"type": kind, "description": text}
                       for key, kind, text in BRIDGE_FIELDS})
    properties["state"]["description"] = f"state name, or {NO_DAEMON!r}"
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": STATUS_SCHEMA_NAME,
        "description": f"Channel {STATUS_TOPIC} of nsbc-rt foxglove: the daemon's status "
                       "(docs/TELEMETRY.md) with nulls left out, and the live view's own "
                       f"fields; state is {NO_DAEMON!r} while none arrives.",
        "type": "object",
        "properties": properties,
        "required": ["rig", "state", "daemon"],
    }


# --------------------------------------------------------------------------- messages
def decimation(sample_rate_hz: float, rate_hz: float) -> int:
    """D: one sample in D goes to the plot channel (``round(fs / rate)``, at least 1)."""
    return max(1, round(sample_rate_hz / rate_hz))


def fault_names(flags: int) -> str:
    """Comma-separated names of the fault bits of ``flags`` (``""`` for none)."""
    return ",".join(describe_flags(int(flags)))


def live_plot_message(log_message: bytes, *, latched: int, s_t: float | None = None,
                      s_f: float | None = None) -> bytes:
    """The :data:`PLOT_TOPIC` message: the log's plot sample and the live fields.

    Parameters
    ----------
    log_message
        :func:`nsbc_rt.service.mcap_encode.plot_message` of the sample (JSON).
    latched
        Fault flags raised in the run so far (bit field).
    s_t, s_f
        The run's latest S_t and S_f [%], None when not known (then left out).
    """
    message = json.loads(log_message)
    message["latched_faults"] = int(latched)
    message["latched_fault_names"] = fault_names(latched)
    for name, value in (("S_t", s_t), ("S_f", s_f)):
        if _typed(value, "number"):
            message[name] = float(value)
    return json.dumps(message, separators=(",", ":")).encode()


def status_message(status: Mapping[str, Any] | None, *, rig: str, age_s: float | None,
                   stale_s: float, extra: Mapping[str, Any]) -> dict:
    """The :data:`STATUS_TOPIC` message: ``status`` typed as :func:`status_schema`.

    Parameters
    ----------
    status
        The daemon's last status, None if none arrived.
    rig
        The rig name (used while there is no status).
    age_s
        Time since that status arrived [s], None if none did.
    stale_s
        Older than this, the daemon counts as gone and ``state`` is ``"no daemon"`` [s].
    extra
        The live view's own fields (:data:`BRIDGE_FIELDS`).

    Keys of the status that :data:`STATUS_FIELDS` does not list are kept when their
    value is a boolean, a string or a finite number, so fields a newer daemon adds
    still show; nulls, non-finite numbers and other values are left out.
    """
    alive = status is not None and age_s is not None and age_s <= stale_s
    message: dict[str, Any] = {}
    for key, value in (status or {}).items():
        if key in STATUS_STATS and isinstance(value, Mapping):
            message[key] = {k: v for k, v in value.items() if _typed(v, "number")}
        elif key in _STATUS_TYPES:
            if _typed(value, _STATUS_TYPES[key]):
                message[key] = value
        elif isinstance(value, bool | str) or _typed(value, "number"):
            message[key] = value
    message["rig"] = str(message.get("rig", rig))
    if not alive:
        message["state"] = NO_DAEMON
    message.setdefault("state", "?")
    message["daemon"] = alive
    if age_s is not None:
        message["status_age_s"] = float(age_s)
    message.update(extra)
    return message


def _typed(value: Any, kind: str) -> bool:
    """True if ``value`` is a JSON ``kind`` (``integer``, ``number``, ``string``) value."""
    if isinstance(value, bool):
        return kind == "boolean"
    if kind == "integer":
        return isinstance(value, int)
    if kind == "number":
        return isinstance(value, int | float) and math.isfinite(value)
    if kind == "string":
        return isinstance(value, str)
    return False


def log_fields(envelope: Mapping[str, Any]) -> tuple[int, str, str]:
    """``(level, name, message)`` of the ``foxglove.Log`` of one event envelope.

    The level and the text are the log's (:func:`~nsbc_rt.service.mcap_encode.log_level`,
    :func:`~nsbc_rt.service.mcap_encode.log_text`); events the publisher lost before
    this one are said at its end, and raise the level to a warning at least.  An
    envelope without a JSON event is a warning with its raw text.
    """
    event = envelope.get("event")
    if not isinstance(event, Mapping):
        return LOG_WARNING, LOG_NAME, f"invalid event: {envelope.get('raw', '')}"
    event = dict(event)
    level, text = log_level(event), log_text(event)
    lost = envelope.get("dropped_before")
    if lost:
        level = max(level, LOG_WARNING)
        text += f" ({lost} events lost before this one)"
    return level, LOG_NAME, text
