"""``IpcBus``: the python-can interface of the cross-process bus (``interface="nsbc_ipc"``).

Registered through python-can's ``can.interface`` entry point, so any python-can
user opens it the usual way::

    bus = can.Bus(interface="nsbc_ipc", channel="/tmp/nsbc-can0", bitrate=1_000_000)

The channel is the Unix socket path of a running :mod:`nsbc_rt.drivers.canbus.broker`.
If ``bitrate`` is given and the broker is paced, the two must agree (a node at the
wrong bit rate cannot join a real bus either).
"""

from __future__ import annotations

import socket
from typing import Any

import can

from nsbc_rt.drivers.canbus.wire import (
    FLAG_BRS,
    FLAG_ERROR,
    FLAG_ESI,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    HEADER,
    HELLO_ID,
    HELLO_RECEIVE_OWN,
    RECORD,
    RECORD_SIZE,
)

_CONNECT_TIMEOUT_S = 5.0


class IpcBus(can.BusABC):
    """A node on the cross-process bus.

    Parameters
    ----------
    channel
        Unix socket path of the broker.
    receive_own_messages
        Also receive the frames this node sends (in bus order).
    bitrate
        Expected nominal bit rate [bit/s]; must match a paced broker's.
    fd
        Allow CAN FD frames (up to 64 data bytes) to be sent.
    kwargs
        Passed to :class:`can.BusABC` (``can_filters``...).

    Raises
    ------
    can.CanInitializationError
        If no broker answers on ``channel`` or the bit rates differ.
    """

    def __init__(self, channel: Any = None, receive_own_messages: bool = False,
                 bitrate: int | None = None, fd: bool = False, **kwargs: Any) -> None:
        if not channel:
            raise can.CanInitializationError("nsbc_ipc: a channel (the broker's socket path) "
                                             "is required")
        self.channel = str(channel)
        self.channel_info = f"nsbc_ipc broker at {channel}"
        self._fd = bool(fd)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self._tx = bytearray(RECORD_SIZE)
        self._rx = bytearray(RECORD_SIZE)
        self._rx_view = memoryview(self._rx)
        self._timeout: float | None = -1.0
        try:
            self._sock.settimeout(_CONNECT_TIMEOUT_S)
            self._sock.connect(str(channel))
            RECORD.pack_into(self._tx, 0, 0.0, HELLO_ID,
                             HELLO_RECEIVE_OWN if receive_own_messages else 0, 0, 0, b"")
            self._sock.sendall(self._tx)
            n = self._sock.recv_into(self._rx, RECORD_SIZE, socket.MSG_WAITALL)
        except OSError as exc:
            self._sock.close()
            raise can.CanInitializationError(
                f"nsbc_ipc: cannot connect to the CAN broker at {channel}: "
                f"{exc.strerror or exc}") from exc
        _, can_id, _, _, _ = HEADER.unpack_from(self._rx)
        if n != RECORD_SIZE or can_id != HELLO_ID:
            self._sock.close()
            raise can.CanInitializationError(f"nsbc_ipc: {channel} is not a CAN broker")
        self.broker_bitrate = int.from_bytes(self._rx[16:24], "little")
        if bitrate and self.broker_bitrate and int(bitrate) != self.broker_bitrate:
            self._sock.close()
            raise can.CanInitializationError(
                f"nsbc_ipc: bitrate {bitrate} does not match the bus at {channel} "
                f"({self.broker_bitrate} bit/s)")
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue ``msg`` on the bus.

        Real-time: packs into a preallocated record; one ``send`` system call.

        Raises
        ------
        can.CanOperationError
            If the broker is gone or the frame is too long for the bus.
        """
        dlc = msg.dlc
        if dlc > (64 if self._fd else 8):
            raise can.CanOperationError(f"nsbc_ipc: {dlc} data bytes do not fit a "
                                        f"{'FD' if self._fd else 'classic'} frame")
        flags = ((FLAG_EXTENDED if msg.is_extended_id else 0)
                 | (FLAG_REMOTE if msg.is_remote_frame else 0)
                 | (FLAG_ERROR if msg.is_error_frame else 0)
                 | (FLAG_FD if msg.is_fd else 0)
                 | (FLAG_BRS if msg.bitrate_switch else 0)
                 | (FLAG_ESI if msg.error_state_indicator else 0))
        RECORD.pack_into(self._tx, 0, 0.0, msg.arbitration_id, flags, dlc, 0, msg.data)
        try:
            self._sock.sendall(self._tx)
        except OSError as exc:
            raise can.CanOperationError(f"nsbc_ipc: send failed: {exc}") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """One frame, or (None, False) after ``timeout`` [s].

        Real-time apart from the :class:`can.Message` python-can requires (one
        object and its data per frame); the receive buffer is preallocated.
        """
        if timeout != self._timeout:
            self._sock.settimeout(timeout)
            self._timeout = timeout
        try:
            n = self._sock.recv_into(self._rx, RECORD_SIZE, socket.MSG_WAITALL)
            while 0 < n < RECORD_SIZE:  # the rest of a record is on its way: wait for it
                self._sock.settimeout(None)
                self._timeout = -1.0
                n += self._sock.recv_into(self._rx_view[n:], RECORD_SIZE - n,
                                          socket.MSG_WAITALL)
        except (TimeoutError, BlockingIOError):  # timeout 0 makes the socket non-blocking
            return None, False
        except OSError as exc:
            raise can.CanOperationError(f"nsbc_ipc: receive failed: {exc}") from exc
        if n == 0:
            raise can.CanOperationError(f"nsbc_ipc: the broker at {self.channel} closed")
        stamp, can_id, flags, dlc, _ = HEADER.unpack_from(self._rx)
        msg = can.Message(timestamp=stamp, arbitration_id=can_id,
                          is_extended_id=bool(flags & FLAG_EXTENDED),
                          is_remote_frame=bool(flags & FLAG_REMOTE),
                          is_error_frame=bool(flags & FLAG_ERROR),
                          is_fd=bool(flags & FLAG_FD), bitrate_switch=bool(flags & FLAG_BRS),
                          error_state_indicator=bool(flags & FLAG_ESI), dlc=dlc,
                          data=self._rx[HEADER.size:HEADER.size + dlc],
                          channel=self.channel, is_rx=True, check=False)
        return msg, False

    def fileno(self) -> int:
        """The socket's file descriptor (for ``can.Notifier`` and selectors)."""
        return self._sock.fileno()

    def shutdown(self) -> None:
        """Leave the bus; idempotent."""
        super().shutdown()
        self._sock.close()

    @staticmethod
    def _detect_available_configs() -> list:
        return []
