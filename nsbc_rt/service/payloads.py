"""What a daemon command may carry, and the bounded reply it gets back.

Every command payload is checked here before the daemon acts on it (see
docs/COMMANDS.md):

* ``load`` carries an ``.npz`` archive of at most ``[daemon] max_load_bytes``
  (:func:`decode_load_payload`);
* ``arm``, ``disarm``, ``unload``, ``start``, ``clear`` and ``status`` carry
  nothing: any byte is a refusal (:func:`check_payload`);
* ``stop`` and ``abort`` are never refused for what they carry (a stop must
  always act): their payload is ignored, never read.

The archive is read with limits: the zip directory's declared sizes are
checked first, and the inflated bytes are capped again while reading (a
directory can lie).  The ``.npy`` headers are parsed here, so that no array
is allocated before its size has been checked against the data present;
nothing is ever unpickled.  Every refusal is a :class:`PayloadError` with one
line that names what was wrong and the limit, and never echoes the payload.
Replies are encoded by :func:`encode_reply`, at most :data:`MAX_REPLY_BYTES`.
Not real-time.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nsbc_rt.config.constants import MAX_SCALE
from nsbc_rt.errors import NsbcError

__all__ = [
    "ALWAYS_ACT", "MAX_REPLY_BYTES", "METADATA_KEYS", "NO_PAYLOAD", "LoadLimits",
    "PayloadError", "check_payload", "decode_load_payload", "encode_reply", "one_line",
]

#: the largest reply the daemon sends [bytes]
MAX_REPLY_BYTES = 4096
#: the longest ``error`` or ``message`` text in a reply [characters]
MAX_MESSAGE_CHARS = 1024
#: commands that carry no payload: a non-empty one is refused
NO_PAYLOAD = ("arm", "disarm", "unload", "start", "clear", "status")
#: commands that always act: their payload is ignored, never a reason to refuse
ALWAYS_ACT = ("stop", "abort")
#: the members of a load archive (``numpy.savez`` names), exactly these
ARRAY_MEMBERS = ("reference_accel", "reference_vel", "reference_disp")
ARCHIVE_MEMBERS = (*ARRAY_MEMBERS, "metadata")
#: the longest JSON text of the load metadata [characters]
METADATA_MAX_CHARS = 65_536
#: the deepest nesting of objects and arrays in the load metadata [-]
METADATA_MAX_DEPTH = 16
#: the longest controller or model name [characters]
NAME_MAX_CHARS = 64
#: bytes allowed for the header of each ``.npy`` member [bytes]
NPY_HEADER_MAX_BYTES = 4096
#: bytes a reference sample may take in the archive (float64) [bytes]
SAMPLE_BYTES = 8
#: bytes a metadata character takes in a numpy unicode array (UCS-4) [bytes]
CHAR_BYTES = 4
#: the largest zip central directory of a load archive [bytes]
MAX_DIRECTORY_BYTES = 65_536
#: how much a zip archive's end record may be followed by (its comment) [bytes]
_EOCD_SEARCH = 22 + 65_535
_EOCD = b"PK\x05\x06"
_READ_CHUNK = 1 << 20


class PayloadError(NsbcError, ValueError):
    """A command payload that cannot be accepted (the reply says why)."""

    exit_code = 2


@dataclass(frozen=True)
class LoadLimits:
    """What a ``load`` payload may be (from a config: :meth:`from_config`).

    Attributes
    ----------
    max_bytes
        Largest payload [bytes] (``[daemon] max_load_bytes``).
    max_samples
        Longest reference [samples]: ``[daemon] max_reference_s`` x fs.
    max_reference_s
        The same in seconds [s], for the messages.
    sample_rate_hz
        The loop rate fs the reference must be at [Hz].
    controllers, models
        The controller modes and the config's model names a load may name.
    """

    max_bytes: int
    max_samples: int
    max_reference_s: float
    sample_rate_hz: float
    controllers: tuple[str, ...]
    models: tuple[str, ...]

    @classmethod
    def from_config(cls, config: Any) -> LoadLimits:
        """The limits of a loaded :class:`~nsbc_rt.config.Config`."""
        from nsbc_rt.control.design import DESIGN_MODES

        daemon = config.daemon
        fs = float(config.sample_rate_hz)
        return cls(max_bytes=int(daemon.max_load_bytes),
                   max_samples=int(math.floor(daemon.max_reference_s * fs)),
                   max_reference_s=float(daemon.max_reference_s), sample_rate_hz=fs,
                   controllers=tuple(DESIGN_MODES), models=tuple(config.models))

    def member_cap(self, name: str) -> int:
        """Largest inflated size of archive member ``name`` [bytes]."""
        if name == "metadata":
            return METADATA_MAX_CHARS * CHAR_BYTES + NPY_HEADER_MAX_BYTES
        return self.max_samples * SAMPLE_BYTES + NPY_HEADER_MAX_BYTES


# --------------------------------------------------------------------------- messages
def one_line(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``text`` on one line (line breaks become spaces), cut to ``limit`` characters."""
    flat = " ".join(str(text).split())
    if len(flat) <= limit:
        return flat
    tail = f"... ({len(flat) - limit} characters cut)"
    return flat[:max(0, limit - len(tail))] + tail


