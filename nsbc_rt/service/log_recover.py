"""Recovery of an MCAP part cut short: disk full, a killed logger, a power cut.

A part whose writer did not finish it has no summary, no footer, and often a last chunk
cut in the middle; the standard ``mcap`` readers then find no index and read nothing.
:func:`recover_part` walks the part's records by their length fields
(:func:`~nsbc_rt.service.mcap_read.scan_records`) and writes a new MCAP file with the
``mcap`` library's :class:`~mcap.writer.Writer`, which adds the summary, the indexes and
the CRCs:

- every complete chunk whose CRC holds, message by message, with its sequence numbers
  and times; a chunk whose CRC or decompression fails is left out and counted;
- the complete messages at the start of the chunk that the end of the file cuts
  (salvaged: the compressed prefix is decompressed as far as it goes). They carry no
  CRC, so a sample block is kept only if it decodes to whole rows and a JSON message only
  if it parses;
- the metadata and the attachments (an attachment whose CRC fails is left out);
- the metadata ``nsbc_recovery``: the source, what was kept and left out.

The output is read back with ``mcap.reader.make_reader(..., validate_crcs=True)`` before
:func:`recover_part` returns. Records are parsed with the ``mcap`` library's public reader
(:mod:`nsbc_rt.service.mcap_records`); only the framing of a cut chunk's prefix is read
here, from the MCAP specification. ``nsbc-rt log recover`` (:mod:`nsbc_rt.commands.log`) is
the command line. Not real-time.
"""

from __future__ import annotations

import io
import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from nsbc_rt.errors import NsbcError
from nsbc_rt.rt.ring import F_SAMPLE
from nsbc_rt.service.mcap_read import SAMPLES_TOPIC, LogReadError, decode_block
from nsbc_rt.service.mcap_records import (
    OP_ATTACHMENT,
    OP_CHANNEL,
    OP_CHUNK,
    OP_HEADER,
    OP_MESSAGE,
    OP_METADATA,
    OP_SCHEMA,
    attachment_crc_ok,
    frame,
    parse_records,
    scan_records,
)

RECOVERED_SUFFIX = ".recovered.mcap"
#: a record that ends early or holds nonsense, while parsing a salvaged chunk
_PARSE_ERRORS = (McapError, struct.error, UnicodeDecodeError, ValueError)


class RecoverError(NsbcError, ValueError):
    """A part cannot be recovered: not an MCAP file, nothing complete in it, or a bad
    output path."""

    exit_code = 2


class RecoverIOError(NsbcError, OSError):
    """A part cannot be read, or its recovered file cannot be written."""

    exit_code = 2


