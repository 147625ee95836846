"""Shared text handling for the record readers (design time).

Every reader turns bytes into lines with :func:`text_lines`, reads numbers with
:func:`parse_number` / :func:`free_values` / :func:`fixed_values`, converts units
with :data:`UNIT_FACTORS_MPS2` (:func:`unit_factor`) and builds its records with
:func:`make_channel`, so that every failure is a
:class:`~nsbc_rt.errors.RecordError` naming the file and the line.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from nsbc_rt.config import GRAVITY_MPS2
from nsbc_rt.errors import RecordError
from nsbc_rt.records import Record

#: m/s^2 per unit of acceleration; g = 9.80665 m/s^2 (standard gravity), 1 gal = 0.01 m/s^2
UNIT_FACTORS_MPS2: dict[str, float] = {"g": GRAVITY_MPS2, "gal": 0.01, "m/s2": 1.0,
                                       "mm/s2": 0.001}

# spellings found in headers (lower case, blanks removed) -> canonical unit
_UNIT_ALIASES = {
    "g": "g", "g's": "g", "gs": "g", "(g)": "g",
    "gal": "gal", "gals": "gal", "cm/s2": "gal", "cm/s^2": "gal", "cm/s/s": "gal",
    "cm/sec2": "gal", "cm/sec/sec": "gal", "cm/sec^2": "gal", "cm/s**2": "gal",
    "gal(cm/s/s)": "gal", "gal(cm/s2)": "gal", "cm/sec**2": "gal",
    "m/s2": "m/s2", "m/s^2": "m/s2", "m/s/s": "m/s2", "m/sec2": "m/s2", "m/s**2": "m/s2",
    "mps2": "m/s2", "m/sec/sec": "m/s2",
    "mm/s2": "mm/s2", "mm/s^2": "mm/s2", "mm/s/s": "mm/s2",
}

#: the numbers the readers accept: fixed or E notation, Fortran D exponents (no nan/inf)
NUMBER_RE = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][-+]?\d+)?")
# control characters except TAB, LF, CR, FF (and the Ctrl-Z some DOS files end with)
_BINARY_RE = re.compile(r"[\x00-\x08\x0b\x0e-\x19\x1b-\x1f\x7f]")
_LINE_BREAK_RE = re.compile(r"\r\n|\r|\n")


def canonical_units(text: str) -> str | None:
    """Canonical unit name (a key of :data:`UNIT_FACTORS_MPS2`) for a spelling, or None."""
    return _UNIT_ALIASES.get(re.sub(r"\s+", "", text).lower().strip(".,;"))


def unit_factor(units: str, source: str | None = None, line: int | None = None) -> float:
    """m/s^2 per unit for a spelling of g, gal, m/s2 or mm/s2; RecordError otherwise."""
    name = canonical_units(units)
    if name is None:
        raise RecordError(f"unknown acceleration units {units!r} (known: g, gal, cm/s2, "
                          "m/s2, mm/s2)", file=source, line=line)
    return UNIT_FACTORS_MPS2[name]


def decode(data: bytes, encodings: Sequence[str] = ("utf-8", "latin-1")) -> tuple[str, str]:
    """Text and the first encoding of ``encodings`` that decodes ``data``."""
    for encoding in encodings:
        try:
            return data.decode(encoding), encoding
        except UnicodeDecodeError:
            continue
    return data.decode("latin-1"), "latin-1"


def text_lines(data: bytes, source: str, what: str,
               encodings: Sequence[str] = ("utf-8", "latin-1")) -> tuple[list[str], str]:
    """Decode to lines without line ends (CRLF, CR or LF); refuse empty and binary data.

    Parameters
    ----------
    data
        File bytes.
    source
        File name for messages.
    what
        Format description for messages, e.g. ``"a K-NET ASCII file"``.
    encodings
        Tried in order (latin-1 never fails).

    Returns
    -------
    lines, encoding
    """
    if not data.strip():
        raise RecordError(f"file is empty; expected {what}", file=source, line=1)
    text, encoding = decode(data, encodings)
    match = _BINARY_RE.search(text)
    if match is not None:
        line = len(_LINE_BREAK_RE.findall(text, 0, match.start())) + 1
        raise RecordError(f"control byte 0x{ord(match.group()):02x} in the file: expected "
                          f"{what}, this looks like binary data", file=source, line=line)
    lines = _LINE_BREAK_RE.split(text.rstrip("\x1a"))
    if lines and lines[-1] == "":
        lines.pop()
    if not any(line.strip() for line in lines):
        raise RecordError(f"file holds no text; expected {what}", file=source, line=1)
    return lines, encoding


def quote(text: str, limit: int = 60) -> str:
    """``repr`` of ``text`` stripped and cut to ``limit`` characters, for messages."""
    text = text.strip()
    return repr(text if len(text) <= limit else text[:limit] + "...")


def parse_number(token: str, source: str, line: int, what: str = "a number") -> float:
    """A finite float from a token matching :data:`NUMBER_RE`; RecordError otherwise."""
    token = token.strip()
    if NUMBER_RE.fullmatch(token) is None:
        raise RecordError(f"expected {what}, found {quote(token)}", file=source, line=line)
    value = float(token.replace("D", "E").replace("d", "e"))
    if not math.isfinite(value):
        raise RecordError(f"expected a finite number, found {quote(token)}", file=source,
                          line=line)
    return value


def parse_int(token: str, source: str, line: int, what: str = "an integer") -> int:
    """An int from a token of digits (optional sign); RecordError otherwise."""
    token = token.strip()
    if re.fullmatch(r"[-+]?\d{1,18}", token) is None:
        raise RecordError(f"expected {what}, found {quote(token)}", file=source, line=line)
    return int(token)


def free_values(lines: Sequence[str], first: int, count: int, source: str,
                what: str = "data") -> tuple[np.ndarray, np.ndarray, int]:
    """``count`` blank-separated numbers from ``lines[first:]``.

    Returns
    -------
    values, value_lines, next_index
        The numbers, the 1-based line of each, and the index of the line after
        the last one read.
    """
    values = np.empty(count)
    where = np.empty(count, dtype=np.int64)
    n = 0
    index = first
    while n < count:
        if index >= len(lines):
            raise RecordError(f"file ends after {n} of {count} {what} values (truncated "
                              "file?)", file=source, line=max(len(lines), 1))
        for token in lines[index].split():
            if n == count:
                raise RecordError(f"more {what} values on this line than the {count} the "
                                  f"header announces: {quote(token)}", file=source,
                                  line=index + 1)
            values[n] = parse_number(token, source, index + 1)
            where[n] = index + 1
            n += 1
        index += 1
    return values, where, index


def fixed_values(lines: Sequence[str], first: int, count: int, width: int, per_line: int,
                 source: str, what: str = "data") -> tuple[np.ndarray, np.ndarray, int]:
    """``count`` numbers in Fortran fixed-width fields (``per_line`` x ``width`` chars).

    Values may touch (``-0.12345-0.23456``): fields are cut by position, not by
    blanks.  Returns as :func:`free_values`.
    """
    values = np.empty(count)
    where = np.empty(count, dtype=np.int64)
    n = 0
    index = first
    while n < count:
        if index >= len(lines):
            raise RecordError(f"file ends after {n} of {count} {what} values (truncated "
                              "file?)", file=source, line=max(len(lines), 1))
        text = lines[index].rstrip()
        fields = [text[k:k + width] for k in range(0, len(text), width)]
        if len(fields) > per_line:
            raise RecordError(f"expected at most {per_line} values of {width} characters, "
                              f"the line has {len(text)} characters", file=source,
                              line=index + 1)
        for field_text in fields:
            if n == count:
                raise RecordError(f"more {what} values than the {count} the header "
                                  f"announces: {quote(field_text)}", file=source,
                                  line=index + 1)
            values[n] = parse_number(field_text, source, index + 1)
            where[n] = index + 1
            n += 1
        index += 1
    return values, where, index


def make_channel(values: np.ndarray, value_lines: np.ndarray, factor_mps2: float,
                 dt_s: float, metadata: dict[str, Any], source: str,
                 dt_line: int | None = None) -> Record:
    """A :class:`Record` of ``values * factor_mps2``, refusing non-finite results by line.

    ``metadata`` gets ``path``, ``npts`` and ``dt_s``; a dt that is not finite and
    positive is refused naming ``dt_line``.
    """
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise RecordError(f"sampling step must be a positive number of seconds, not {dt_s!r}",
                          file=source, line=dt_line)
    with np.errstate(over="ignore", invalid="ignore"):
        accel = np.asarray(values, dtype=np.float64) * factor_mps2
    bad = np.flatnonzero(~np.isfinite(accel))
    if bad.size:
        raise RecordError(f"value {values[bad[0]]!r} overflows when converted to m/s^2",
                          file=source, line=int(value_lines[bad[0]]))
    meta = {"station": None, "component": None, "event": None, **metadata,
            "path": source, "npts": int(accel.size), "dt_s": float(dt_s)}
    return Record(accel_mps2=accel, dt_s=float(dt_s), metadata=meta)


def is_horizontal(component: str | None) -> bool:
    """Whether a component name is horizontal (not up/down/vertical)."""
    if component is None:
        return True
    text = component.strip().upper()
    return not (text in ("UD", "U-D", "UP", "DOWN", "Z", "V", "VERT", "VERTICAL", "BHZ",
                         "HNZ", "BNZ", "HHZ")
                or text.startswith(("UP", "VERT", "DOWN")))
