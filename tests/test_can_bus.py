"""The cross-process CAN bus (drivers/canbus): broker + python-can interface plugin."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from nsbc_rt.drivers.canbus.wire import frame_bits


def start_broker(path: Path, bitrate: int = 0) -> subprocess.Popen:
    """A broker process on ``path``; returns once it listens."""
    proc = subprocess.Popen([sys.executable, "-m", "nsbc_rt.drivers.canbus.broker", "--channel",
                             str(path), "--bitrate", str(bitrate)], stdout=subprocess.PIPE,
                            text=True)
    line = proc.stdout.readline()
    assert "listening on" in line, line
    return proc


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture()
def broker(tmp_path):
    path = tmp_path / "can0"
    proc = start_broker(path)
    yield path
    stop(proc)


def bus(path: Path, **kwargs) -> can.BusABC:
    return can.Bus(interface="nsbc_ipc", channel=str(path), **kwargs)


def test_the_interface_is_registered_with_python_can():
    assert can.interfaces.BACKENDS["nsbc_ipc"] == ("nsbc_rt.drivers.canbus.bus", "IpcBus")


def test_frames_go_to_every_other_node_in_order(broker):
    with bus(broker) as a, bus(broker) as b, bus(broker) as c:
        for i in range(200):
            a.send(can.Message(arbitration_id=0x100 + i % 3, data=i.to_bytes(2, "little"),
                               is_extended_id=False))
        for node in (b, c):
            got = [node.recv(timeout=5) for _ in range(200)]
            assert [int.from_bytes(m.data, "little") for m in got] == list(range(200))
            assert [m.arbitration_id for m in got] == [0x100 + i % 3 for i in range(200)]
            stamps = [m.timestamp for m in got]
            assert stamps == sorted(stamps) and abs(stamps[0] - time.time()) < 60
        assert a.recv(timeout=0.05) is None  # a sender does not hear itself by default


def test_receive_own_messages_and_extended_ids(broker):
    with bus(broker, receive_own_messages=True) as a, bus(broker) as b:
        sent = can.Message(arbitration_id=0x1ABCDE, data=[1, 2, 3], is_extended_id=True)
        a.send(sent)
        for node in (a, b):
            got = node.recv(timeout=5)
            assert got.arbitration_id == 0x1ABCDE and got.is_extended_id
            assert bytes(got.data) == b"\x01\x02\x03" and got.dlc == 3


def test_two_processes_share_the_bus(broker):
    with bus(broker) as listener:
        code = ("import can\n"
                f"b = can.Bus(interface='nsbc_ipc', channel={str(broker)!r})\n"
                "[b.send(can.Message(arbitration_id=0x7, data=[i], is_extended_id=False))"
                " for i in range(50)]\nb.shutdown()\n")
        subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
        got = [listener.recv(timeout=5) for _ in range(50)]
        assert [m.data[0] for m in got] == list(range(50))


def test_a_missing_broker_is_one_clear_error(tmp_path):
    with pytest.raises(can.CanInitializationError, match="cannot connect.*nowhere"):
        bus(tmp_path / "nowhere")


def test_a_second_broker_on_the_same_channel_is_refused(broker):
    result = subprocess.run([sys.executable, "-m", "nsbc_rt.drivers.canbus.broker", "--channel",
                             str(broker)], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "already listens" in result.stderr


def test_paced_bus_spaces_frames_by_their_length_and_checks_the_bitrate(tmp_path):
    path = tmp_path / "paced"
    bitrate = 125_000
    proc = start_broker(path, bitrate)
    try:
        with pytest.raises(can.CanInitializationError, match="does not match"):
            bus(path, bitrate=1_000_000)
        with bus(path, bitrate=bitrate) as a, bus(path) as b:
            for _ in range(40):
                a.send(can.Message(arbitration_id=0x80, data=bytes(8), is_extended_id=False))
            got = [b.recv(timeout=5) for _ in range(40)]
        # each 8-byte frame holds the wire for its stuffed length (Bosch CAN 2.0 sec 3.1)
        bit_time = frame_bits(8, False) / bitrate
        gaps = [y.timestamp - x.timestamp for x, y in zip(got, got[1:], strict=False)]
        assert min(gaps) >= 0.95 * bit_time
    finally:
        stop(proc)


def test_paced_arbitration_lets_the_lowest_id_win(tmp_path):
    path = tmp_path / "arb"
    proc = start_broker(path, 10_000)  # slow: frames pile up behind the first one
    try:
        with bus(path) as low, bus(path) as high, bus(path) as rx:
            high.send(can.Message(arbitration_id=0x300, data=[0], is_extended_id=False))
            time.sleep(0.002)  # 0x300 is on the wire now
            for i in range(1, 4):
                high.send(can.Message(arbitration_id=0x300, data=[i], is_extended_id=False))
            low.send(can.Message(arbitration_id=0x010, data=[9], is_extended_id=False))
            time.sleep(0.002)
            order = [(m.arbitration_id, m.data[0]) for m in (rx.recv(timeout=5)
                                                            for _ in range(5))]
        assert order[0] == (0x300, 0) and order[1] == (0x010, 9)
        assert [d for _, d in order[2:]] == [1, 2, 3]
    finally:
        stop(proc)


def test_frame_bits_closed_form():
    # Bosch CAN 2.0: 8-byte standard frame 111 bits + 3 interframe; worst-case stuffing
    # adds floor((34 + 64 - 1) / 4) = 24 bits (Tindell et al. 1995) -> 135
    assert frame_bits(8, False, stuffed=False) == 111
    assert frame_bits(8, False) == 135
    assert frame_bits(0, True) == 67 + (54 - 1) // 4
