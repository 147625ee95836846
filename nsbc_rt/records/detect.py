"""Recognise a record's format from its content (design time).

Each format has a signature in its first lines; :func:`detect_format` tries
them from the most specific to the least (plain text last) and returns the
registry name (see :func:`nsbc_rt.records.record_formats`), or ``None`` when
nothing matches (the caller then falls back to the file suffix).

Signatures:

* ``cosmos-v2``: line 1 contains ``(Format v<version> with <n> text lines)``;
* ``csmip-v2``: line 1 starts ``Corrected accelerogram`` and one of the first
  80 lines is ``<n> points of accel data equally spaced at ...``;
* ``knet``: line 1 starts ``Origin Time`` and one of the first 17 lines
  ``Scale Factor``;
* ``jma-csv``: line 1 starts ``SITE CODE=``;
* ``peer-at2``: one of the first 10 lines carries ``NPTS=`` and ``DT=`` (or the
  legacy ``<n> <dt> NPTS, DT``);
* ``text``: every non-comment line among the first 200 after at most a few
  header lines is numbers separated by blanks, tabs, commas or semicolons,
  with the same count on each line (at most 20).
"""

from __future__ import annotations

import re

from nsbc_rt.records.textio import NUMBER_RE, decode

#: bytes looked at
SNIFF_BYTES = 65536

_COSMOS_RE = re.compile(r"\(Format\s+v?\s*[\d.]+\s+with\s+\d+\s+text\s+lines\)", re.IGNORECASE)
_CSMIP_ACCEL_RE = re.compile(r"^\s*\d+\s+points of accel\w* data equally spaced", re.IGNORECASE)
_NPTS_RE = re.compile(r"\bNPTS\s*[=:]", re.IGNORECASE)
_DT_RE = re.compile(r"\bDT\s*[=:]", re.IGNORECASE)
_OLD_PEER_RE = re.compile(r"^\s*\S+\s+\S+\s+NPTS\s*,\s*DT\b", re.IGNORECASE)
_SPLIT_RE = re.compile(r"[\s,;]+")
_LINE_BREAK_RE = re.compile(r"\r\n|\r|\n")


def detect_format(data: bytes) -> str | None:
    """Registry name of the format ``data`` looks like, or ``None``.

    Parameters
    ----------
    data
        The file's bytes (only the first :data:`SNIFF_BYTES` are looked at).
    """
    text, _ = decode(data[:SNIFF_BYTES], ("utf-8", "shift_jis", "latin-1"))
    lines = _LINE_BREAK_RE.split(text)
    if len(data) > SNIFF_BYTES and len(lines) > 1:
        lines.pop()  # maybe cut in the middle
    first = lines[0] if lines else ""
    if _COSMOS_RE.search(first):
        return "cosmos-v2"
    if first.lstrip().lower().startswith("corrected accelerogram") and any(
            _CSMIP_ACCEL_RE.match(t) for t in lines[:80]):
        return "csmip-v2"
    if first.startswith("Origin Time") and any(t.startswith("Scale Factor")
                                               for t in lines[:17]):
        return "knet"
    if first.lstrip().upper().startswith("SITE CODE="):
        return "jma-csv"
    for line in lines[:10]:
        if _OLD_PEER_RE.match(line) or (_NPTS_RE.search(line) and _DT_RE.search(line)):
            return "peer-at2"
    if _looks_numeric(lines):
        return "text"
    return None


def _looks_numeric(lines: list[str]) -> bool:
    counts = set()
    numeric = 0
    header = 0
    for raw in lines[:200]:
        text = raw.strip()
        if not text or text.startswith(("#", "%", "//", "!")):
            continue
        tokens = [t for t in _SPLIT_RE.split(text) if t]
        if all(NUMBER_RE.fullmatch(t) for t in tokens):
            counts.add(len(tokens))
            numeric += 1
        elif numeric == 0 and header < 5:
            header += 1
        else:
            return False
    return numeric >= 2 and len(counts) == 1 and 1 <= counts.pop() <= 20