def _short(value: Any, limit: int = 40) -> str:
    """A short ``repr`` of a value taken from a payload (never the whole of it)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _kind(value: Any) -> str:
    """The JSON name of a decoded value's type, for the messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    return "an object"


def encode_reply(reply: Mapping[str, Any]) -> bytes:
    """A reply as JSON of at most :data:`MAX_REPLY_BYTES` bytes.

    ``error`` and ``message`` are put on one line and cut (shorter and shorter
    until the reply fits); if the other fields still do not fit, only ``ok``,
    ``error``, ``message`` and ``state`` are kept, with ``"truncated": true``.
    """
    fields = dict(reply)
    limit = MAX_MESSAGE_CHARS
    while True:
        for key in ("error", "message"):
            if isinstance(reply.get(key), str):
                fields[key] = one_line(reply[key], limit)
        data = json.dumps(fields, default=str).encode()
        if len(data) <= MAX_REPLY_BYTES:
            return data
        if limit <= 64:
            break
        limit //= 2
    kept = {key: fields[key] for key in ("ok", "error", "message", "state") if key in fields}
    kept["truncated"] = True
    data = json.dumps(kept, default=str).encode()
    if len(data) <= MAX_REPLY_BYTES:
        return data
    return json.dumps({"ok": bool(reply.get("ok")), "error": "the reply was too long",
                       "truncated": True}).encode()


# --------------------------------------------------------------------------- every command
def check_payload(name: str, payload: bytes, max_load_bytes: int) -> None:
    """Refuse a payload that command ``name`` cannot carry (not ``stop``/``abort``).

    Raises
    ------
    PayloadError
        If ``name`` takes no payload and ``payload`` is not empty, or a ``load``
        payload is empty or longer than ``max_load_bytes`` [bytes].
    """
    if name in NO_PAYLOAD and payload:
        raise PayloadError(f"{name} takes no payload, but {len(payload)} bytes came with it")
    if name == "load":
        if not payload:
            raise PayloadError("load needs a payload: the reference .npz")
        if len(payload) > max_load_bytes:
            raise PayloadError(f"the load payload is {len(payload)} bytes, more than "
                               f"[daemon] max_load_bytes = {max_load_bytes}")


# --------------------------------------------------------------------------- the load archive
def decode_load_payload(payload: bytes, limits: LoadLimits) -> tuple[dict, dict]:
    """Validate a ``load`` payload: an ``.npz`` with the prepared reference.

    Members ``reference_accel`` [m/s^2], ``reference_vel`` [m/s] and
    ``reference_disp`` [m]: real floating-point, 1-D, of one length (2 to
    ``limits.max_samples`` samples), finite; ``metadata``: a JSON object (a
    numpy unicode scalar) with ``controller``, ``model``, ``scale`` and
    ``sample_rate_hz`` and optionally ``record``, ``preparation`` and
    ``benchmark`` (:data:`METADATA_KEYS`).  Nothing else.

    Returns
    -------
    arrays, metadata
        The three arrays as float64 by name, and the metadata.

    Raises
    ------
    PayloadError
        One line naming the first problem found and its limit.
    """
    if len(payload) > limits.max_bytes:
        raise PayloadError(f"the load payload is {len(payload)} bytes, more than "
                           f"[daemon] max_load_bytes = {limits.max_bytes}")
    members = _read_archive(payload, limits)
    arrays = {name: _reference_array(name, members[name], limits) for name in ARRAY_MEMBERS}
    lengths = {array.size for array in arrays.values()}
    if len(lengths) != 1:
        sizes = ", ".join(f"{name} {array.size}" for name, array in arrays.items())
        raise PayloadError(f"the reference arrays must have one length, not {sizes} samples")
    metadata = _metadata(members["metadata"], limits)
    return arrays, metadata


