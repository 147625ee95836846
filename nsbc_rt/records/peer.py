"""Reader for PEER NGA ``.AT2`` acceleration files (units of g).

Accepted layouts (all seen in real files of the shared record collection):

* NGA-West2::

      PEER NGA STRONG MOTION DATABASE RECORD
      Kobe Japan, 1/16/1995, KJMA, 0
      ACCELERATION TIME SERIES IN UNITS OF G
      NPTS =   7500 , DT =   .020 SEC ,          (or "NPTS=   5372, DT=   .0100 SEC,")
        -.1416764E-03  -.1418977E-03 ...         (5E15.7 per line)

* NGA-West1, with the filter corners on the NPTS line::

      NPTS=   5435, DT=   .0100 SEC,   0 POLE @    13.90000 HZ,  -5 POLE @      .10000

* the old PEER layout ``  3000   .01000   NPTS, DT``;
* "AT2-like" files with free-text header lines and fixed-format values, e.g. the
  Peknold El Centro file (4 header lines, 8F10.5, last row short, no final
  newline).

The header is every line up to and including the first line (among the first
:data:`HEADER_SEARCH_LINES`) that states NPTS and DT; every later line is data.
Values may be fixed or E notation (Fortran ``D`` exponents too), separated by
blanks; fixed-width values that touch (``-0.12345-0.23456``) are split.  The
number of values must equal NPTS.  Acceleration is converted from g to m/s^2
with g = 9.80665 m/s^2.

Every failure is a :class:`~nsbc_rt.errors.RecordError` whose message names the
file, the line and what was expected there.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from nsbc_rt.config import GRAVITY_MPS2
from nsbc_rt.errors import RecordError
from nsbc_rt.records import Record

#: the NPTS/DT line must be among this many first lines
HEADER_SEARCH_LINES = 10

#: line number [1-based] where a PEER file has its NPTS/DT line
_PEER_NPTS_LINE = 4

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][-+]?\d+)?"
_NUMBER_RE = re.compile(_NUMBER)
# touching fixed-width values ("-0.12345-0.23456"): every piece has a decimal point and
# every piece after the first a sign (only a signed value can fill its whole field)
_DECIMAL_NUMBER = r"(?:\d+\.\d*|\.\d+)(?:[EeDd][-+]?\d+)?"
_CONCATENATED_RE = re.compile(rf"[-+]?{_DECIMAL_NUMBER}(?:[-+]{_DECIMAL_NUMBER})+")
_DECIMAL_NUMBER_RE = re.compile(rf"[-+]?{_DECIMAL_NUMBER}")

_NPTS_RE = re.compile(r"\bNPTS\s*[=:]\s*([^\s,]*)", re.IGNORECASE)
_DT_RE = re.compile(r"\bDT\s*[=:]\s*([^\s,]*)", re.IGNORECASE)
_OLD_PEER_RE = re.compile(r"^\s*(\S+)\s+(\S+)\s+NPTS\s*,\s*DT\b", re.IGNORECASE)
_POLE_RE = re.compile(rf"({_NUMBER})\s+POLE\s*@\s*({_NUMBER})", re.IGNORECASE)
_UNITS_RE = re.compile(r"\bUNITS\s+(?:OF|ARE|IN)\s*[:=]?\s*\(?\s*([^\s),;]+)", re.IGNORECASE)
_QUANTITY_RE = re.compile(r"\b(ACCELERATION|VELOCITY|DISPLACEMENT)\b", re.IGNORECASE)
_G_UNITS = {"g", "g's", "gs"}
# bytes that never occur in a text record (control characters except TAB, LF, CR, FF)
_BINARY_RE = re.compile(r"[\x00-\x08\x0b\x0e-\x1f\x7f]")
_LINE_BREAK_RE = re.compile(r"\r\n|\r|\n")


def read_at2(path: str | Path) -> Record:
    """Read a PEER ``.AT2`` file (see the module docstring for the layouts).

    Parameters
    ----------
    path
        The file.

    Returns
    -------
    Record
        Acceleration [m/s^2]; metadata ``format="peer-at2"``, ``event``,
        ``date``, ``station``, ``component`` (``None`` when the header is free
        text), ``title`` (first line), ``header_style``, ``filter_poles``
        (list of ``(poles, corner_hz)``, NGA-West1 headers only),
        ``units_in_file="g"``, ``units_stated`` (False: the header names no
        units and g is assumed), ``npts``, ``dt_s``, ``header_lines``,
        ``gravity_mps2``.

    Raises
    ------
    RecordError
        If the file cannot be read or is not a valid AT2 file; the message names
        the file, the line and what was expected.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RecordError(f"cannot read record: {exc.strerror or exc}", file=str(path)) from exc
    return parse_at2(data, source=str(path))


