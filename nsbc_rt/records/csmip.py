"""Reader for CSMIP / CGS Volume 2 files (CESMD ``.v2``, several channels per file).

Each channel is a block (the shared ``ferndale2022_csmip_ce89486.v2``)::

    Corrected accelerogram   89486-N2628-22354.08       Chan  1: 180 Deg     from
    ...                                    (text header: record, station, channel)
    Station No. 89486   40.585N, 124.146W    Etna2   s/n 2628  (3 Chns of  3 at Sta)
    Fortuna - 701 S. Fortuna Blvd.            CGS   Data: Acceleration
    Chan  1: 180 Deg
    ...
    Peak acceleration =  -388.166    cm/sec/sec  at   35.020   sec.
    ...                                    (100 integer and 100 real header values)
     10100 points of accel data equally spaced at 0.010 sec, in cm/sec2. (8f10.5)
      -0.00067  -0.00055 ...               (fixed width: 8 fields of 10 characters)
     10100 points of veloc data ...        (velocity and displacement blocks follow)
    /&  ----------  End of data for channel  1  ----------

Only the ``points of accel data`` block is read; its values are cut by column
(10 characters each, as its Fortran format says), not by blanks, because
fixed-width values may touch.  Channel names are the orientation
(``180``, ``90``, ``Up``; "Deg" dropped).
"""

from __future__ import annotations

import re
from typing import Any

from nsbc_rt.errors import RecordError
from nsbc_rt.records import Record
from nsbc_rt.records.textio import (
    canonical_units,
    fixed_values,
    make_channel,
    parse_number,
    quote,
    text_lines,
    unit_factor,
)

WHAT = "a CSMIP Volume 2 file ('Corrected accelerogram ...' blocks)"

_START_RE = re.compile(r"^\s*Corrected accelerogram\b", re.IGNORECASE)
_ACCEL_RE = re.compile(
    r"^\s*(\d+)\s+points of accel\w* data equally spaced at\s+(\S+)\s+sec,?\s+in\s+"
    r"([^\s(]+?)\.?\s*\(\s*(\d+)\s*[fFeE]\s*(\d+)\s*\.\s*(\d+)\s*\)", re.IGNORECASE)
_CHAN_RE = re.compile(r"^\s*Chan\s+(\d+)\s*:\s*(.*?)\s*$", re.IGNORECASE)
_STATION_RE = re.compile(r"^\s*Station No\.\s*(\S+)", re.IGNORECASE)
_PEAK_RE = re.compile(r"Peak acceleration\s*=\s*(\S+)\s+(\S+)\s+at\s+(\S+)\s*sec", re.IGNORECASE)
#: the accel data line must be within this many lines of the block start
BLOCK_HEADER_LINES = 80


def parse_csmip(data: bytes, source: str, *, units: str | None = None,
                dt_s: float | None = None) -> list[Record]:
    """Parse a CSMIP Volume 2 file into one record per channel.

    Parameters
    ----------
    data, source
        File bytes and name (for messages and metadata).
    units, dt_s
        Refused if they contradict the header (which states both).

    Returns
    -------
    list of Record
        One per channel [m/s^2]; metadata ``format="csmip-v2"``, ``station``,
        ``station_name``, ``component`` (orientation), ``channel_number``,
        ``event`` (the "Rcrd of" line), ``peak_header`` (value, units, time
        from the "Peak acceleration" line), ``units_in_file``, ``header_lines``.

    Raises
    ------
    RecordError
        Naming file and line.
    """
    lines, _ = text_lines(data, source, WHAT)
    starts = [i for i, text in enumerate(lines) if _START_RE.match(text)]
    if not starts or starts[0] != 0:
        raise RecordError(f"expected 'Corrected accelerogram ...' on line 1, found "
                          f"{quote(lines[0])}; expected {WHAT}", file=source, line=1)
    records = []
    for k, start in enumerate(starts):
        end = starts[k + 1] if k + 1 < len(starts) else len(lines)
        records.append(_channel(lines, start, end, source, units, dt_s))
    return records


def _channel(lines: list[str], start: int, end: int, source: str, units: str | None,
             dt_s: float | None) -> Record:
    accel_index = None
    for index in range(start, min(end, start + BLOCK_HEADER_LINES)):
        if _ACCEL_RE.match(lines[index]):
            accel_index = index
            break
    if accel_index is None:
        raise RecordError("no line '<n> points of accel data equally spaced at <dt> sec, in "
                          "<units>. (<k>f<w>.<d>)' in this channel's header", file=source,
                          line=start + 1)
    match = _ACCEL_RE.match(lines[accel_index])
    assert match is not None
    line = accel_index + 1
    npts = int(match.group(1))
    if npts <= 0:
        raise RecordError(f"number of points must be positive, found {npts}", file=source,
                          line=line)
    file_dt = parse_number(match.group(2), source, line, "the sampling step [s]")
    if dt_s is not None and abs(dt_s - file_dt) > 1e-9 * file_dt:
        raise RecordError(f"the header says dt = {file_dt} s, not {dt_s} s", file=source,
                          line=line)
    unit = canonical_units(match.group(3))
    if unit is None:
        raise RecordError(f"unknown units {quote(match.group(3))}", file=source, line=line)
    if units is not None and canonical_units(units) != unit:
        raise RecordError(f"the header states {unit}, not {units!r}", file=source, line=line)
    per_line, width = int(match.group(4)), int(match.group(5))
    if not (1 <= per_line <= 40 and 1 <= width <= 40):
        raise RecordError(f"implausible data format {per_line}f{width}", file=source,
                          line=line)
    values, value_lines, _ = fixed_values(lines[:end], accel_index + 1, npts, width,
                                          per_line, source, "acceleration")
    header = lines[start:accel_index + 1]
    metadata: dict[str, Any] = dict(format="csmip-v2", units_in_file=unit, units_stated=True,
                                    header_lines=header, station_name=None, event=None,
                                    channel_number=None, peak_header=None)
    for offset, text in enumerate(header):
        chan = _CHAN_RE.match(text)
        if chan is not None and metadata["channel_number"] is None:
            metadata["channel_number"] = int(chan.group(1))
            orientation = re.sub(r"\s*deg\b.*$", "", chan.group(2), flags=re.IGNORECASE)
            metadata["component"] = orientation.strip() or None
        station = _STATION_RE.match(text)
        if station is not None:
            metadata["station"] = station.group(1)
            if offset + 1 < len(header):
                metadata["station_name"] = re.split(r"\s{3,}", header[offset + 1].strip())[0]
        if text.lstrip().startswith("Rcrd of") and metadata["event"] is None:
            metadata["event"] = re.split(r"\s{3,}", text.strip())[0]
        peak = _PEAK_RE.search(text)
        if peak is not None:
            try:
                metadata["peak_header"] = dict(value=float(peak.group(1)), units=peak.group(2),
                                               time_s=float(peak.group(3)))
            except ValueError:
                pass
    return make_channel(values, value_lines, unit_factor(unit), file_dt, metadata, source,
                        dt_line=line)