@dataclass
class Recovery:
    """What :func:`recover_part` found in a part and wrote.

    Attributes
    ----------
    source, out
        The part read and the file written.
    source_bytes, end
        The part's size and the offset just past its last complete record [bytes].
    complete
        The part had its footer (its writer finished it).
    chunks, bad_chunks
        Complete chunks copied; complete chunks left out (CRC or decompression failed).
    cut_chunk, salvaged
        Whether the end of the file cuts a chunk; the messages taken from it.
    rejected
        Messages left out: salvaged ones that do not decode, or on an unknown channel.
    messages
        Messages written, per topic.
    samples, first_sample, last_sample
        Rows of ``/nsbc/samples`` written and their first and last sample numbers.
    metadata, attachments, bad_attachments
        Metadata and attachments copied; attachments left out (CRC failed).
    bad_records
        Other complete records left out because they do not parse.
    """

    source: Path
    out: Path
    source_bytes: int = 0
    end: int = 0
    complete: bool = False
    chunks: int = 0
    bad_chunks: int = 0
    cut_chunk: bool = False
    salvaged: int = 0
    rejected: int = 0
    messages: dict[str, int] = field(default_factory=dict)
    samples: int = 0
    first_sample: int | None = None
    last_sample: int | None = None
    metadata: int = 0
    attachments: int = 0
    bad_attachments: int = 0
    bad_records: int = 0

    @property
    def message_count(self) -> int:
        """Messages written, all topics [-]."""
        return sum(self.messages.values())

    def line(self) -> str:
        """The outcome in one line."""
        how = ("complete file" if self.complete else
               f"no footer, complete records up to byte {self.end} of {self.source_bytes}")
        kept = [f"{self.chunks} chunks"]
        if self.cut_chunk:
            kept.append(f"{self.salvaged} messages salvaged from the cut chunk")
        if self.bad_chunks:
            kept.append(f"{self.bad_chunks} damaged chunks left out")
        if self.rejected:
            kept.append(f"{self.rejected} messages left out (undecodable or of an unknown "
                        "channel)")
        if self.bad_attachments:
            kept.append(f"{self.bad_attachments} damaged attachments left out")
        if self.bad_records:
            kept.append(f"{self.bad_records} damaged records left out")
        if self.samples:
            what = f"{self.samples} samples ({self.first_sample}-{self.last_sample}), "
        else:
            what = ""
        return (f"{self.source}: {how}; {what}{self.message_count} messages, "
                f"{self.attachments} attachments, {self.metadata} metadata "
                f"({', '.join(kept)}) -> {self.out}")

    def summary(self) -> dict[str, str]:
        """The ``nsbc_recovery`` metadata record."""
        return {"source": str(self.source), "source_bytes": str(self.source_bytes),
                "complete_records_end": str(self.end),
                "had_footer": str(self.complete).lower(), "chunks": str(self.chunks),
                "bad_chunks": str(self.bad_chunks),
                "cut_chunk": str(self.cut_chunk).lower(),
                "salvaged_messages": str(self.salvaged),
                "rejected_messages": str(self.rejected),
                "bad_attachments": str(self.bad_attachments),
                "bad_records": str(self.bad_records)}


def default_out(source: str | Path, out: str | Path | None = None) -> Path:
    """Where :func:`recover_part` writes: ``out`` if it is a file name, else
    ``<out or the source's folder>/<source stem>.recovered.mcap``."""
    source = Path(source)
    name = source.stem + RECOVERED_SUFFIX
    if out is None:
        return source.with_name(name)
    if str(out).endswith(os.sep) or Path(out).is_dir():
        return Path(out) / name
    return Path(out)


class _Copier:
    """Writes the records of a part into a new MCAP file, in the part's order."""

    def __init__(self, stream: io.BufferedWriter, header: Header | None, rec: Recovery):
        self.rec = rec
        self.writer = Writer(stream, compression=CompressionType.ZSTD, enable_data_crcs=True)
        library = header.library if header is not None else "unknown writer"
        self.writer.start(profile=header.profile if header is not None else "",
                          library=f"{library}; recovered by nsbc-rt log recover")
        self.schemas: dict[int, int] = {}
        self.channels: dict[int, tuple[int, Channel]] = {}

    def schema(self, s: Schema) -> None:
        if s.id not in self.schemas:
            self.schemas[s.id] = self.writer.register_schema(s.name, s.encoding, s.data)

    def channel(self, c: Channel) -> None:
        if c.id not in self.channels:
            sid = self.schemas.get(c.schema_id, 0)
            new = self.writer.register_channel(c.topic, c.message_encoding, sid,
                                               dict(c.metadata))
            self.channels[c.id] = (new, c)

    def message(self, m: Message, *, salvaged: bool = False) -> None:
        rec = self.rec
        known = self.channels.get(m.channel_id)
        if known is None:
            rec.rejected += 1
            return
        new, channel = known
        rows = None
        try:
            if channel.topic == SAMPLES_TOPIC:
                rows = decode_block(m.data)
            elif salvaged and channel.message_encoding == "json":
                json.loads(m.data)
        except (LogReadError, ValueError):
            if salvaged:
                rec.rejected += 1
                return
        self.writer.add_message(new, m.log_time, m.data, m.publish_time, m.sequence)
        rec.salvaged += salvaged
        rec.messages[channel.topic] = rec.messages.get(channel.topic, 0) + 1
        if rows is not None and rows.shape[0]:
            rec.samples += rows.shape[0]
            if rec.first_sample is None:
                rec.first_sample = int(rows[0, F_SAMPLE])
            rec.last_sample = int(rows[-1, F_SAMPLE])

    def records(self, records: list, *, salvaged: bool = False) -> None:
        """The records of a chunk (schemas, channels, messages)."""
        for r in records:
            if isinstance(r, Schema):
                self.schema(r)
            elif isinstance(r, Channel):
                self.channel(r)
            elif isinstance(r, Message):
                self.message(r, salvaged=salvaged)

    def metadata(self, md: Metadata) -> None:
        self.writer.add_metadata(md.name, dict(md.metadata))
        self.rec.metadata += 1

    def attachment(self, body: bytes) -> None:
        if not attachment_crc_ok(body):
            self.rec.bad_attachments += 1
            return
        att = _one(OP_ATTACHMENT, body, Attachment)
        self.writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type,
                                   att.data)
        self.rec.attachments += 1


