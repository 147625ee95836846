"""Top-level records of an MCAP file, found by their length fields and parsed with the
``mcap`` library's public reader.

The readers of the logs (:mod:`nsbc_rt.service.mcap_read`) and the recovery
(:mod:`nsbc_rt.service.log_recover`) must read files the ``mcap`` readers refuse: parts
without a footer, with a chunk cut short or a chunk whose CRC fails. :func:`scan_records`
walks the records by their opcode and length (the framing of the MCAP specification),
and :func:`parse_records` parses complete records with
:class:`mcap.stream_reader.StreamReader`, the library's documented sequential reader:
it decompresses chunks and checks their CRCs. No private module of ``mcap`` is used. Not
real-time.
"""

from __future__ import annotations

import io
import os
import struct
import zlib

from mcap.records import Footer, McapRecord
from mcap.stream_reader import StreamReader

from nsbc_rt.errors import NsbcError

#: the MCAP magic that starts and ends a file
MAGIC = b"\x89MCAP0\r\n"
#: record opcodes of the MCAP specification (https://mcap.dev/spec)
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_ATTACHMENT, OP_METADATA = 0x06, 0x09, 0x0C
_FRAME = struct.Struct("<BQ")  # opcode, record length
#: a footer (summary start, summary offset start, summary CRC: all 0) and the closing magic:
#: what ends the records given to StreamReader, so that it stops without reading past them
_END = _FRAME.pack(OP_FOOTER, 20) + bytes(20) + MAGIC


class LogReadError(NsbcError, ValueError):
    """A file is not an nsbc-rt MCAP log (not even an MCAP file), or log parts do not
    belong to one run."""

    exit_code = 2


def scan_records(f: io.BufferedReader) -> tuple[list[tuple[int, int, int]], int, bool]:
    """Walk the top-level records of an MCAP file by their length fields.

    Returns
    -------
    records
        ``[(opcode, body offset [bytes], body length [bytes])]`` of the complete records,
        in file order, up to the footer.
    end
        Offset just past the last complete record [bytes]; what follows it, up to the end
        of the file, is a record cut short (writer killed, disk full, file truncated).
    complete
        Whether the file ends with its footer and closing magic.

    Raises
    ------
    LogReadError
        If the file does not start with the MCAP magic.
    """
    size = os.fstat(f.fileno()).st_size
    f.seek(0)
    if f.read(8) != MAGIC:
        raise LogReadError(f"{f.name}: not an MCAP file")
    records, pos = [], 8
    while pos + 9 <= size:
        f.seek(pos)
        opcode, length = _FRAME.unpack(f.read(9))
        if pos + 9 + length > size:
            break
        records.append((opcode, pos + 9, length))
        pos += 9 + length
        if opcode == OP_FOOTER:
            f.seek(pos)
            return records, pos, f.read(8) == MAGIC
    return records, pos, False


def record_bytes(f: io.BufferedReader, offset: int, length: int) -> bytes:
    """The whole record (opcode, length, body) whose body :func:`scan_records` found at
    ``offset`` with ``length`` bytes."""
    f.seek(offset - 9)
    return f.read(9 + length)


def frame(opcode: int, body: bytes) -> bytes:
    """The record of ``opcode`` with ``body`` (the framing of the specification)."""
    return _FRAME.pack(opcode, len(body)) + body


def parse_records(raw: bytes, *, validate_crcs: bool = True) -> list[McapRecord]:
    """Parse ``raw``, one or more complete top-level records, with the ``mcap`` library.

    A chunk gives the records inside it (schemas, channels, messages), decompressed, its
    CRC checked when ``validate_crcs``. Index and summary records are parsed like any other.

    Raises
    ------
    Exception
        What the library raises on a record that does not parse: ``McapError`` (a record
        ending early), ``ValueError`` (a CRC that fails), ``struct.error``, a
        decompression error.
    """
    reader = StreamReader(io.BytesIO(raw + _END), skip_magic=True, validate_crcs=validate_crcs)
    records = list(reader.records)
    if not records or not isinstance(records[-1], Footer):  # a record read into _END
        raise LogReadError("a record runs past its length")
    return records[:-1]  # the footer of _END


def attachment_crc_ok(body: bytes) -> bool:
    """Whether the CRC at the end of an attachment record's ``body`` holds (0: no CRC)."""
    stored = int.from_bytes(body[-4:], "little")
    return stored == 0 or stored == zlib.crc32(body[:-4])