def parse_at2(data: bytes, source: str = "<AT2>") -> Record:
    """Parse the bytes of an AT2 file; ``source`` names it in messages and metadata.

    See :func:`read_at2` for what is returned and raised.
    """
    lines = _text_lines(data, source)
    header_index, npts, dt_s = _find_npts_line(lines, source)
    header = lines[: header_index + 1]
    units_stated = _check_units(header, source)
    values_g, value_lines = _parse_values(lines, header_index + 1, npts, source,
                                          header_index + 1)
    with np.errstate(over="ignore"):
        accel = values_g * GRAVITY_MPS2
    overflow = np.flatnonzero(~np.isfinite(accel))
    if overflow.size:
        raise RecordError(f"value {values_g[overflow[0]]!r} g overflows when converted to "
                          "m/s^2", file=source, line=value_lines[overflow[0]])
    metadata = _header_metadata(header)
    metadata.update(
        format="peer-at2",
        path=source,
        units_in_file="g",
        units_stated=units_stated,
        npts=npts,
        dt_s=dt_s,
        header_lines=list(header),
        gravity_mps2=GRAVITY_MPS2,
    )
    return Record(accel_mps2=accel, dt_s=dt_s, metadata=metadata)


def parse_at2_channels(data: bytes, source: str, *, units: str | None = None,
                       dt_s: float | None = None) -> list[Record]:
    """The registry's entry point: :func:`parse_at2` as a one-channel list.

    ``units`` (``g``, ``gal``, ``m/s2``) replaces the assumed g of a header that
    states no units and is refused if the header states other units; ``dt_s``
    is refused if it differs from the header's DT.
    """
    from nsbc_rt.records.textio import UNIT_FACTORS_MPS2, canonical_units, unit_factor

    record = parse_at2(data, source)
    meta = dict(record.metadata)
    npts_line = len(meta["header_lines"])
    if dt_s is not None and abs(dt_s - record.dt_s) > 1e-9 * record.dt_s:
        raise RecordError(f"the header says DT = {record.dt_s} s, not {dt_s} s", file=source,
                          line=npts_line)
    if units is None or canonical_units(units) == "g":
        return [record]
    factor = unit_factor(units, source)
    if meta["units_stated"]:
        raise RecordError(f"the header states units of g, not {units!r}", file=source,
                          line=npts_line)
    meta["units_in_file"] = canonical_units(units)
    meta["units_stated"] = True
    accel = record.accel_mps2 / UNIT_FACTORS_MPS2["g"] * factor
    return [Record(accel_mps2=accel, dt_s=record.dt_s, metadata=meta)]


# --------------------------------------------------------------------------- text
def _text_lines(data: bytes, source: str) -> list[str]:
    """Decode to text lines (without line ends); refuse empty and binary data."""
    if not data.strip():
        raise RecordError("file is empty; expected an AT2 header (title lines, then "
                          "'NPTS= <n>, DT= <s> SEC')", file=source, line=1)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        # header free text in some legacy 8-bit code page; data lines are checked later
        text = data.decode("latin-1")
    match = _BINARY_RE.search(text)
    if match is not None:
        line = text.count("\n", 0, match.start()) + 1
        raise RecordError(
            f"control byte 0x{ord(match.group()):02x} in the file: expected a text AT2 file, "
            "this looks like binary data", file=source, line=line)
    lines = _LINE_BREAK_RE.split(text)
    if lines and lines[-1] == "":
        lines.pop()
    return lines


# --------------------------------------------------------------------------- header
def _find_npts_line(lines: list[str], source: str) -> tuple[int, int, float]:
    """Index of the NPTS/DT line, NPTS and DT [s]."""
    for index, text in enumerate(lines[:HEADER_SEARCH_LINES]):
        old = _OLD_PEER_RE.match(text)
        if old is not None:
            npts_text, dt_text = old.groups()
        else:
            npts_match = _NPTS_RE.search(text)
            dt_match = _DT_RE.search(text)
            if npts_match is None and dt_match is None:
                continue
            if npts_match is None or dt_match is None:
                missing = "NPTS=" if npts_match is None else "DT="
                raise RecordError(
                    f"header line has no {missing} field: expected 'NPTS= <n>, DT= <s> SEC', "
                    f"found {_quote(text)}", file=source, line=index + 1)
            npts_text, dt_text = npts_match.group(1), dt_match.group(1)
        return index, _npts(npts_text, text, source, index + 1), _dt(dt_text, text, source,
                                                                     index + 1)
    if len(lines) < _PEER_NPTS_LINE:
        raise RecordError(
            f"file ends after {len(lines)} line(s), before the header line "
            "'NPTS= <n>, DT= <s> SEC' (expected on line 4 of a PEER file)",
            file=source, line=max(len(lines), 1))
    raise RecordError(
        f"expected the header line 'NPTS= <n>, DT= <s> SEC' (searched lines 1-"
        f"{min(len(lines), HEADER_SEARCH_LINES)}), found {_quote(lines[_PEER_NPTS_LINE - 1])} "
        "on line 4", file=source, line=_PEER_NPTS_LINE)


