"""The cross-process CAN bus: a broker on a Unix domain stream socket.

Every node (a :class:`nsbc_rt.drivers.canbus.bus.IpcBus`) connects to the broker's socket.
The broker gives the nodes CAN semantics:

- every frame a node sends is delivered to every *other* node (and to the sender
  too if it asked for its own messages), all nodes see the frames in the same order;
- each delivered frame carries the time it ended on the bus (``time.time()``);
- with a ``bitrate`` the bus is paced: a frame occupies the wire for its worst-case
  stuffed length (:func:`nsbc_rt.drivers.canbus.wire.frame_bits`) at that bit rate, and when
  several nodes have frames pending the lowest identifier wins arbitration (each
  node's own frames stay in FIFO order, as in one transmit queue);
- a node that does not read fast enough has its frames queued (up to
  :data:`MAX_OUTBOX_RECORDS`), then loses them (an RX overflow, counted); it never
  stalls the bus.  (A stream socket, not ``SOCK_SEQPACKET``: Linux limits a
  seqpacket socket's queue to ``net.unix.max_dgram_qlen`` = 10 packets, i.e. a few
  milliseconds of traffic, and this VM stalls processes for longer.)

Run it as ``nsbc-rt canbus --channel PATH [--bitrate 1000000]`` or
``python -m nsbc_rt.drivers.canbus.broker``.  Not real-time: one process, one thread; the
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

from nsbc_rt.drivers.canbus.wire import (
    FLAG_EXTENDED,
    HEADER,
    HELLO_ID,
    HELLO_RECEIVE_OWN,
    RECORD,
    RECORD_SIZE,
    frame_bits,
)
from nsbc_rt.errors import NsbcError

#: the last part of a wait for the wire that is spun, not slept [ns]
SPIN_NS = 20_000
_SNDBUF = 1 << 20
#: records kept for a node whose socket is full before its frames are dropped
MAX_OUTBOX_RECORDS = 4096


class BrokerError(NsbcError, OSError):
    """The broker cannot listen on its socket."""

    exit_code = 2


@dataclass
class _Node:
    sock: socket.socket
    receive_own: bool = False
    hello: bool = False
    queue: collections.deque = field(default_factory=collections.deque)
    inbox: bytearray = field(default_factory=bytearray)   # bytes of a record not yet whole
    outbox: bytearray = field(default_factory=bytearray)  # records the socket did not take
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
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(self.channel)
            except OSError:
                os.unlink(self.channel)  # stale: nobody listens behind it
            else:
                raise BrokerError(f"a CAN broker already listens on {self.channel}")
            finally:
                probe.close()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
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
        try:
            chunk = node.sock.recv(64 * RECORD_SIZE)
        except BlockingIOError:
            return
        except OSError:
            self._drop(node)
            return
        if not chunk:
            self._drop(node)
            return
        inbox = node.inbox
        inbox += chunk
        whole = len(inbox) - len(inbox) % RECORD_SIZE
        for offset in range(0, whole, RECORD_SIZE):
            record = bytearray(inbox[offset:offset + RECORD_SIZE])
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
                node.queue.append((time.monotonic_ns(), record))
            else:
                self._deliver(node, record)
        del inbox[:whole]

    def _send(self, node: _Node, record: bytearray) -> None:
        """Hand ``record`` to ``node``; what its socket does not take waits in its outbox."""
        if node.outbox:
            if len(node.outbox) >= MAX_OUTBOX_RECORDS * RECORD_SIZE:
                node.overflows += 1  # the node does not read: an RX overflow
                return
            node.outbox += record
            self._flush(node)
            return
        try:
            sent = node.sock.send(record)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            if exc.errno not in (errno.EPIPE, errno.ECONNRESET):
                raise
            self._drop(node)
            return
        if sent < RECORD_SIZE:
            node.outbox += record[sent:]

    def _flush(self, node: _Node) -> None:
        try:
            sent = node.sock.send(node.outbox)
        except BlockingIOError:
            return
        except OSError:
            self._drop(node)
            return
        del node.outbox[:sent]

    def _deliver(self, sender: _Node, record: bytearray, end_ns: int | None = None) -> None:
        """The frame ended on the bus (now, or at ``end_ns``): stamp it, hand it to all."""
        stamp = time.time()
        if end_ns is not None:
            stamp += (end_ns - time.monotonic_ns()) * 1e-9
        HEADER.pack_into(record, 0, stamp, *HEADER.unpack_from(record)[1:])
        self.frames += 1
        for node in list(self._nodes.values()):
            if node.hello and (node is not sender or node.receive_own):
                self._send(node, record)

    # ------------------------------------------------------------------ paced bus
    def _arbitrate(self) -> None:
        """Put the winning pending frame on the wire (lowest id among the queue heads)."""
        best: _Node | None = None
        best_id = 0
        for node in self._nodes.values():
            if node.queue:
                can_id = HEADER.unpack_from(node.queue[0][1])[1]
                if best is None or can_id < best_id:
                    best, best_id = node, can_id
        if best is None:
            return
        arrived, record = best.queue.popleft()
        flags, dlc = record[12], record[13]
        bits = frame_bits(dlc, bool(flags & FLAG_EXTENDED))
        duration = bits * 1_000_000_000 // self.bitrate
        # on the wire from when it was queued or the bus went free, whichever is later:
        # the broker's own processing time does not stretch the bus
        start = max(arrived, self._bus_free_ns)
        self._in_flight = (best, record, start + duration)
        self.busy_ns += duration

    def step(self) -> None:
        """One round: wait for sockets (or for the frame on the wire to end), read, relay."""
        flight = self._in_flight
        if flight is None:
            # idle: wake up now and then to notice stop(), soon if an outbox waits
            timeout = 0.001 if any(n.outbox for n in self._nodes.values()) else 0.2
        else:
            remaining = flight[2] - time.monotonic_ns()
            if remaining > SPIN_NS:
                time.sleep((remaining - SPIN_NS) * 1e-9)  # nanosleep, not a ms-rounded poll
            while time.monotonic_ns() < flight[2]:
                pass
            timeout = 0.0
        for key, _ in self._selector.select(timeout):
            if key.data is None:
                self._accept()
            else:
                self._read(key.data)
        for node in list(self._nodes.values()):
            if node.outbox:
                self._flush(node)
        if not self.bitrate:
            return
        if flight is not None:
            node, record, end = flight
            self._in_flight = None
            self._bus_free_ns = end
            if node.sock.fileno() in self._nodes:
                self._deliver(node, record, end)
        self._arbitrate()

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


def _precise_sleep() -> None:
    """Timer slack 1 ns for this thread, so sleeps to a frame's end wake on time."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass


def run_broker(channel: str, bitrate: int = 0, quiet: bool = False, priority: int = 0) -> int:
    """Serve ``channel`` until SIGTERM or SIGINT; print one line when listening.

    ``priority`` > 0 runs the broker under SCHED_FIFO at that priority (the bus is
    the rig's hardware: it should not wait behind the nodes); a refusal is a warning.
    """
    with Broker(channel, bitrate) as broker:
        _precise_sleep()
        if priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except OSError as exc:
                print(f"nsbc-rt canbus: warning: SCHED_FIFO {priority} refused: {exc}",
                      file=sys.stderr)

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
    """``python -m nsbc_rt.drivers.canbus.broker --channel PATH [--bitrate N]``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_broker(args.channel, args.bitrate, args.quiet, args.priority)
    except NsbcError as exc:
        print(f"canbus: error: {exc}", file=sys.stderr)
        return exc.exit_code


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The broker's command-line options (shared with ``nsbc-rt canbus``)."""
    parser.add_argument("--channel", required=True, help="Unix socket path of the bus")
    parser.add_argument("--bitrate", type=int, default=0,
                        help="pace the bus at this bit rate [bit/s] (default 0: unpaced)")
    parser.add_argument("--priority", type=int, default=0, metavar="N",
                        help="run under SCHED_FIFO priority N (default 0: SCHED_OTHER)")
    parser.add_argument("--quiet", action="store_true", help="print nothing")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
