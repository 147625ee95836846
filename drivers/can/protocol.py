"""The table's CAN protocol: the DBC file, checked, and packers precomputed from it.

The frames and signals are defined only in ``nsbc_table.dbc`` (read with cantools;
``docs/CAN.md`` has the generated table).  :func:`load_protocol` refuses a DBC that
lacks an expected message or signal, naming every missing one, and builds one
:class:`FramePacker` per message: a :class:`struct.Struct` laid out from the DBC's
signal positions, with the DBC's scale, offset and raw range.  The per-sample code
packs and unpacks through these (cantools' own ``encode``/``decode`` cost 42-58 us
per sample against 13-15 us, see docs/BENCHMARKS.md (d)); the tests check that both give the
same bytes.

Every frame ends with a ``Crc`` byte: CRC-8/SAE-J1850 (polynomial 0x1D, initial
value 0xFF, final XOR 0xFF) over the 11-bit identifier (low byte, then high byte)
and the data bytes before it.  Covering the identifier catches a frame that arrives
under the wrong ID.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from nsbc_rt.errors import DriverError

#: the DBC shipped with the package
DEFAULT_DBC = Path(__file__).with_name("nsbc_table.dbc")

#: messages and signals the driver and the gateway use (every one must be in the DBC)
EXPECTED: dict[str, tuple[str, ...]] = {
    "SENSOR_ACCEL": ("Accel1", "Accel2", "SampleCounter", "Status", "Crc"),
    "SENSOR_DISP": ("Disp", "SampleCounter", "Crc"),
    "DRIVE_CMD": ("Drive", "SampleCounter", "Crc"),
    "HEARTBEAT_CONTROLLER": ("NodeState", "AliveCounter", "Crc"),
    "HEARTBEAT_GATEWAY": ("NodeState", "AliveCounter", "Crc"),
    "GATEWAY_FAULT": ("FaultCode", "Counter", "Crc"),
}

#: ``SENSOR_ACCEL.Status`` bits
GW_STATUS_STROKE_LIMIT = 0x01
GW_STATUS_WATCHDOG = 0x02
GW_STATUS_DRIVE_LATE = 0x04
#: the amplifier is disabled (the controller heartbeat says idle): output held at zero
GW_STATUS_DISABLED = 0x08
#: ``GATEWAY_FAULT.FaultCode`` bits
FAULT_WATCHDOG = 0x01
FAULT_STROKE_LIMIT = 0x02
FAULT_AMPLIFIER_OFF = 0x04
#: ``FaultCode`` bit names, lowest bit first (see :func:`describe_gateway_faults`)
FAULT_CODE_NAMES = ("drive watchdog expired", "stroke limit", "amplifier off")
#: ``HEARTBEAT_CONTROLLER.NodeState``: the controller's driver is not ACTIVE (disarmed);
#: the gateway holds its output at zero and ignores drive frames
NODE_IDLE = 0
#: ``HEARTBEAT_CONTROLLER.NodeState``: the controller's driver is ACTIVE (armed); the
#: gateway's amplifier is enabled and follows the drive frames
NODE_ENABLED = 1
#: ``HEARTBEAT_GATEWAY.NodeState``: all well
NODE_OK = 0
#: ``HEARTBEAT_GATEWAY.NodeState``: the drive watchdog is latched (output ramping to zero)
NODE_WATCHDOG = 1


def describe_gateway_faults(code: int) -> list[str]:
    """Names of the ``FaultCode`` bits set in ``code``, lowest first (unknown bits by number).

    Not real-time.
    """
    names = [name for bit, name in enumerate(FAULT_CODE_NAMES) if code >> bit & 1]
    names += [f"bit {bit}" for bit in range(len(FAULT_CODE_NAMES), 16) if code >> bit & 1]
    return names


class ProtocolError(DriverError, ValueError):
    """The DBC does not describe the protocol the driver speaks."""

    exit_code = 2


def _crc8_table() -> bytes:
    table = bytearray(256)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[byte] = crc
    return bytes(table)


_CRC_TABLE = _crc8_table()


def crc8_sae_j1850(data: bytes | bytearray | memoryview, n: int, can_id: int = -1) -> int:
    """CRC-8/SAE-J1850 of ``data[:n]``, preceded by the id's two bytes if ``can_id >= 0``.

    Real-time: a table lookup per byte, no allocation.  Check value (no id):
    ``b"123456789"`` -> 0x4B (CRC RevEng catalogue, CRC-8/SAE-J1850).
    """
    table = _CRC_TABLE
    crc = 0xFF
    if can_id >= 0:
        crc = table[crc ^ (can_id & 0xFF)]
        crc = table[crc ^ ((can_id >> 8) & 0xFF)]
    for i in range(n):
        crc = table[crc ^ data[i]]
    return crc ^ 0xFF


@dataclass(frozen=True)
class SignalLayout:
    """One signal as the packer sees it (from the DBC)."""

    name: str
    start_bit: int
    length: int
    signed: bool
    scale: float
    offset: float
    raw_min: int
    raw_max: int
    unit: str


class FramePacker:
    """Pack and unpack one message by a :class:`struct.Struct` laid out from the DBC.

    The signals (all but ``Crc``) are passed in the DBC's bit order.  Physical
    values are scaled, rounded and saturated to the signal's raw range; the
    ``Crc`` byte is computed.  Real-time: ``pack_into`` and ``unpack`` allocate
    only Python ints/floats and the returned tuple.
    """

    def __init__(self, name: str, frame_id: int, length: int,
                 signals: tuple[SignalLayout, ...]) -> None:
        self.name = name
        self.frame_id = frame_id
        self.length = length
        self.signals = signals
        self.names = tuple(s.name for s in signals if s.name != "Crc")
        fmt, cursor = "<", 0
        codes = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}
        for s in signals:
            fmt += "x" * ((s.start_bit - cursor) // 8) + codes[(s.length, s.signed)]
            cursor = s.start_bit + s.length
        fmt += "x" * ((8 * length - cursor) // 8)
        self.struct = struct.Struct(fmt)
        self._inv_scale = tuple(1.0 / s.scale for s in signals if s.name != "Crc")
        self._offset = tuple(s.offset for s in signals if s.name != "Crc")
        self.scale = tuple(s.scale for s in signals if s.name != "Crc")
        self._raw_min = tuple(s.raw_min for s in signals if s.name != "Crc")
        self._raw_max = tuple(s.raw_max for s in signals if s.name != "Crc")
        self._n = len(self.names)

    def raw(self, index: int, value: float) -> int:
        """Signal ``index``'s raw integer for physical ``value`` (rounded, saturated)."""
        raw = round((value - self._offset[index]) * self._inv_scale[index])
        low, high = self._raw_min[index], self._raw_max[index]
        return low if raw < low else high if raw > high else raw

    def pack_into(self, buf: bytearray, *values: float) -> None:
        """Write the frame's data (``length`` bytes) into ``buf``, CRC last.

        Real-time.  ``values`` are the physical values in :attr:`names` order.
        """
        raw = self.raw
        if self._n == 2:
            self.struct.pack_into(buf, 0, raw(0, values[0]), raw(1, values[1]), 0)
        elif self._n == 3:
            self.struct.pack_into(buf, 0, raw(0, values[0]), raw(1, values[1]),
                                  raw(2, values[2]), 0)
        else:
            self.struct.pack_into(buf, 0, *[raw(i, v) for i, v in enumerate(values)], 0)
        buf[self.length - 1] = crc8_sae_j1850(buf, self.length - 1, self.frame_id)

    def unpack(self, data: bytes | bytearray) -> tuple[int, ...]:
        """The raw integers of every signal, ``Crc`` last (apply :attr:`scale` yourself)."""
        return self.struct.unpack_from(data)

    def crc_ok(self, data: bytes | bytearray) -> bool:
        """True if the last byte is the CRC of the rest (and the id)."""
        return data[self.length - 1] == crc8_sae_j1850(data, self.length - 1, self.frame_id)