def _not_npz(reason: str) -> PayloadError:
    return PayloadError(f"the load payload is not a valid reference .npz: {reason}")


def _check_directory(payload: bytes) -> None:
    """Refuse an archive whose end record announces anything but the four members.

    Read as :mod:`zipfile` reads it (the end record at the very end, or the last
    one within a comment's reach), before :mod:`zipfile` parses the directory.
    """
    if payload[-22:-18] == _EOCD and payload[-2:] == b"\x00\x00":
        end = payload[-22:]
    else:
        tail = payload[-_EOCD_SEARCH:]
        at = tail.rfind(_EOCD)
        if at < 0 or len(tail) - at < 22:
            raise _not_npz("not a zip archive")
        end = tail[at:at + 22]
    entries = int.from_bytes(end[10:12], "little")
    directory = int.from_bytes(end[12:16], "little")
    if entries != len(ARCHIVE_MEMBERS):
        raise _not_npz(f"the archive holds {entries} members, not the "
                       f"{len(ARCHIVE_MEMBERS)} of a reference ({', '.join(ARCHIVE_MEMBERS)})")
    if directory > MAX_DIRECTORY_BYTES:
        raise _not_npz(f"its directory is {directory} bytes, more than {MAX_DIRECTORY_BYTES}")


def _read_archive(payload: bytes, limits: LoadLimits) -> dict[str, bytes]:
    """The four members' inflated bytes, each capped by :meth:`LoadLimits.member_cap`."""
    _check_directory(payload)
    try:
        archive = zipfile.ZipFile(io.BytesIO(payload))
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError,
            NotImplementedError, RuntimeError) as exc:
        raise _not_npz(f"the zip directory is corrupt ({type(exc).__name__})") from exc
    with archive:
        infos = archive.infolist()
        names = [info.filename for info in infos]
        expected = sorted(f"{name}.npy" for name in ARCHIVE_MEMBERS)
        if sorted(names) != expected:
            extra = sorted(set(names) - set(expected))
            missing = sorted(set(expected) - set(names))
            what = (f"an unknown member {_short(extra[0])}" if extra
                    else f"no member {missing[0]}" if missing else "a member twice")
            raise _not_npz(f"it has {what} (a reference holds exactly "
                           f"{', '.join(expected)})")
        members = {}
        for info in infos:
            name = info.filename[:-len(".npy")]
            members[name] = _inflate(archive, info, limits.member_cap(name), limits)
    return members


def _inflate(archive: zipfile.ZipFile, info: zipfile.ZipInfo, cap: int,
             limits: LoadLimits) -> bytes:
    """Member ``info``'s bytes: declared size checked, inflated size capped while read."""
    name = info.filename
    why = (f"[daemon] max_reference_s = {limits.max_reference_s:g} s at "
           f"{limits.sample_rate_hz:g} Hz" if name != "metadata.npy"
           else f"{METADATA_MAX_CHARS} characters of metadata")
    if info.flag_bits & 0x1:
        raise _not_npz(f"{name} is encrypted")
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise _not_npz(f"{name} uses zip compression method {info.compress_type} (only "
                       "stored and deflated are read)")
    if info.file_size > cap:
        raise PayloadError(f"load archive member {name} inflates to {info.file_size} bytes, "
                           f"more than the {cap} bytes that {why} allows")
    chunks, total = [], 0
    try:
        with archive.open(info) as member:
            while True:
                chunk = member.read(min(_READ_CHUNK, cap + 1 - total))
                if not chunk:
                    break
                total += len(chunk)
                if total > cap:  # the directory lied about the size
                    raise PayloadError(f"load archive member {name} inflates to more than "
                                       f"the {cap} bytes that {why} allows")
                chunks.append(chunk)
    except PayloadError:
        raise
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, RuntimeError,
            NotImplementedError) as exc:
        raise _not_npz(f"{name} is corrupt ({type(exc).__name__})") from exc
    return b"".join(chunks)