def _npts(text: str, line_text: str, source: str, line: int) -> int:
    if not re.fullmatch(r"\+?\d+", text):
        raise RecordError(f"NPTS must be a positive integer, found {_quote(text)} in "
                          f"{_quote(line_text)}", file=source, line=line)
    npts = int(text)
    if npts <= 0:
        raise RecordError(f"NPTS must be a positive integer, found {npts}", file=source,
                          line=line)
    return npts


def _dt(text: str, line_text: str, source: str, line: int) -> float:
    number = _NUMBER_RE.fullmatch(text)
    dt = _to_float(text) if number is not None else math.nan
    if not (math.isfinite(dt) and dt > 0.0):
        raise RecordError(f"DT must be a positive number of seconds, found {_quote(text)} in "
                          f"{_quote(line_text)}", file=source, line=line)
    return dt


def _check_units(header: list[str], source: str) -> bool:
    """Whether the header states units of g (else g is assumed); RecordError for other units."""
    for index, text in enumerate(header):
        quantity = _QUANTITY_RE.search(text)
        if quantity is not None and "TIME SERIES" in text.upper() \
                and quantity.group(1).upper() != "ACCELERATION":
            raise RecordError(
                f"expected an acceleration time series, the header says "
                f"{_quote(text.strip())} (a PEER .VT2/.DT2 file?)", file=source, line=index + 1)
        units = _UNITS_RE.search(text)
        if units is not None:
            unit = units.group(1).strip(".").lower()
            if unit not in _G_UNITS:
                raise RecordError(
                    f"expected acceleration in units of g, the header says "
                    f"{_quote(units.group(1))}", file=source, line=index + 1)
            return True
    return False


def _header_metadata(header: list[str]) -> dict[str, Any]:
    """Event, date, station, component and header style from the header lines."""
    meta: dict[str, Any] = dict(event=None, date=None, station=None, component=None,
                                title=header[0].strip() if header else "",
                                filter_poles=[])
    npts_line = header[-1]
    poles = [(float(_to_float(n)), float(_to_float(f))) for n, f in _POLE_RE.findall(npts_line)]
    meta["filter_poles"] = poles
    is_peer = bool(header) and header[0].strip().upper().startswith("PEER")
    if is_peer and len(header) >= 2:
        parts = [p.strip() for p in header[1].split(",")]
        if len(parts) >= 4:
            meta.update(event=parts[0], date=parts[1], station=", ".join(parts[2:-1]),
                        component=parts[-1])
        else:
            meta["event"] = header[1].strip() or None
    if _OLD_PEER_RE.match(npts_line):
        style = "peer-legacy"
    elif poles:
        style = "peer-nga-west1"
    elif is_peer:
        style = "peer-nga-west2"
    else:
        style = "at2-like"
    meta["header_style"] = style
    return meta


# --------------------------------------------------------------------------- values
def _parse_values(lines: list[str], first: int, npts: int, source: str,
                  npts_line: int) -> tuple[np.ndarray, list[int]]:
    """NPTS values [g] from ``lines[first:]`` and the line of each; RecordError otherwise."""
    values: list[float] = []
    where: list[int] = []
    for index in range(first, len(lines)):
        text = lines[index]
        line = index + 1
        for token in text.split():
            if _NUMBER_RE.fullmatch(token):
                numbers = [token]
            elif _CONCATENATED_RE.fullmatch(token):
                numbers = _DECIMAL_NUMBER_RE.findall(token)
            else:
                raise RecordError(f"expected a number, found {_quote(token)}",
                                  file=source, line=line)
            for number in numbers:
                if len(values) == npts:
                    raise RecordError(
                        f"more values than NPTS = {npts} (line {npts_line}): expected the data "
                        f"to end before {_quote(number)}", file=source, line=line)
                value = _to_float(number)
                if not math.isfinite(value):
                    raise RecordError(f"expected a finite number, found {_quote(number)}",
                                      file=source, line=line)
                values.append(value)
                where.append(line)
    if len(values) < npts:
        last = max(len(lines), first)
        raise RecordError(
            f"file ends after {len(values)} of NPTS = {npts} values (line {npts_line}): "
            "expected more data (truncated file?)", file=source, line=last)
    return np.asarray(values, dtype=np.float64), where


def _to_float(text: str) -> float:
    """A number matched by the regexes above (which exclude nan/inf) as float."""
    return float(text.replace("D", "E").replace("d", "e"))


def _quote(text: str, limit: int = 60) -> str:
    text = text.strip()
    return repr(text if len(text) <= limit else text[:limit] + "...")