@dataclass(frozen=True)
class Protocol:
    """The packers of every expected message, by name, and the DBC they came from."""

    path: str
    packers: dict[str, FramePacker]

    def __getitem__(self, name: str) -> FramePacker:
        return self.packers[name]

    @property
    def frame_ids(self) -> dict[int, str]:
        """Message name by frame id."""
        return {p.frame_id: name for name, p in self.packers.items()}


def load_protocol(path: str | Path | None = None) -> Protocol:
    """Read a DBC and check it describes the expected frames.

    Not real-time.

    Raises
    ------
    ProtocolError
        If the file cannot be read, lacks a message or signal of :data:`EXPECTED`
        (all missing names are listed), or lays a signal out in a way the packers
        cannot (not little-endian, not byte-aligned 8/16/32-bit, ``Crc`` not the
        last byte, extended or multiplexed frames).
    """
    import cantools

    path = Path(path) if path else DEFAULT_DBC
    try:
        db = cantools.database.load_file(str(path), strict=True)
    except Exception as exc:  # OSError or cantools' parse errors
        raise ProtocolError(f"cannot read the DBC {path}: {exc}") from exc
    missing = []
    for name, signals in EXPECTED.items():
        try:
            message = db.get_message_by_name(name)
        except KeyError:
            missing.append(name)
            continue
        have = {s.name for s in message.signals}
        missing.extend(f"{name}.{s}" for s in signals if s not in have)
    if missing:
        raise ProtocolError(f"the DBC {path} does not match the protocol: missing "
                            f"{', '.join(missing)}")
    packers = {}
    for name, wanted in EXPECTED.items():
        message = db.get_message_by_name(name)
        layouts = []
        for signal in sorted((s for s in message.signals if s.name in wanted),
                             key=lambda s: s.start):
            aligned = signal.start % 8 == 0 and signal.length in (8, 16, 32)
            if (signal.byte_order != "little_endian" or not aligned
                    or signal.multiplexer_ids or message.is_extended_frame):
                raise ProtocolError(f"the DBC {path}: {name}.{signal.name} must be a "
                                    "little-endian, byte-aligned 8/16/32-bit signal of a "
                                    "standard, non-multiplexed frame")
            bits = signal.length
            raw_min, raw_max = ((-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signal.is_signed
                                else (0, (1 << bits) - 1))
            layouts.append(SignalLayout(signal.name, signal.start, bits, signal.is_signed,
                                        float(signal.scale), float(signal.offset), raw_min,
                                        raw_max, signal.unit or ""))
        if layouts[-1].name != "Crc" or layouts[-1].start_bit != 8 * (message.length - 1):
            raise ProtocolError(f"the DBC {path}: {name}.Crc must be the frame's last byte")
        packers[name] = FramePacker(name, message.frame_id, message.length, tuple(layouts))
    return Protocol(str(path), packers)


def frame_table(path: str | Path | None = None) -> str:
    """A Markdown table of every frame and signal of the DBC (for docs/CAN.md)."""
    import cantools

    db = cantools.database.load_file(str(path or DEFAULT_DBC))
    lines = ["| ID | frame | bytes | sender | signal | bits | type | scale | unit | meaning |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for message in sorted(db.messages, key=lambda m: m.frame_id):
        for i, signal in enumerate(sorted(message.signals, key=lambda s: s.start)):
            head = (f"0x{message.frame_id:03X} | {message.name} | {message.length} | "
                    f"{', '.join(message.senders)}" if i == 0 else " | | |")
            kind = "signed" if signal.is_signed else "unsigned"
            comment = (signal.comment or "").replace("|", "/")
            lines.append(f"| {head} | {signal.name} | {signal.start}-"
                         f"{signal.start + signal.length - 1} | {kind} {signal.length} | "
                         f"{signal.scale:g} | {signal.unit or ''} | {comment} |")
    return "\n".join(lines) + "\n"
