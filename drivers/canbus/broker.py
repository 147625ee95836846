"""The cross-process CAN bus: a broker on a ``SOCK_SEQPACKET`` Unix domain socket.

Every node (a :class:`drivers.canbus.bus.IpcBus`) connects to the broker's socket.
The broker gives the nodes CAN semantics:

- every frame a node sends is delivered to every *other* node (and to the sender
  too if it asked for its own messages), all nodes see the frames in the same order;
- each delivered frame carries the time it ended on the bus (``time.time()``);
- with a ``bitrate`` the bus is paced: a frame occupies the wire for its worst-case
  stuffed length (:func:`drivers.canbus.wire.frame_bits`) at that bit rate, and when
  several nodes have frames pending the lowest identifier wins arbitration (each
  node's own frames stay in FIFO order, as in one transmit queue);
- a node that does not read fast enough loses frames (an RX overflow, counted), it
  never stalls the bus.

Run it as ``nsbc-rt canbus --channel PATH [--bitrate 1000000]`` or
``python -m drivers.canbus.broker``.  Not real-time: one process, one thread; the
only sleeps are the selector timeouts and spins of at most :data:`SPIN_NS`.
"""

from __future__ import annotations

import argparse
import collections
import errno
import os
import selectors
import signal
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from drivers.canbus.wire import (
    FLAG_EXTENDED,
    HEADER,
    HELLO_ID,
    HELLO_RECEIVE_OWN,
    RECORD,
    RECORD_SIZE,
    frame_bits,
)
from nsbc_rt.errors import NsbcError

#: remaining waits shorter than this are spun, not slept [ns]
SPIN_NS = 200_000
_SNDBUF = 1 << 20


class BrokerError(NsbcError, OSError):
    """The broker cannot listen on its socket."""

    exit_code = 2


@dataclass
class _Node:
    sock: socket.socket
    receive_own: bool = False
    hello: bool = False
    queue: collections.deque = field(default_factory=collections.deque)
    overflows: int = 0
    received: int = 0


