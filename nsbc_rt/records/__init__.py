"""Ground-motion records: reading them and turning them into references.

Everything here is design time (it runs before the real-time loop starts).

* :class:`Record` is a record as read: acceleration [m/s^2] at its own step.
* :func:`read_record` reads one channel of a file (:func:`read_channels` all of
  them) through a small format registry (:func:`register_format`,
  :func:`record_formats`): PEER AT2 (:mod:`~nsbc_rt.records.peer`), K-NET/KiK-net
  (:mod:`~nsbc_rt.records.knet`), JMA CSV (:mod:`~nsbc_rt.records.jma`), CSMIP V2
  (:mod:`~nsbc_rt.records.csmip`), COSMOS V2 (:mod:`~nsbc_rt.records.cosmos`) and
  plain text (:mod:`~nsbc_rt.records.text`); the format is recognised from the
  content (:mod:`~nsbc_rt.records.detect`), else from the suffix.
* :func:`~nsbc_rt.records.prepare.prepare_reference` turns a record into the
  :class:`~nsbc_rt.records.prepare.PreparedReference` that drives the loop
  (window, taper, padding, resampling, scaling, baseline correction).
* :func:`~nsbc_rt.records.synthetic.synthetic_record` makes a SYNTHETIC record
  (not a real earthquake) so that the project runs without the shared records.

Format parsers are imported only when first used, so adding a format is one
:class:`RecordFormat` entry in ``_BUILTIN_FORMATS`` (or one
:func:`register_format` call) plus its module (and a signature in ``detect``).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nsbc_rt.errors import RecordError


@dataclass(frozen=True, eq=False)
class Record:
    """A ground-motion acceleration record as read from a file (or generated).

    Attributes
    ----------
    accel_mps2
        Acceleration [m/s^2], 1-D float64, read-only; sample ``i`` is at
        ``t = i * dt_s`` [s].
    dt_s
        Sampling step [s].
    metadata
        At least ``format``, ``path`` (``None`` if not from a file), ``station``,
        ``component``, ``event`` (each ``None`` when the file does not say),
        ``units_in_file``, ``npts``, ``dt_s`` and ``header_lines`` (list of str).
        Readers add format-specific keys.

    Raises
    ------
    RecordError
        On construction, if the acceleration is not a non-empty 1-D array of
        finite numbers or ``dt_s`` is not a finite positive number.
    """

    accel_mps2: np.ndarray
    dt_s: float
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        source = self.metadata.get("path")
        source = None if source is None else str(source)
        try:
            accel = np.array(self.accel_mps2, dtype=np.float64, copy=True)
        except (TypeError, ValueError) as exc:
            raise RecordError(f"acceleration is not numeric: {exc}", file=source) from exc
        if accel.ndim != 1 or accel.size == 0:
            raise RecordError(
                f"acceleration must be a non-empty 1-D array, got shape {accel.shape}",
                file=source)
        if not np.all(np.isfinite(accel)):
            bad = int(np.flatnonzero(~np.isfinite(accel))[0])
            raise RecordError(f"acceleration sample {bad} is not finite", file=source)
        dt = float(self.dt_s)
        if not (math.isfinite(dt) and dt > 0.0):
            raise RecordError(f"dt must be a finite positive number of seconds, not {dt!r}",
                              file=source)
        accel.flags.writeable = False
        object.__setattr__(self, "accel_mps2", accel)
        object.__setattr__(self, "dt_s", dt)

    @property
    def npts(self) -> int:
        """Number of samples."""
        return int(self.accel_mps2.size)

    @property
    def duration_s(self) -> float:
        """Length ``npts * dt_s`` [s]."""
        return self.npts * self.dt_s

    def time_s(self) -> np.ndarray:
        """Sample times ``i * dt_s`` [s]."""
        return np.arange(self.npts) * self.dt_s

    def peak(self) -> tuple[float, float]:
        """Peak absolute acceleration and when it occurs.

        Returns
        -------
        peak_mps2, time_s
            Signed value of the sample with the largest ``|a|`` [m/s^2] (the
            first one if several tie) and its time [s].
        """
        index = int(np.argmax(np.abs(self.accel_mps2)))
        return float(self.accel_mps2[index]), index * self.dt_s


# --------------------------------------------------------------------------- format registry
@dataclass(frozen=True)
class RecordFormat:
    """One entry of the format registry.

    Attributes
    ----------
    name
        Name given as ``format=`` to :func:`read_record`, e.g. ``"peer-at2"``.
    module, parser
        Where the parser lives (imported on first use): a callable
        ``parser(data: bytes, source: str, *, units=None, dt_s=None) -> list[Record]``
        (one record per channel) that raises only :class:`RecordError`.
    suffixes
        Lower-case file suffixes that select this format when neither
        ``format`` is given nor the content is recognised, e.g. ``(".at2",)``.
    description
        One line for messages and ``--help`` texts.
    """

    name: str
    module: str
    parser: str
    suffixes: tuple[str, ...] = ()
    description: str = ""

    def load(self) -> Callable[..., list[Record]]:
        """Import and return the parser function."""
        return getattr(importlib.import_module(self.module), self.parser)


_BUILTIN_FORMATS = (
    RecordFormat("peer-at2", "nsbc_rt.records.peer", "parse_at2_channels", (".at2",),
                 "PEER NGA .AT2 acceleration in g (NGA-West1/West2 and AT2-like headers)"),
    RecordFormat("knet", "nsbc_rt.records.knet", "parse_knet",
                 (".ns", ".ew", ".ud", ".ns1", ".ew1", ".ud1", ".ns2", ".ew2", ".ud2"),
                 "NIED K-NET/KiK-net ASCII (counts x scale factor, gal)"),
    RecordFormat("jma-csv", "nsbc_rt.records.jma", "parse_jma", (".csv",),
                 "JMA strong-motion CSV (Shift_JIS header, NS,EW,UD columns, gal)"),
    RecordFormat("csmip-v2", "nsbc_rt.records.csmip", "parse_csmip", (".v2",),
                 "CSMIP/CESMD Volume 2 (several channels, fixed-width 8F10.5)"),
    RecordFormat("cosmos-v2", "nsbc_rt.records.cosmos", "parse_cosmos", (".v2c",),
                 "COSMOS V2 (v01.20 text, integer and real headers)"),
    RecordFormat("text", "nsbc_rt.records.text", "parse_text", (".txt", ".dat", ".acc"),
                 "plain text: one column (needs dt) or time + acceleration (needs units)"),
)

_FORMATS: dict[str, RecordFormat] = {fmt.name: fmt for fmt in _BUILTIN_FORMATS}


def register_format(fmt: RecordFormat) -> None:
    """Add (or replace) a record format in the registry."""
    _FORMATS[fmt.name] = fmt


def record_formats() -> tuple[str, ...]:
    """Names of the known record formats, in registration order."""
    return tuple(_FORMATS)


def get_format(name: str, source: str | None = None) -> RecordFormat:
    """The registry entry called ``name``; RecordError naming the known ones otherwise."""
    try:
        return _FORMATS[name]
    except KeyError:
        raise RecordError(f"unknown record format {name!r} (known: {', '.join(_FORMATS)})",
                          file=source) from None


def _format_for(path: Path, data: bytes, format: str | None) -> RecordFormat:
    if format is not None:
        return get_format(format, str(path))
    from nsbc_rt.records.detect import detect_format

    detected = detect_format(data)
    if detected is not None:
        return _FORMATS[detected]
    suffix = path.suffix.lower()
    for fmt in _FORMATS.values():
        if suffix in fmt.suffixes:
            return fmt
    raise RecordError(
        f"cannot tell the record format from the content or the suffix {path.suffix!r}; "
        f"name the format (--format): one of {', '.join(_FORMATS)}", file=str(path), line=1)


def read_channels(path: str | Path, format: str | None = None, *, units: str | None = None,
                  dt_s: float | None = None) -> list[Record]:
    """Read every channel of a record file.

    Parameters
    ----------
    path
        The file.
    format
        A name from :func:`record_formats`; ``None``: recognised from the
        content (:func:`~nsbc_rt.records.detect.detect_format`), else from the
        suffix.
    units
        Acceleration units where the file does not state them (``g``, ``gal``,
        ``m/s2``); refused if the file states other units.
    dt_s
        Step [s] where the file does not state it (one-column text).

    Returns
    -------
    list of Record
        One per channel, acceleration in [m/s^2]; metadata ``channel_index``
        (1-based), ``channel`` (name) and ``channels`` (all names) added.

    Raises
    ------
    RecordError
        If the format is unknown or the file cannot be read or parsed; the
        message names the file and, where it applies, the line.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RecordError(f"cannot read record: {exc.strerror or exc}", file=str(path)) from exc
    fmt = _format_for(path, data, format)
    records = fmt.load()(data, str(path), units=units, dt_s=dt_s)
    names = [_channel_name(r, k) for k, r in enumerate(records)]
    out = []
    for k, record in enumerate(records):
        meta = dict(record.metadata, channel_index=k + 1, channel=names[k], channels=names)
        out.append(Record(accel_mps2=record.accel_mps2, dt_s=record.dt_s, metadata=meta))
    return out


