"""The broker's wire record: one CAN frame per fixed-size record on a stream socket.

Layout (little-endian, :data:`RECORD_SIZE` = 80 bytes)::

    f8  timestamp     time.time() when the frame ended on the bus (set by the broker) [s]
    u4  arbitration_id
    u1  flags         FLAG_* bits
    u1  dlc           data length [bytes] (0-8, CAN FD up to 64)
    u2  reserved
    64s data

A packet whose ``arbitration_id`` is :data:`HELLO_ID` is a control record: the first
packet a client sends (``flags``: :data:`HELLO_RECEIVE_OWN`) and the broker's answer
(``data[0:8]``: its bitrate as u8, 0 = unpaced).  Nothing here allocates per frame
beyond what ``struct`` returns.
"""

from __future__ import annotations

import struct

RECORD = struct.Struct("<dIBBH64s")
RECORD_SIZE = RECORD.size
#: header only (timestamp, id, flags, dlc); the data follow at HEADER_SIZE
HEADER = struct.Struct("<dIBBH")
HEADER_SIZE = HEADER.size

FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
FLAG_FD = 0x08
FLAG_BRS = 0x10
FLAG_ESI = 0x20

HELLO_ID = 0xFFFF_FFFF
HELLO_RECEIVE_OWN = 0x01

assert RECORD_SIZE == 80


def frame_bits(dlc: int, extended: bool, stuffed: bool = True) -> int:
    """Bits a classic CAN data frame occupies on the bus, interframe space included.

    Parameters
    ----------
    dlc
        Data bytes n (0-8).
    extended
        29-bit identifier.
    stuffed
        Include the worst-case stuff bits.

    Returns
    -------
    int
        Nominal 47 + 8 n bits (11-bit id) or 67 + 8 n (29-bit), plus at most
        floor((34 + 8 n - 1) / 4) (11-bit) or floor((54 + 8 n - 1) / 4) (29-bit)
        stuff bits: the frame from SOF to the CRC is stuffed (reference: Bosch CAN
        specification 2.0, part A/B section 3.1; worst-case formula of Tindell, Burns
        and Wellings, "Calculating CAN message response times", 1995).
    """
    n = min(int(dlc), 8)
    base = (67 if extended else 47) + 8 * n
    if not stuffed:
        return base
    stuffable = (54 if extended else 34) + 8 * n
    return base + (stuffable - 1) // 4