class Broker:
    """The bus: accepts nodes on ``channel`` and relays their frames.

    Parameters
    ----------
    channel
        Filesystem path of the Unix socket.  A stale socket file (no broker
        behind it) is replaced; a live one is an error.
    bitrate
        Nominal bit rate to pace the bus at [bit/s]; 0: unpaced (frames are
        relayed as soon as they arrive).

    Raises
    ------
    BrokerError
        If the socket cannot be created, or another broker already listens there.
    """

    def __init__(self, channel: str, bitrate: int = 0) -> None:
        if bitrate < 0:
            raise BrokerError(f"bitrate must be >= 0, not {bitrate}")
        self.channel = str(channel)
        self.bitrate = int(bitrate)
        self.frames = 0
        self.busy_ns = 0
        self._stop = False
        self._nodes: dict[int, _Node] = {}
        self._fifo: collections.deque = collections.deque()  # unpaced: (node, record)
        self._in_flight: tuple[_Node, bytearray, int] | None = None
        self._bus_free_ns = 0
        self._listener = self._listen()
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self.started_ns = time.monotonic_ns()

    def _listen(self) -> socket.socket:
        if os.path.exists(self.channel):
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                probe.connect(self.channel)
            except OSError:
                os.unlink(self.channel)  # stale: nobody listens behind it
            else:
                raise BrokerError(f"a CAN broker already listens on {self.channel}")
            finally:
                probe.close()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.bind(self.channel)
            sock.listen(32)
        except OSError as exc:
            sock.close()
            raise BrokerError(f"cannot listen on {self.channel}: {exc.strerror}") from exc
        sock.setblocking(False)
        return sock

    # ------------------------------------------------------------------ nodes
    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except BlockingIOError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SNDBUF)
        node = _Node(sock)
        self._nodes[sock.fileno()] = node
        self._selector.register(sock, selectors.EVENT_READ, node)

    def _drop(self, node: _Node) -> None:
        self._selector.unregister(node.sock)
        self._nodes.pop(node.sock.fileno(), None)
        node.sock.close()
        node.queue.clear()

    def _read(self, node: _Node) -> None:
        while True:
            record = bytearray(RECORD_SIZE)
            try:
                n = node.sock.recv_into(record)
            except BlockingIOError:
                return
            except OSError:
                self._drop(node)
                return
            if n == 0:
                self._drop(node)
                return
            if n != RECORD_SIZE:
                continue  # not a frame record: ignore it
            _, can_id, flags, _, _ = HEADER.unpack_from(record)
            if can_id == HELLO_ID:
                node.receive_own = bool(flags & HELLO_RECEIVE_OWN)
                node.hello = True
                answer = bytearray(RECORD_SIZE)
                RECORD.pack_into(answer, 0, time.time(), HELLO_ID, 0, 8, 0,
                                 self.bitrate.to_bytes(8, "little"))
                self._send(node, answer)
                continue
            node.received += 1
            if self.bitrate:
                node.queue.append(record)
            else:
                self._deliver(node, record)

    def _send(self, node: _Node, record: bytearray) -> None:
        try:
            node.sock.send(record)
        except BlockingIOError:
            node.overflows += 1
        except OSError as exc:
            if exc.errno not in (errno.EPIPE, errno.ECONNRESET):
                raise
            self._drop(node)

    def _deliver(self, sender: _Node, record: bytearray) -> None:
        """The frame ended on the bus now: stamp it and hand it to every listener."""
        HEADER.pack_into(record, 0, time.time(), *HEADER.unpack_from(record)[1:])
        self.frames += 1
        for node in list(self._nodes.values()):
            if node.hello and (node is not sender or node.receive_own):
                self._send(node, record)

    # ------------------------------------------------------------------ paced bus
    def _arbitrate(self, now_ns: int) -> None:
        """Put the winning pending frame on the wire (lowest id among the queue heads)."""
        best: _Node | None = None
        best_id = 0
        for node in self._nodes.values():
            if node.queue:
                can_id = HEADER.unpack_from(node.queue[0])[1]
                if best is None or can_id < best_id:
                    best, best_id = node, can_id
        if best is None:
            return
        record = best.queue.popleft()
        flags, dlc = record[12], record[13]
        bits = frame_bits(dlc, bool(flags & FLAG_EXTENDED))
        duration = bits * 1_000_000_000 // self.bitrate
        start = max(now_ns, self._bus_free_ns)
        self._in_flight = (best, record, start + duration)
        self.busy_ns += duration

    def _timeout(self) -> float | None:
        if self._in_flight is not None:
            return max(0.0, (self._in_flight[2] - time.monotonic_ns()) / 1e9)
        return 0.2  # wake up now and then to notice stop()

    def step(self) -> None:
        """One round: wait for sockets (or the wire), read, relay."""
        timeout = self._timeout()
        if timeout is not None and timeout * 1e9 < SPIN_NS:
            timeout = 0.0
        for key, _ in self._selector.select(timeout):
            if key.data is None:
                self._accept()
            else:
                self._read(key.data)
        if not self.bitrate:
            return
        while True:
            now = time.monotonic_ns()
            if self._in_flight is not None:
                node, record, end = self._in_flight
                if end - now > SPIN_NS:
                    return
                while time.monotonic_ns() < end:
                    pass
                self._in_flight = None
                self._bus_free_ns = end
                self._deliver(node, record)
                now = time.monotonic_ns()
            self._arbitrate(now)
            if self._in_flight is None:
                return

    def serve(self) -> None:
        """Relay frames until :meth:`stop` (or SIGTERM/SIGINT in :func:`main`)."""
        while not self._stop:
            self.step()

    def stop(self) -> None:
        """Ask :meth:`serve` to return (safe from a signal handler)."""
        self._stop = True

    def statistics(self) -> dict[str, float]:
        """Frames relayed, RX overflows, bus load [%] since the start."""
        elapsed = max(1, time.monotonic_ns() - self.started_ns)
        return {"frames": self.frames,
                "overflows": sum(n.overflows for n in self._nodes.values()),
                "nodes": len(self._nodes),
                "bus_load_percent": 100.0 * self.busy_ns / elapsed if self.bitrate else 0.0}

    def close(self) -> None:
        """Close every node and the listening socket; remove the socket file."""
        for node in list(self._nodes.values()):
            self._drop(node)
        self._selector.unregister(self._listener)
        self._listener.close()
        self._selector.close()
        try:
            os.unlink(self.channel)
        except FileNotFoundError:
            pass

    def __enter__(self) -> Broker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_broker(channel: str, bitrate: int = 0, quiet: bool = False) -> int:
    """Serve ``channel`` until SIGTERM or SIGINT; print one line when listening."""
    with Broker(channel, bitrate) as broker:
        def on_signal(signum, frame):
            broker.stop()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        if not quiet:
            paced = f"paced at {bitrate} bit/s" if bitrate else "unpaced"
            print(f"nsbc-rt canbus: listening on {channel} ({paced})", flush=True)
        broker.serve()
        if not quiet:
            print(f"nsbc-rt canbus: {broker.statistics()}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drivers.canbus.broker --channel PATH [--bitrate N]``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_broker(args.channel, args.bitrate, args.quiet)
    except NsbcError as exc:
        print(f"canbus: error: {exc}", file=sys.stderr)
        return exc.exit_code


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The broker's command-line options (shared with ``nsbc-rt canbus``)."""
    parser.add_argument("--channel", required=True, help="Unix socket path of the bus")
    parser.add_argument("--bitrate", type=int, default=0,
                        help="pace the bus at this bit rate [bit/s] (default 0: unpaced)")
    parser.add_argument("--quiet", action="store_true", help="print nothing")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
