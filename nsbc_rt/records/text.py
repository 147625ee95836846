"""Reader for plain-text acceleration files: one column, or time plus one or more columns.

Accepted (e.g. the shared ``elcentro1940_ns_timeacc.dat``, ``time<TAB>acc``, CRLF):

* values separated by blanks, tabs, commas or semicolons, one sample per line;
* one column (acceleration; the step must be given, ``dt_s``) or two or more
  columns whose first is time [s] (uniform step, checked to 1e-6 relative and
  1e-9 s) and the others acceleration channels (``col2``, ``col3`` ...);
* comment lines starting with ``#``, ``%`` or ``//`` anywhere, blank lines, and
  non-numeric header lines before the first data line (a header whose fields
  name the columns names the channels);
* ``dt = 0.01`` or ``units = g`` in a comment or header line.

The units are not in the data: they must be given (``units``: g, gal, m/s2) or
stated in a header line; a unit given twice must agree.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from nsbc_rt.errors import RecordError
from nsbc_rt.records import Record
from nsbc_rt.records.textio import (
    NUMBER_RE,
    canonical_units,
    make_channel,
    parse_number,
    quote,
    text_lines,
    unit_factor,
)

WHAT = "a plain-text record (one column of acceleration, or time and acceleration columns)"

_SPLIT_RE = re.compile(r"[\s,;]+")
_COMMENT_PREFIXES = ("#", "%", "//", "!")
_DT_RE = re.compile(r"\b(?:dt|delta|time step|step)\s*[=:]\s*"
                    r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][-+]?\d+)?)", re.IGNORECASE)
_UNITS_RE = re.compile(r"\bunits?\s*[=:]\s*\(?\s*([^\s),;]+)", re.IGNORECASE)
#: relative tolerance on a uniform time column
TIME_RTOL = 1e-6
#: header lines allowed before the first data line
MAX_HEADER_LINES = 50


def parse_text(data: bytes, source: str, *, units: str | None = None,
               dt_s: float | None = None) -> list[Record]:
    """Parse a plain-text record (see the module docstring).

    Parameters
    ----------
    data, source
        File bytes and name (for messages and metadata).
    units
        Acceleration units of the values (g, gal, m/s2, mm/s2).
    dt_s
        Step [s]; required for one column, checked against a time column.

    Returns
    -------
    list of Record
        One per acceleration column [m/s^2]; metadata ``format="text"``,
        ``component`` (column name), ``has_time_column``, ``units_in_file``,
        ``header_lines``.

    Raises
    ------
    RecordError
        Naming file and line.
    """
    lines, _ = text_lines(data, source, WHAT)
    header: list[tuple[int, str]] = []
    rows: list[list[float]] = []
    where: list[int] = []
    ncols = None
    for index, raw in enumerate(lines):
        text = raw.strip()
        if not text:
            continue
        if text.startswith(_COMMENT_PREFIXES):
            header.append((index + 1, text))
            continue
        tokens = [t for t in _SPLIT_RE.split(text) if t]
        if not tokens:  # only separators
            continue
        if ncols is None and not all(NUMBER_RE.fullmatch(t) for t in tokens):
            if len(header) >= MAX_HEADER_LINES:
                raise RecordError(f"expected numbers, found {quote(text)} (more than "
                                  f"{MAX_HEADER_LINES} header lines)", file=source,
                                  line=index + 1)
            header.append((index + 1, text))
            continue
        if ncols is None:
            ncols = len(tokens)
        if len(tokens) != ncols:
            raise RecordError(f"expected {ncols} value(s) per line as on line {where[0]}, "
                              f"found {len(tokens)}: {quote(text)}", file=source,
                              line=index + 1)
        rows.append([parse_number(t, source, index + 1) for t in tokens])
        where.append(index + 1)
    if not rows:
        raise RecordError(f"no numeric data lines; expected {WHAT}", file=source,
                          line=max(len(lines), 1))
    table = np.asarray(rows, dtype=np.float64)
    value_lines = np.asarray(where)
    header_dt, dt_line = _header_dt(header, source)
    if dt_s is not None and header_dt is not None and abs(dt_s - header_dt) > 1e-9 * dt_s:
        raise RecordError(f"the header says dt = {header_dt} s, not {dt_s} s", file=source,
                          line=dt_line)
    given_dt = dt_s if dt_s is not None else header_dt
    unit, unit_line = _units(header, units, source, where[0])
    factor = unit_factor(unit, source, unit_line)
    if table.shape[1] == 1:
        if given_dt is None:
            raise RecordError("one column and no time: give the step (--dt SECONDS or "
                              "'dt = ...' in a header line)", file=source, line=where[0])
        step = float(given_dt)
        if dt_s is None and not step > 0:
            raise RecordError(f"dt must be a positive number of seconds, not {step!r}",
                              file=source, line=dt_line)
        channels = table
        names = ["acc"]
        has_time = False
    else:
        step = _time_step(table[:, 0], value_lines, source)
        if given_dt is not None and abs(given_dt - step) > TIME_RTOL * step + 1e-9:
            raise RecordError(f"the time column has a step of {step:g} s, not dt = "
                              f"{given_dt} s", file=source, line=where[1])
        channels = table[:, 1:]
        names = _column_names(header, table.shape[1])[1:]
        has_time = True
    common: dict[str, Any] = dict(format="text", units_in_file=unit, units_stated=True,
                                  has_time_column=has_time,
                                  time_start_s=float(table[0, 0]) if has_time else 0.0,
                                  header_lines=[t for _, t in header])
    return [make_channel(channels[:, k], value_lines, factor, step,
                         {**common, "component": name}, source, dt_line=where[0])
            for k, name in enumerate(names)]


def _time_step(time: np.ndarray, value_lines: np.ndarray, source: str) -> float:
    if time.size < 2:
        raise RecordError("one line of time and acceleration: cannot tell the step",
                          file=source, line=int(value_lines[0]))
    steps = np.diff(time)
    first = float(steps[0])
    if not first > 0:
        raise RecordError("the first column is not an increasing time", file=source,
                          line=int(value_lines[1]))
    bad = np.flatnonzero(np.abs(steps - first) > TIME_RTOL * first + 1e-9)
    if bad.size:
        k = int(bad[0])
        raise RecordError(f"the time column is not uniform: step {steps[k]:g} s here, "
                          f"{first:g} s between the first two lines (is the first column "
                          "time?)", file=source, line=int(value_lines[k + 1]))
    return float((time[-1] - time[0]) / (time.size - 1))


def _header_dt(header: list[tuple[int, str]], source: str) -> tuple[float | None, int | None]:
    for line, text in header:
        match = _DT_RE.search(text)
        if match is not None:
            return parse_number(match.group(1), source, line, "the step dt [s]"), line
    return None, None


def _units(header: list[tuple[int, str]], units: str | None, source: str,
           first_data_line: int) -> tuple[str, int | None]:
    for line, text in header:
        match = _UNITS_RE.search(text)
        if match is None:
            continue
        stated = canonical_units(match.group(1))
        if stated is None:
            raise RecordError(f"unknown units {quote(match.group(1))}", file=source, line=line)
        if units is not None and canonical_units(units) != stated:
            raise RecordError(f"the header states {stated}, not {units!r}", file=source,
                              line=line)
        return stated, line
    if units is None:
        raise RecordError("a plain-text record does not say its units: give them "
                          "(--units g|gal|m/s2)", file=source, line=first_data_line)
    return units, None


def _column_names(header: list[tuple[int, str]], ncols: int) -> list[str]:
    """Names from the last header line with ``ncols`` fields, else ``col1``, ``col2`` ..."""
    for _, text in reversed(header):
        fields = [f for f in _SPLIT_RE.split(text.lstrip("#%/! ")) if f]
        if len(fields) == ncols:
            return fields
    return [f"col{k + 1}" for k in range(ncols)]