def _one(opcode: int, body: bytes, kind: type):
    """The record ``kind`` of ``opcode`` with ``body``, parsed by the ``mcap`` library.

    Raises
    ------
    McapError
        It does not parse as one such record.
    """
    records = parse_records(frame(opcode, body), validate_crcs=False)
    if len(records) != 1 or not isinstance(records[0], kind):
        raise McapError(f"not a {kind.__name__} record")
    return records[0]


def _decompress_prefix(compression: str, data: bytes) -> bytes:
    """As much of the start of a cut chunk's records as its compressed prefix gives."""
    if compression == "":
        return data
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    if compression == "lz4":
        return lz4.frame.LZ4FrameDecompressor().decompress(data)
    return b""


def _cut_chunk_records(body: bytes) -> list:
    """The complete records at the start of a chunk whose end is missing."""
    # the chunk's fields (MCAP specification): message start and end times, uncompressed
    # size, uncompressed CRC (unusable for a part of the records), compression, records
    head = struct.Struct("<QQQII")
    try:
        *_, name_length = head.unpack_from(body, 0)
        pos = head.size
        compression = body[pos:pos + name_length].decode()
        pos += name_length
        (length,) = struct.unpack_from("<Q", body, pos)
    except (struct.error, UnicodeDecodeError):
        return []
    data = body[pos + 8:pos + 8 + length]
    try:
        raw = _decompress_prefix(compression, data)
    except (zstandard.ZstdError, RuntimeError):
        return []
    records, pos = [], 0
    kinds = {OP_MESSAGE: Message, OP_SCHEMA: Schema, OP_CHANNEL: Channel}
    while pos + 9 <= len(raw):
        opcode, n = struct.unpack_from("<BQ", raw, pos)
        if pos + 9 + n > len(raw) or opcode not in kinds:
            break  # cut, or not what a chunk holds: the rest is not to be trusted
        try:
            records.append(_one(opcode, raw[pos + 9:pos + 9 + n], kinds[opcode]))
        except _PARSE_ERRORS:
            break
        pos += 9 + n
    return records


def _copy_record(f: io.BufferedReader, copier: _Copier, opcode: int, offset: int,
                 length: int) -> None:
    """Copy one complete top-level record (indexes, statistics, summary offsets, data end
    and footer are left: the Writer makes new ones)."""
    f.seek(offset)
    body = f.read(length)
    if opcode == OP_SCHEMA:
        copier.schema(_one(opcode, body, Schema))
    elif opcode == OP_CHANNEL:
        copier.channel(_one(opcode, body, Channel))
    elif opcode == OP_MESSAGE:
        copier.message(_one(opcode, body, Message))
    elif opcode == OP_METADATA:
        copier.metadata(_one(opcode, body, Metadata))
    elif opcode == OP_ATTACHMENT:
        copier.attachment(body)
    elif opcode == OP_CHUNK:
        records = parse_records(frame(opcode, body), validate_crcs=True)
        copier.rec.chunks += 1
        copier.records(records)


