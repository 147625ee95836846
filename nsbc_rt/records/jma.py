"""Reader for JMA strong-motion CSV files (気象庁 強震観測データ, Shift_JIS).

Layout (the shared ``noto2024_jma_*.csv``)::

    SITE CODE= 47274<station name in Shift_JIS>   ,37.4962,137.2705, 15.86,7.6,...
     LAT.=   37.4504
     LON.=  137.3589
     SAMPLING RATE= 100Hz
     UNIT  = gal(cm/s/s)
    INITIAL TIME = 2024 01 01 16 09 50
     NS,EW,UD
    -0.027,-0.132,-0.023
    ...

Quirks handled: Shift_JIS station names (decoded with Shift_JIS, falling back
to latin-1 for the header only: the data are ASCII), every line optionally
padded with trailing commas (``,,,,,,,``), irregular blanks, CRLF or LF.  The
``SITE CODE`` line's comma fields after the name are the epicentre latitude,
longitude, depth [km] and magnitude (kept as metadata).  Columns are named by
the ``NS,EW,UD`` line; each becomes one channel.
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
    unit_factor,
)

WHAT = "a JMA strong-motion CSV file ('SITE CODE=' ... 'NS,EW,UD', then values)"

_KEY_RE = re.compile(r"^\s*([A-Z][A-Z .]*?)\s*=\s*(.*)$")
_RATE_RE = re.compile(r"^\s*(\d+(?:\.\d*)?)\s*Hz\s*$", re.IGNORECASE)
_UNIT_RE = re.compile(r"^\s*([^\s(]+)")
#: the column-name line must be among this many first lines
HEADER_SEARCH_LINES = 12


def parse_jma(data: bytes, source: str, *, units: str | None = None,
              dt_s: float | None = None) -> list[Record]:
    """Parse a JMA CSV file into one record per column (NS, EW, UD).

    Parameters
    ----------
    data, source
        File bytes and name (for messages and metadata).
    units, dt_s
        The user's units and step, used where the header does not state them
        and refused where they contradict it.

    Returns
    -------
    list of Record
        One per column [m/s^2]; metadata ``format="jma-csv"``, ``station``
        (site code and name), ``site_code``, ``component``, ``event``,
        ``initial_time``, ``epicentre`` (lat, lon, depth_km, magnitude),
        ``units_in_file``, ``encoding``, ``header_lines``.

    Raises
    ------
    RecordError
        Naming file and line.
    """
    lines, encoding = text_lines(data, source, WHAT, ("utf-8", "shift_jis", "latin-1"))
    header: dict[str, tuple[str, int]] = {}
    columns_index = None
    for index, raw in enumerate(lines[:HEADER_SEARCH_LINES]):
        text = raw.rstrip().rstrip(",")
        match = _KEY_RE.match(text)
        if match is not None:
            header[match.group(1).strip().upper()] = (match.group(2), index + 1)
            continue
        names = [part.strip() for part in text.split(",")]
        if names and all(re.fullmatch(r"[A-Za-z]{1,4}\d?", n) for n in names):
            columns_index = index
            break
    if "SITE CODE" not in header:
        raise RecordError(f"expected 'SITE CODE= ...' on line 1, found "
                          f"{quote(lines[0])}; expected {WHAT}", file=source, line=1)
    if columns_index is None:
        last = min(len(lines), HEADER_SEARCH_LINES)
        raise RecordError(f"no column-name line like 'NS,EW,UD' in lines 1-{last}",
                          file=source, line=last)
    names = [n.strip().upper() for n in lines[columns_index].rstrip().rstrip(",").split(",")]

    file_dt = None
    if "SAMPLING RATE" in header:
        text, line = header["SAMPLING RATE"]
        rate = _RATE_RE.match(text.rstrip(", "))
        if rate is None or float(rate.group(1)) <= 0:
            raise RecordError(f"expected 'SAMPLING RATE= <n>Hz', found {quote(text)}",
                              file=source, line=line)
        file_dt = 1.0 / float(rate.group(1))
        if dt_s is not None and abs(dt_s - file_dt) > 1e-9 * file_dt:
            raise RecordError(f"the header says {rate.group(1)} Hz, not dt = {dt_s} s",
                              file=source, line=line)
    elif dt_s is None:
        raise RecordError("no 'SAMPLING RATE= <n>Hz' line in the header; give the step "
                          "(--dt)", file=source, line=columns_index + 1)
    step = file_dt if file_dt is not None else float(dt_s)

    units_in_file, units_line, stated = _units(header, units, source, columns_index + 1)
    factor = unit_factor(units_in_file, source, units_line)

    values, value_lines = _table(lines, columns_index + 1, len(names), source)
    site_text, _ = header["SITE CODE"]
    site_fields = [part.strip() for part in site_text.split(",")]
    site = site_fields[0] if site_fields else ""
    code = re.match(r"\d+", site)
    epicentre = [_maybe_float(f) for f in site_fields[1:5]]
    initial = header.get("INITIAL TIME", ("", 0))[0].rstrip(", ") or None
    event = None
    if len(epicentre) == 4 and epicentre[3] is not None:
        event = f"M{epicentre[3]} {initial or ''}".strip()
    common: dict[str, Any] = dict(
        format="jma-csv",
        station=site or None,
        site_code=code.group() if code else None,
        event=event,
        initial_time=initial,
        epicentre=dict(zip(("lat", "lon", "depth_km", "magnitude"), epicentre, strict=False)),
        station_lat=_maybe_float(header.get("LAT.", ("", 0))[0].rstrip(", ")),
        station_lon=_maybe_float(header.get("LON.", ("", 0))[0].rstrip(", ")),
        units_in_file=units_in_file,
        units_stated=stated,
        encoding=encoding,
        header_lines=lines[: columns_index + 1],
    )
    return [make_channel(values[:, k], value_lines, factor, step,
                         {**common, "component": name}, source)
            for k, name in enumerate(names)]


def _units(header: dict[str, tuple[str, int]], units: str | None, source: str,
           fallback_line: int) -> tuple[str, int, bool]:
    if "UNIT" not in header:
        if units is None:
            raise RecordError("no 'UNIT = ...' line in the header; give the units "
                              "(--units g|gal|m/s2)", file=source, line=fallback_line)
        return units, fallback_line, False
    text, line = header["UNIT"]
    text = text.rstrip(", ")
    unit = canonical_units(text)
    if unit is None:
        first = _UNIT_RE.match(text)
        unit = canonical_units(first.group(1)) if first else None
    if unit is None:
        raise RecordError(f"unknown units {quote(text)} (expected gal, g or m/s2)",
                          file=source, line=line)
    if units is not None and canonical_units(units) != unit:
        raise RecordError(f"the header states {unit}, not {units!r}", file=source, line=line)
    return unit, line, True


def _table(lines: list[str], first: int, ncols: int, source: str
           ) -> tuple[np.ndarray, np.ndarray]:
    rows: list[list[float]] = []
    where: list[int] = []
    for index in range(first, len(lines)):
        text = lines[index].strip().rstrip(",").strip()
        if not text:
            continue
        parts = text.split(",")
        if len(parts) != ncols:
            raise RecordError(f"expected {ncols} comma-separated values, found {len(parts)}: "
                              f"{quote(text)}", file=source, line=index + 1)
        rows.append([parse_number(p, source, index + 1) for p in parts])
        where.append(index + 1)
    if not rows:
        raise RecordError("no data after the column names (truncated file?)", file=source,
                          line=max(len(lines), 1))
    return np.asarray(rows, dtype=np.float64), np.asarray(where)


def _maybe_float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None
