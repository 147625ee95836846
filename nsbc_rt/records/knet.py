"""Reader for NIED K-NET / KiK-net ASCII files (``.NS``, ``.EW``, ``.UD``, ``.NS1`` ...).

Layout (NIED's ASCII format; the shared ``tohoku2011_knet_myg004.NS``)::

    Origin Time       2011/03/11 14:46:00
    Lat.              38.0
    ...                                        (17 header lines "Key   value")
    Sampling Freq(Hz) 100Hz
    Dir.              N-S
    Scale Factor      3920(gal)/6182761
    Max. Acc. (gal)   2699.886
    Last Correction   2011/03/11 14:46:36
    Memo.
      -31000   -31035 ...                      (integer counts, 8 per line)

Acceleration [gal] = (counts - mean(counts)) * A / B for ``Scale Factor A(gal)/B``:
the raw counts carry an offset (about -31000 counts in the MYG004 file) and
NIED's own "Max. Acc." is computed after removing the mean, which is what this
reader does (metadata ``offset_counts``).  The number of samples is not in the
header: it is checked against ``Duration Time(s) x Sampling Freq(Hz)`` (to one
sample, since NIED counts the duration in whole seconds).
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from nsbc_rt.errors import RecordError
from nsbc_rt.records import Record
from nsbc_rt.records.textio import (
    canonical_units,
    make_channel,
    parse_number,
    quote,
    text_lines,
)

WHAT = "a K-NET/KiK-net ASCII file (17 header lines 'Origin Time ...' to 'Memo.', then counts)"

#: header keys in order (NIED ASCII format)
HEADER_KEYS = ("Origin Time", "Lat.", "Long.", "Depth. (km)", "Mag.", "Station Code",
               "Station Lat.", "Station Long.", "Station Height(m)", "Record Time",
               "Sampling Freq(Hz)", "Duration Time(s)", "Dir.", "Scale Factor",
               "Max. Acc. (gal)", "Last Correction", "Memo.")
HEADER_LINES = len(HEADER_KEYS)

_SCALE_RE = re.compile(r"^\s*([-+]?\d+(?:\.\d*)?)\s*\(\s*([^)]*)\)\s*/\s*([-+]?\d+(?:\.\d*)?)\s*$")
_FREQ_RE = re.compile(r"^\s*(\d+(?:\.\d*)?)\s*Hz\s*$", re.IGNORECASE)
_COMPONENTS = {"N-S": "NS", "E-W": "EW", "U-D": "UD"}


def parse_knet(data: bytes, source: str, *, units: str | None = None,
               dt_s: float | None = None) -> list[Record]:
    """Parse a K-NET/KiK-net ASCII file into its one channel.

    Parameters
    ----------
    data, source
        File bytes and name (for messages and metadata).
    units, dt_s
        What the user says the file holds; refused if it contradicts the header
        (the header always states gal and the sampling rate).

    Returns
    -------
    list of Record
        One record [m/s^2]; metadata ``format="knet"``, ``station``,
        ``component`` (``NS``/``EW``/``UD``), ``event`` (origin time and
        magnitude), ``origin_time``, ``record_time``, ``magnitude``,
        ``station_lat``/``station_lon``, ``scale_factor`` (A, B),
        ``offset_counts``, ``max_acc_header_gal``, ``units_in_file="gal"``,
        ``header_lines``.

    Raises
    ------
    RecordError
        Naming file and line.
    """
    lines, _ = text_lines(data, source, WHAT)
    if len(lines) < HEADER_LINES:
        raise RecordError(f"file ends after {len(lines)} line(s), inside the "
                          f"{HEADER_LINES}-line header; expected {WHAT}", file=source,
                          line=len(lines))
    fields: dict[str, str] = {}
    for index, key in enumerate(HEADER_KEYS):
        text = lines[index]
        if not text.startswith(key):
            raise RecordError(f"expected header line {index + 1} to start with {key!r}, "
                              f"found {quote(text)}", file=source, line=index + 1)
        fields[key] = text[len(key):].strip()
    line_of = {key: i + 1 for i, key in enumerate(HEADER_KEYS)}

    freq = _FREQ_RE.match(fields["Sampling Freq(Hz)"])
    if freq is None or float(freq.group(1)) <= 0:
        raise RecordError(f"expected 'Sampling Freq(Hz) <n>Hz', found "
                          f"{quote(lines[line_of['Sampling Freq(Hz)'] - 1])}", file=source,
                          line=line_of["Sampling Freq(Hz)"])
    file_dt = 1.0 / float(freq.group(1))
    if dt_s is not None and abs(dt_s - file_dt) > 1e-9 * file_dt:
        raise RecordError(f"the header says {freq.group(1)} Hz (dt = {file_dt} s), not "
                          f"dt = {dt_s} s", file=source, line=line_of["Sampling Freq(Hz)"])

    scale = _SCALE_RE.match(fields["Scale Factor"])
    if scale is None or float(scale.group(3)) == 0:
        raise RecordError(f"expected 'Scale Factor <A>(gal)/<B>', found "
                          f"{quote(fields['Scale Factor'])}", file=source,
                          line=line_of["Scale Factor"])
    if canonical_units(scale.group(2)) != "gal":
        raise RecordError(f"expected the scale factor in gal, found {quote(scale.group(2))}",
                          file=source, line=line_of["Scale Factor"])
    if units is not None and canonical_units(units) != "gal":
        raise RecordError(f"the header states gal, not {units!r}", file=source,
                          line=line_of["Scale Factor"])
    numerator, denominator = float(scale.group(1)), float(scale.group(3))

    counts, value_lines = _counts(lines, HEADER_LINES, source)
    with np.errstate(over="ignore", invalid="ignore"):
        offset = float(np.mean(counts))
        gal = (counts - offset) * (numerator / denominator)
    duration = fields["Duration Time(s)"]
    expected = None
    try:
        expected = round(float(duration) / file_dt)
    except ValueError:
        pass
    if expected is not None and abs(counts.size - expected) > 1:
        raise RecordError(
            f"{counts.size} samples, but Duration Time(s) {duration} x {freq.group(1)} Hz = "
            f"{expected} (truncated file?)", file=source, line=max(len(lines), 1))
    component = _COMPONENTS.get(fields["Dir."].upper().replace(" ", ""), fields["Dir."] or None)
    metadata: dict[str, Any] = dict(
        format="knet",
        station=fields["Station Code"] or None,
        component=component,
        event=f"{fields['Origin Time']} M{fields['Mag.']}".strip() or None,
        origin_time=fields["Origin Time"],
        record_time=fields["Record Time"],
        magnitude=_maybe_float(fields["Mag."]),
        station_lat=_maybe_float(fields["Station Lat."]),
        station_lon=_maybe_float(fields["Station Long."]),
        scale_factor=(numerator, denominator),
        offset_counts=offset,
        max_acc_header_gal=_maybe_float(fields["Max. Acc. (gal)"]),
        units_in_file="gal",
        units_stated=True,
        header_lines=lines[:HEADER_LINES],
    )
    return [make_channel(gal, value_lines, 0.01, file_dt,
                         metadata, source, dt_line=line_of["Sampling Freq(Hz)"])]


def _counts(lines: list[str], first: int, source: str) -> tuple[np.ndarray, np.ndarray]:
    values: list[float] = []
    where: list[int] = []
    for index in range(first, len(lines)):
        for token in lines[index].split():
            values.append(parse_number(token, source, index + 1, "an integer count"))
            where.append(index + 1)
    if not values:
        raise RecordError("no data after the header (truncated file?)", file=source,
                          line=len(lines))
    return np.asarray(values), np.asarray(where)


def _maybe_float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None
