"""Reader for COSMOS Volume 2 files (``.V2``, ``.V2c``; COSMOS strong-motion format v01.20).

Layout (the shared ``anchorage2018_cosmos_akbmr_ud.V2c``)::

    Corrected acceleration    (Format v01.20 with 13 text lines)
    ...                                          (the 13 text lines)
     100 Integer-header values follow on  10 lines, Format= (10I8)
    ...
     100 Real-header values follow on  20 lines, Format= (5F15.6)
    ...
       6 Comment line(s) follow, each starting with a "|":
    | ...
       42000 acceleration pts, approx  210 secs, units=cm/sec2(04),Format=(1E15.6)
       3.437285e-04
    ...
    End-of-data for ChanBNZ acceleration

Header values used (COSMOS v01.20, 1-based): real #62 = sampling interval
[ms] (the step), real #64/#65 = peak value and its time; the data line's
``approx <T> secs`` cross-checks it (the shared file's real #34, 0.02, is known
to be inconsistent (docs/RECORDS.md); the step used and
the check are kept in metadata).  Units come from the data line's ``units=``.
Values are cut by column using the data line's Fortran format.
"""

from __future__ import annotations

import re
from typing import Any

from nsbc_rt.errors import RecordError
from nsbc_rt.records import Record
from nsbc_rt.records.textio import (
    canonical_units,
    fixed_values,
    free_values,
    make_channel,
    parse_int,
    parse_number,
    quote,
    text_lines,
    unit_factor,
)

WHAT = "a COSMOS V2 file ('... (Format v01.20 with 13 text lines)')"

_FIRST_RE = re.compile(r"\(Format\s+v?\s*[\d.]+\s+with\s+(\d+)\s+text\s+lines\)", re.IGNORECASE)
_BLOCK_RE = re.compile(r"^\s*(\d+)\s+(Integer|Real)-header values follow on\s+(\d+)\s+lines",
                       re.IGNORECASE)
_COMMENT_RE = re.compile(r"^\s*(\d+)\s+Comment line", re.IGNORECASE)
_DATA_RE = re.compile(
    r"^\s*(\d+)\s+(acceleration|velocity|displacement)\s+pts,\s*approx\s+(\S+)\s+secs?,\s*"
    r"units\s*=\s*([^(,\s]+)(?:\(\s*\d+\s*\))?\s*,\s*Format\s*=\s*\(\s*(\d+)\s*[EFGefg]\s*"
    r"(\d+)\s*\.\s*(\d+)\s*\)", re.IGNORECASE)
_STATION_RE = re.compile(r"Code:\s*(\S+)")
_CHAN_RE = re.compile(r"Chan\s+(\S+?):\s*(\S*)")
#: real header positions (1-based) used
REAL_DT_MS = 62
REAL_PEAK = 64
REAL_PEAK_TIME = 65
UNKNOWN = -999.0


def parse_cosmos(data: bytes, source: str, *, units: str | None = None,
                 dt_s: float | None = None) -> list[Record]:
    """Parse a COSMOS V2 file into its (first) acceleration channel.

    Parameters
    ----------
    data, source
        File bytes and name (for messages and metadata).
    units, dt_s
        Refused if they contradict the file; ``dt_s`` is used when the real
        header leaves the step unknown (-999).

    Returns
    -------
    list of Record
        Records [m/s^2]; metadata ``format="cosmos-v2"``, ``station``,
        ``component``, ``event``, ``title``, ``units_in_file``,
        ``dt_source``, ``approx_duration_s``, ``peak_header`` (value, time),
        ``int_header``, ``real_header``, ``comments``, ``header_lines``.

    Raises
    ------
    RecordError
        Naming file and line.
    """
    lines, _ = text_lines(data, source, WHAT)
    first = _FIRST_RE.search(lines[0])
    if first is None:
        raise RecordError(f"expected '(Format v01.20 with 13 text lines)' on line 1, found "
                          f"{quote(lines[0])}", file=source, line=1)
    n_text = int(first.group(1))
    if not 1 <= n_text <= 1000:
        raise RecordError(f"implausible number of text lines {n_text}", file=source, line=1)
    index = n_text
    ints, index = _header_block(lines, index, "Integer", source)
    reals, index = _header_block(lines, index, "Real", source)
    comments: list[str] = []
    if index < len(lines):
        comment = _COMMENT_RE.match(lines[index])
        if comment is not None:
            count = int(comment.group(1))
            comments = lines[index + 1:index + 1 + count]
            index += 1 + count
    records = []
    while index < len(lines):
        if not lines[index].strip() or lines[index].lstrip().lower().startswith("end-of-data"):
            index += 1
            continue
        record, index = _data_block(lines, index, reals, units, dt_s, source, ints, comments,
                                    n_text)
        if record is not None:
            records.append(record)
    if not records:
        raise RecordError("no '<n> acceleration pts, approx <T> secs, units=..., Format=(...)' "
                          "data block (truncated file?)", file=source, line=max(len(lines), 1))
    return records