def _npy(name: str, data: bytes) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """Parse an ``.npy`` header: ``(shape, fortran_order, dtype, data offset)``."""
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            header = np.lib.format.read_array_header_1_0(
                stream, max_header_size=NPY_HEADER_MAX_BYTES)
        elif version == (2, 0):
            header = np.lib.format.read_array_header_2_0(
                stream, max_header_size=NPY_HEADER_MAX_BYTES)
        else:
            raise ValueError(f"version {version}")
    except (ValueError, SyntaxError, TypeError, OverflowError, EOFError, MemoryError,
            RecursionError, KeyError, IndexError, AttributeError) as exc:  # hostile headers
        raise _not_npz(f"{name}.npy has no valid .npy header") from exc
    shape, fortran_order, dtype = header
    return tuple(shape), bool(fortran_order), np.dtype(dtype), stream.tell()


def _reference_array(name: str, data: bytes, limits: LoadLimits) -> np.ndarray:
    """One reference array: real floating, 1-D, 2..max_samples samples, finite."""
    shape, fortran_order, dtype, offset = _npy(name, data)
    if dtype.hasobject or dtype.kind != "f" or dtype.fields is not None:
        kind = {"c": "complex", "i": "integer", "u": "integer", "b": "boolean",
                "O": "object", "U": "text", "S": "bytes", "V": "structured"}.get(
                    dtype.kind, dtype.kind)
        raise PayloadError(f"{name} must hold real floating-point samples, not {kind} "
                           f"({dtype.str})")
    if len(shape) != 1:
        raise PayloadError(f"{name} must be 1-D, not of shape {_short(shape)}")
    (n,) = shape
    if n < 2:
        raise PayloadError(f"{name} must hold at least 2 samples, not {n}")
    if n > limits.max_samples:
        raise PayloadError(f"{name} holds {n} samples, more than the {limits.max_samples} of "
                           f"[daemon] max_reference_s = {limits.max_reference_s:g} s at "
                           f"{limits.sample_rate_hz:g} Hz")
    present = len(data) - offset
    if present != n * dtype.itemsize:
        raise _not_npz(f"{name}.npy holds {present} bytes of samples, its header says "
                       f"{n * dtype.itemsize}")
    array = np.frombuffer(data, dtype=dtype, count=n, offset=offset)
    with np.errstate(over="ignore"):
        array = array.astype(np.float64)
    if not np.all(np.isfinite(array)):
        bad = int(np.argmax(~np.isfinite(array)))
        raise PayloadError(f"{name} must be finite; sample {bad} is {float(array[bad])!r}")
    return array


# --------------------------------------------------------------------------- metadata
def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _name_check(key: str) -> Callable[[Any, LoadLimits], None]:
    def check(value: Any, limits: LoadLimits) -> None:
        if not isinstance(value, str) or not 1 <= len(value) <= NAME_MAX_CHARS:
            length = f" of {len(value)} characters" if isinstance(value, str) else ""
            raise PayloadError(f"load metadata {key!r} must be a string of 1 to "
                               f"{NAME_MAX_CHARS} characters, not {_kind(value)}{length}")
        choices = limits.controllers if key == "controller" else limits.models
        if value not in choices:
            raise PayloadError(f"load metadata {key!r} is {_short(value)}, not one of "
                               f"{one_line(', '.join(choices), 200)}")
    return check