def read_record(path: str | Path, format: str | None = None, *, channel: str | int | None = None,
                units: str | None = None, dt_s: float | None = None) -> Record:
    """Read one channel of a ground-motion record file.

    Parameters
    ----------
    path, format, units, dt_s
        As :func:`read_channels`.
    channel
        A 1-based channel number (int or digits) or a component name
        (``NS``, ``EW``, ``UD``, ``180``, ``N-S`` ...; case and ``-`` ignored);
        ``None``: the first horizontal channel, NS where there is one.

    Returns
    -------
    Record
        Acceleration in [m/s^2] at the file's step.

    Raises
    ------
    RecordError
        As :func:`read_channels`, and for a channel the file does not have.
    """
    records = read_channels(path, format, units=units, dt_s=dt_s)
    return select_channel(records, channel, str(path))


def select_channel(records: list[Record], channel: str | int | None,
                   source: str | None = None) -> Record:
    """Pick a channel from :func:`read_channels` output (see :func:`read_record`)."""
    names = [r.metadata.get("channel", str(k + 1)) for k, r in enumerate(records)]
    listing = ", ".join(f"{k + 1}={n}" for k, n in enumerate(names))
    if channel is None:
        from nsbc_rt.records.textio import is_horizontal

        horizontal = [r for r in records if is_horizontal(r.metadata.get("component"))]
        for record in horizontal:
            if _normalise(record.metadata.get("component")) in ("NS", "N", "NORTH"):
                return record
        return horizontal[0] if horizontal else records[0]
    text = str(channel).strip()
    if text.isdigit():
        index = int(text)
        if not 1 <= index <= len(records):
            raise RecordError(f"channel {index} does not exist; the file has {listing}",
                              file=source)
        return records[index - 1]
    wanted = _normalise(text)
    for record, name in zip(records, names, strict=True):
        if wanted in (_normalise(name), _normalise(record.metadata.get("component"))):
            return record
    raise RecordError(f"no channel {text!r}; the file has {listing}", file=source)


def _normalise(name: object) -> str:
    if name is None:
        return ""
    text = str(name).upper().replace("-", "").replace(" ", "").replace("°", "")
    return text.removesuffix("DEG")


def _channel_name(record: Record, index: int) -> str:
    component = record.metadata.get("component")
    return str(component) if component not in (None, "") else str(index + 1)


# Re-exported last: these modules import Record from this package.
from nsbc_rt.records.prepare import (  # noqa: E402
    PreparedReference,
    prepare_reference,
    reference_from_arrays,
)
from nsbc_rt.records.synthetic import synthetic_record  # noqa: E402

__all__ = [
    "PreparedReference",
    "Record",
    "RecordFormat",
    "get_format",
    "prepare_reference",
    "read_channels",
    "read_record",
    "record_formats",
    "reference_from_arrays",
    "register_format",
    "select_channel",
    "synthetic_record",
]