def _header_block(lines: list[str], index: int, kind: str, source: str
                  ) -> tuple[list[float], int]:
    if index >= len(lines):
        raise RecordError(f"file ends before the {kind}-header line (truncated file?)",
                          file=source, line=max(len(lines), 1))
    match = _BLOCK_RE.match(lines[index])
    if match is None or match.group(2).lower() != kind.lower():
        raise RecordError(f"expected '<n> {kind}-header values follow on <k> lines', found "
                          f"{quote(lines[index])}", file=source, line=index + 1)
    count, n_lines = int(match.group(1)), int(match.group(3))
    if count > 10000 or n_lines > 10000:
        raise RecordError(f"implausible header size {count} values on {n_lines} lines",
                          file=source, line=index + 1)
    if index + 1 + n_lines > len(lines):
        raise RecordError(f"file ends inside the {kind}-header block (truncated file?)",
                          file=source, line=max(len(lines), 1))
    values, _, after = free_values(lines[:index + 1 + n_lines], index + 1, count, source,
                                   f"{kind}-header")
    if after != index + 1 + n_lines:
        raise RecordError(f"{count} {kind}-header values end before the {n_lines} lines the "
                          "header announces", file=source, line=after + 1)
    return [float(v) for v in values], after


def _data_block(lines: list[str], index: int, reals: list[float], units: str | None,
                dt_s: float | None, source: str, ints: list[float], comments: list[str],
                n_text: int) -> tuple[Record | None, int]:
    line = index + 1
    match = _DATA_RE.match(lines[index])
    if match is None:
        raise RecordError(f"expected '<n> acceleration pts, approx <T> secs, units=<u>, "
                          f"Format=(<k>E<w>.<d>)', found {quote(lines[index])}", file=source,
                          line=line)
    npts = parse_int(match.group(1), source, line, "the number of points")
    if npts <= 0:
        raise RecordError("number of points must be positive", file=source, line=line)
    approx = parse_number(match.group(3), source, line, "the approximate duration [s]")
    per_line, width = int(match.group(5)), int(match.group(6))
    if not (1 <= per_line <= 40 and 1 <= width <= 40):
        raise RecordError(f"implausible data format {per_line}E{width}", file=source, line=line)
    values, value_lines, after = fixed_values(lines, index + 1, npts, width, per_line, source,
                                              match.group(2).lower())
    if match.group(2).lower() != "acceleration":
        return None, after
    unit = canonical_units(match.group(4))
    if unit is None:
        raise RecordError(f"unknown units {quote(match.group(4))}", file=source, line=line)
    if units is not None and canonical_units(units) != unit:
        raise RecordError(f"the file states {unit}, not {units!r}", file=source, line=line)
    header_dt = reals[REAL_DT_MS - 1] / 1000.0 if len(reals) >= REAL_DT_MS else UNKNOWN
    if header_dt > 0:
        step, dt_source = header_dt, f"real header #{REAL_DT_MS} (sampling interval, ms)"
        if dt_s is not None and abs(dt_s - step) > 1e-9 * step:
            raise RecordError(f"the header says dt = {step} s, not {dt_s} s", file=source,
                              line=line)
    elif dt_s is not None:
        step, dt_source = float(dt_s), "given by the user"
    else:
        raise RecordError(f"real header #{REAL_DT_MS} (sampling interval) is unknown; give the "
                          "step (--dt)", file=source, line=line)
    # the data line's approximate duration must agree with npts x dt to 2 %
    if approx > 0 and abs(npts * step - approx) > 0.02 * approx:
        raise RecordError(f"{npts} points x dt {step} s = {npts * step:g} s, but the data "
                          f"line says approx {approx:g} s", file=source, line=line)
    text = lines[:n_text]
    station = _STATION_RE.search(" ".join(text))
    chan = _CHAN_RE.search(text[7] if len(text) > 7 else "")
    metadata: dict[str, Any] = dict(
        format="cosmos-v2",
        title=text[0].strip(),
        event=text[1].strip() if len(text) > 1 else None,
        station=station.group(1) if station else None,
        component=_component(comments, chan),
        units_in_file=unit, units_stated=True,
        dt_source=dt_source, approx_duration_s=approx,
        peak_header=dict(value=reals[REAL_PEAK - 1], time_s=reals[REAL_PEAK_TIME - 1])
        if len(reals) >= REAL_PEAK_TIME else None,
        int_header=ints, real_header=reals, comments=comments,
        header_lines=text,
    )
    return make_channel(values, value_lines, unit_factor(unit), step, metadata, source,
                        dt_line=line), after


def _component(comments: list[str], chan: re.Match | None) -> str | None:
    """SEED channel code from a ``<SCNL>STA.CHA.NET.LOC`` comment, else the text header's."""
    for text in comments:
        scnl = re.search(r"<SCNL>\s*([^.\s]+)\.([^.\s]+)", text)
        if scnl is not None:
            return scnl.group(2)
    if chan is not None and chan.group(2) not in ("", "?"):
        return chan.group(2)
    return None