def _copy(f: io.BufferedReader, copier: _Copier, index: list, rec: Recovery) -> None:
    for opcode, offset, length in index:
        try:
            _copy_record(f, copier, opcode, offset, length)
        except (*_PARSE_ERRORS, zstandard.ZstdError, RuntimeError):
            if opcode == OP_CHUNK:
                rec.bad_chunks += 1
            else:
                rec.bad_records += 1
    if rec.complete or rec.end + 9 > rec.source_bytes:
        return
    f.seek(rec.end)
    opcode = f.read(9)[0]
    if opcode == OP_CHUNK:
        rec.cut_chunk = True
        copier.records(_cut_chunk_records(f.read()), salvaged=True)


def _verify(out: Path, rec: Recovery) -> None:
    """Read ``out`` back with the mcap library, CRCs checked, and count its messages."""
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        if reader.get_summary() is None:
            raise RecoverError(f"{out}: the written file has no summary")
        count = sum(1 for _ in reader.iter_messages(log_time_order=False))
    if count != rec.message_count:
        raise RecoverError(f"{out}: {count} messages read back, {rec.message_count} written")


def recover_part(source: str | Path, out: str | Path | None = None) -> Recovery:
    """Write what a part holds into a new, finished MCAP file.

    Parameters
    ----------
    source
        The part (any MCAP file; a finished one is copied whole).
    out
        The output file, or a folder for ``<stem>.recovered.mcap``; default: next to
        ``source`` (see :func:`default_out`). An existing file is never overwritten.

    Returns
    -------
    Recovery
        What was kept and left out; ``line()`` says it in one line.

    Raises
    ------
    RecoverError
        ``source`` is not an MCAP file, holds no complete message, or ``out`` exists or is
        ``source``.
    RecoverIOError
        ``source`` cannot be read or ``out`` cannot be written (nothing is left at
        ``out``).
    """
    source = Path(source)
    out = default_out(source, out)
    rec = Recovery(source, out)
    try:
        f = open(source, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise RecoverIOError(f"{source}: cannot read: {exc.strerror or exc}") from exc
    with f:
        try:
            index, rec.end, rec.complete = scan_records(f)
        except LogReadError as exc:
            raise RecoverError(f"{source}: not an MCAP file (no MCAP magic)") from exc
        rec.source_bytes = os.fstat(f.fileno()).st_size
        header = None
        if index and index[0][0] == OP_HEADER:
            f.seek(index[0][1])
            try:
                header = _one(OP_HEADER, f.read(index[0][2]), Header)
            except _PARSE_ERRORS:
                header = None
        if out.exists() and out.resolve() == source.resolve():
            raise RecoverError(f"{source}: the output would overwrite the part")
        try:
            dst = open(out, "xb")  # noqa: SIM115 - closed below
        except FileExistsError:
            raise RecoverError(f"{out} exists: remove it or choose another --out") from None
        except OSError as exc:
            raise RecoverIOError(f"{out}: cannot write: {exc.strerror or exc}") from exc
        try:
            with dst:
                copier = _Copier(dst, header, rec)
                _copy(f, copier, index, rec)
                if rec.message_count == 0:
                    raise RecoverError(
                        f"{source}: nothing to recover: no complete message in its "
                        f"{rec.source_bytes} bytes ({rec.bad_chunks} damaged chunks)")
                copier.writer.add_metadata("nsbc_recovery", rec.summary())
                copier.writer.finish()
                dst.flush()
                os.fsync(dst.fileno())
            _verify(out, rec)
        except BaseException as exc:
            out.unlink(missing_ok=True)
            if isinstance(exc, OSError) and not isinstance(exc, NsbcError):
                raise RecoverIOError(f"{out}: cannot write: {exc.strerror or exc}") from exc
            raise
    return rec