def _check_scale(value: Any, limits: LoadLimits) -> None:
    if not _is_number(value):
        raise PayloadError(f"load metadata 'scale' must be a number, not {_kind(value)}")
    if not 0.0 < value <= MAX_SCALE:  # compared as given: a huge integer never overflows
        raise PayloadError(f"load metadata 'scale' must lie in (0, {MAX_SCALE:g}], not "
                           f"{_short(value)}")


def _check_rate(value: Any, limits: LoadLimits) -> None:
    fs = limits.sample_rate_hz
    if not _is_number(value):
        raise PayloadError(f"load metadata 'sample_rate_hz' must be a number, not "
                           f"{_kind(value)}")
    if not fs * (1.0 - 1e-9) <= value <= fs * (1.0 + 1e-9):
        raise PayloadError(f"the reference is at {_short(value)} Hz but the loop runs at "
                           f"{fs:g} Hz")


def _typed(key: str, kind: type, what: str) -> Callable[[Any, LoadLimits], None]:
    def check(value: Any, limits: LoadLimits) -> None:
        if not isinstance(value, kind):
            raise PayloadError(f"load metadata {key!r} must be {what}, not {_kind(value)}")
    return check


#: the keys of the load metadata: name -> (required, check)
METADATA_KEYS: dict[str, tuple[bool, Callable[[Any, LoadLimits], None]]] = {
    "controller": (True, _name_check("controller")),
    "model": (True, _name_check("model")),
    "scale": (True, _check_scale),
    "sample_rate_hz": (True, _check_rate),
    "record": (False, _typed("record", dict, "an object")),
    "preparation": (False, _typed("preparation", list, "an array")),
    "benchmark": (False, _typed("benchmark", str, "a string")),
}


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise PayloadError(f"load metadata holds the number {_short(text)}, beyond the "
                           "range of a double")
    return value


def _no_constant(text: str) -> float:
    raise PayloadError(f"load metadata holds {text}, not a finite number")


def _depth(value: Any) -> int:
    """Nesting depth of decoded JSON (iterative: no recursion on hostile input)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            if depth > METADATA_MAX_DEPTH:
                return depth
            children: Sequence = list(item.values()) if isinstance(item, dict) else item
            stack.extend((child, depth + 1) for child in children)
    return deepest


def _metadata(data: bytes, limits: LoadLimits) -> dict:
    """The metadata member: a JSON object of known keys, each of its type."""
    shape, _, dtype, offset = _npy("metadata", data)
    if dtype.kind != "U" or shape != ():
        raise PayloadError(f"load metadata must be one JSON text (a numpy unicode scalar), "
                           f"not {dtype.str} of shape {_short(shape)}")
    if dtype.itemsize > METADATA_MAX_CHARS * CHAR_BYTES:
        raise PayloadError(f"load metadata is {dtype.itemsize // CHAR_BYTES} characters, "
                           f"more than {METADATA_MAX_CHARS}")
    if len(data) - offset != dtype.itemsize:
        raise _not_npz(f"metadata.npy holds {len(data) - offset} bytes of text, its header "
                       f"says {dtype.itemsize}")
    try:
        text = str(np.frombuffer(data, dtype=dtype, count=1, offset=offset)[0])
        metadata = json.loads(text, parse_float=_finite, parse_constant=_no_constant)
    except PayloadError:
        raise
    except (ValueError, UnicodeError, RecursionError, OverflowError) as exc:
        reason = "nested too deeply" if isinstance(exc, RecursionError) else "not valid JSON"
        raise PayloadError(f"load metadata is {reason}") from exc
    if not isinstance(metadata, dict):
        raise PayloadError(f"load metadata must be a JSON object, not {_kind(metadata)}")
    if _depth(metadata) > METADATA_MAX_DEPTH:
        raise PayloadError(f"load metadata is nested more than {METADATA_MAX_DEPTH} deep")
    unknown = sorted(set(metadata) - set(METADATA_KEYS))
    if unknown:
        raise PayloadError(f"load metadata has an unknown key {_short(unknown[0])} (known: "
                           f"{', '.join(METADATA_KEYS)})")
    for key, (required, check) in METADATA_KEYS.items():
        if key in metadata:
            check(metadata[key], limits)
        elif required:
            raise PayloadError(f"load metadata needs {key!r}")
    return metadata
