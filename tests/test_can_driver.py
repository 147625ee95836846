"""The CAN protocol (DBC, packers, CRC) and the CAN driver backend on python-can's
in-process ``virtual`` interface (the driver does not know which interface it is on):
its checks, and its lifecycle (the arm it refuses, the heartbeat's NodeState)."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from nsbc_rt.config import load_config
from nsbc_rt.drivers.can.backend import CanDriver
from nsbc_rt.drivers.can.protocol import (
    DEFAULT_DBC,
    EXPECTED,
    FAULT_STROKE_LIMIT,
    FAULT_WATCHDOG,
    NODE_ENABLED,
    NODE_IDLE,
    NODE_WATCHDOG,
    ProtocolError,
    crc8_sae_j1850,
    describe_gateway_faults,
    frame_table,
    load_protocol,
)
from nsbc_rt.drivers.can.settings import CanSettings
from nsbc_rt.errors import DriverError
from nsbc_rt.hardware.driver import (
    MEAS_SAMPLE,
    MEAS_STATUS,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    STATUS_BRIDGED,
    STATUS_GATEWAY_FAULT,
    STATUS_SENSOR_DISAGREE,
    STATUS_STROKE_LIMIT,
    Lifecycle,
)
from nsbc_rt.hardware.registry import open_driver

DB = cantools.database.load_file(str(DEFAULT_DBC))
REPO = Path(__file__).resolve().parents[1]
_channels = itertools.count()
DRIVE_ID, HEARTBEAT_ID = 0x100, 0x700


def test_crc8_sae_j1850_check_value():
    # CRC RevEng catalogue, CRC-8/SAE-J1850: check("123456789") = 0x4B
    assert crc8_sae_j1850(b"123456789", 9) == 0x4B
    assert crc8_sae_j1850(b"", 0) == 0x00  # init 0xFF xor-out 0xFF


def _reference_frame(name: str, values: dict) -> bytes:
    """The frame as cantools encodes it, with our CRC in the Crc byte."""
    message = DB.get_message_by_name(name)
    data = bytearray(message.encode({**values, "Crc": 0}, strict=False))
    data[-1] = crc8_sae_j1850(data, len(data) - 1, message.frame_id)
    return bytes(data)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_packers_give_the_bytes_cantools_gives(name):
    protocol = load_protocol()
    packer = protocol[name]
    message = DB.get_message_by_name(name)
    rng = np.random.default_rng(7)
    for _ in range(200):
        values = {}
        for sig in message.signals:
            if sig.name == "Crc":
                continue
            bits = sig.length
            low, high = (-(1 << bits - 1), (1 << bits - 1) - 1) if sig.is_signed else (
                0, (1 << bits) - 1)
            values[sig.name] = int(rng.integers(low, high + 1)) * sig.scale  # on the grid
        buf = bytearray(packer.length)
        packer.pack_into(buf, *(values[n] for n in packer.names))
        assert bytes(buf) == _reference_frame(name, values)
        assert packer.crc_ok(buf)
        decoded = message.decode(bytes(buf), decode_choices=False)
        raw = packer.unpack(buf)
        for i, n in enumerate(packer.names):
            assert raw[i] * packer.scale[i] == pytest.approx(decoded[n], abs=1e-12)


def test_packers_saturate_to_the_raw_range():
    packer = load_protocol()["SENSOR_ACCEL"]
    buf = bytearray(8)
    packer.pack_into(buf, 99.0, -99.0, 70000, 0)
    assert packer.unpack(buf)[:3] == (32767, -32768, 65535)


def test_a_dbc_without_the_expected_signals_is_refused_naming_them(tmp_path):
    text = DEFAULT_DBC.read_text()
    text = text.replace(' SG_ Accel2 : 16|16@1- (0.001,0) [-32.768|32.767] "m/s^2" CONTROLLER\n',
                        "")
    start = text.index("BO_ 1792 HEARTBEAT_CONTROLLER")
    end = text.index("BO_ 1793")
    text = text[:start] + text[end:]
    text = "\n".join(line for line in text.splitlines() if " 1792 " not in line) + "\n"
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(ProtocolError, match="missing SENSOR_ACCEL.Accel2, HEARTBEAT_CONTROLLER"):
        load_protocol(bad)
    with pytest.raises(ProtocolError, match="cannot read"):
        load_protocol(tmp_path / "absent.dbc")


def test_a_dbc_with_a_layout_the_packers_cannot_follow_is_refused(tmp_path):
    text = DEFAULT_DBC.read_text().replace("SG_ Disp : 0|32@1-", "SG_ Disp : 4|28@1-")
    bad = tmp_path / "unaligned.dbc"
    bad.write_text(text)
    with pytest.raises(ProtocolError, match="SENSOR_DISP.Disp must be a little-endian"):
        load_protocol(bad)


def test_frame_table_lists_every_signal():
    table = frame_table()
    for name, signals in EXPECTED.items():
        assert name in table
        assert all(f"| {s} |" in table for s in signals)


# --------------------------------------------------------------------------- the driver
class Gateway:
    """The table's side of an in-process virtual bus: sends sensor frames by hand."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)

    def send(self, name: str, data: bytes, can_id: int | None = None) -> None:
        frame_id = DB.get_message_by_name(name).frame_id if can_id is None else can_id
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    def sample(self, k: int, a1: float, a2: float, disp: float, status: int = 0,
               parts: str = "ad") -> None:
        if "a" in parts:
            self.send("SENSOR_ACCEL", _reference_frame("SENSOR_ACCEL", {
                "Accel1": a1, "Accel2": a2, "SampleCounter": k % 65536, "Status": status}))
        if "d" in parts:
            self.send("SENSOR_DISP", _reference_frame("SENSOR_DISP", {
                "Disp": disp, "SampleCounter": k % 65536}))

    def heartbeat(self, state: int = 0, alive: int = 1) -> None:
        self.send("HEARTBEAT_GATEWAY", _reference_frame("HEARTBEAT_GATEWAY", {
            "NodeState": state, "AliveCounter": alive}))

    def fault(self, code: int = FAULT_WATCHDOG, counter: int = 1) -> None:
        self.send("GATEWAY_FAULT", _reference_frame("GATEWAY_FAULT", {
            "FaultCode": code, "Counter": counter}))

    def drives(self) -> list[dict]:
        out = []
        while (msg := self.bus.recv(timeout=0.01)) is not None:
            out.append(DB.decode_message(msg.arbitration_id, bytes(msg.data),
                                         decode_choices=False) |
                       {"id": msg.arbitration_id})
        return out


def _rig(heartbeat_s: float):
    channel = f"test-can-{next(_channels)}"
    gateway = Gateway(channel)
    settings = CanSettings(interface="virtual", channel=channel, bitrate=1_000_000,
                           bridge_samples=2, heartbeat_s=heartbeat_s)
    driver = CanDriver(1000.0, settings)
    driver.configure()
    yield gateway, driver
    driver.close()
    gateway.bus.shutdown()


@pytest.fixture()
def rig():
    """Gateway and configured driver; heartbeats every 5 ms (5 writes)."""
    yield from _rig(0.005)


@pytest.fixture()
def slow_rig():
    """As ``rig``, heartbeats every 100 ms: activate wants one within 300 ms (a VM stall
    between the heartbeat and the arm does not make the test fail)."""
    yield from _rig(0.1)


def test_a_sample_is_the_mean_of_the_accelerometers_and_the_displacement(rig):
    gateway, driver = rig
    assert driver.hardware_paced
    gateway.sample(41, 1.000, 1.004, 0.01234567)
    m = driver.read()
    assert m[MEAS_TABLE_ACCEL] == pytest.approx(1.002, abs=1e-12)
    assert m[MEAS_TABLE_DISP] == pytest.approx(0.01234567, abs=1e-12)
    assert m[MEAS_SAMPLE] == 41 and m[MEAS_STATUS] == 0
    driver.write(0.0123)
    drive = gateway.drives()[0]
    assert drive["id"] == 0x100 and drive["SampleCounter"] == 41
    assert drive["Drive"] == pytest.approx(0.0123, abs=1e-8)


def test_bad_frames_are_counted_and_ignored(rig):
    gateway, driver = rig
    gateway.sample(1, 0.1, 0.1, 0.0)
    driver.read()
    good = bytearray(_reference_frame("SENSOR_ACCEL", {"Accel1": 5, "Accel2": 5,
                                                       "SampleCounter": 2, "Status": 0}))
    good[0] ^= 0x01
    gateway.send("SENSOR_ACCEL", bytes(good))                  # corrupt
    gateway.send("SENSOR_ACCEL", b"\x00\x01", )                # short
    gateway.send("SENSOR_ACCEL", bytes(8), can_id=0x123)       # unknown id
    gateway.sample(1, 0.1, 0.1, 0.0)                           # duplicate of sample 1
    gateway.sample(0, 0.1, 0.1, 0.0, parts="a")                # stale
    gateway.sample(2, 0.2, 0.2, 0.002)
    m = driver.read()
    assert m[MEAS_SAMPLE] == 2 and m[MEAS_TABLE_ACCEL] == pytest.approx(0.2)
    stats = driver.statistics()
    assert stats["crc_errors"] == 1 and stats["bad_length"] == 1
    assert stats["unknown_ids"] == 1 and stats["duplicate"] == 2 and stats["stale"] == 1
    assert stats["samples"] == 2 and stats["bridged"] == 0


def test_incomplete_and_out_of_order_parts(rig):
    gateway, driver = rig
    gateway.sample(10, 0, 0, 0)
    driver.read()
    gateway.sample(11, 1, 1, 0.001, parts="a")   # its displacement never comes
    gateway.sample(12, 2, 2, 0.002, parts="a")
    gateway.sample(11, 1, 1, 0.001, parts="d")   # older than the half sample held
    gateway.sample(12, 2, 2, 0.002, parts="d")
    m = driver.read()  # sample 11 is lost: bridged first, one read per sample
    assert m[MEAS_SAMPLE] == 11 and int(m[MEAS_STATUS]) & STATUS_BRIDGED
    assert m[MEAS_TABLE_ACCEL] == 0.0
    m = driver.read()
    assert m[MEAS_SAMPLE] == 12 and m[MEAS_TABLE_ACCEL] == pytest.approx(2.0)
    stats = driver.statistics()
    assert stats["incomplete"] == 1 and stats["out_of_order"] == 1 and stats["missing"] == 1
    assert stats["bridged"] == 1


def test_short_gaps_are_bridged_long_ones_stop_the_counter(rig):
    gateway, driver = rig
    gateway.sample(100, 1.0, 1.0, 0.010)
    driver.read()
    driver.write(0.0)
    for expected in (101, 102):  # bridge_samples = 2: held readings, counter advances
        m = driver.read()
        assert m[MEAS_SAMPLE] == expected and int(m[MEAS_STATUS]) & STATUS_BRIDGED
        assert m[MEAS_TABLE_ACCEL] == 1.0 and m[MEAS_TABLE_DISP] == pytest.approx(0.010)
        driver.write(0.0)
    for _ in range(3):  # past the limit: no new reading (the supervisor's sensor timeout)
        assert driver.read()[MEAS_SAMPLE] == 102
    # the drive frames answer the bridged samples' counters
    assert [d["SampleCounter"] for d in gateway.drives() if d["id"] == 0x100][:3] == [
        100, 101, 102]
    gateway.sample(110, 2.0, 2.0, 0.020)  # back after the limit: resynchronised
    m = driver.read()
    assert m[MEAS_SAMPLE] == 110 and m[MEAS_STATUS] == 0
    stats = driver.statistics()
    assert stats["bridged"] == 2 and stats["no_reading"] == 3


def test_a_restarted_gateway_is_resynchronised(rig):
    gateway, driver = rig
    gateway.sample(40000, 1.0, 1.0, 0.0)
    driver.read()
    gateway.sample(40001, 1.0, 1.0, 0.0, parts="a")  # half a sample, then it stops
    for _ in range(4):  # bridged twice, then no reading
        driver.read()
    gateway.sample(0, 3.0, 3.0, 0.0)  # it starts again from sample 0
    m = driver.read()
    assert m[MEAS_TABLE_ACCEL] == pytest.approx(3.0) and m[MEAS_STATUS] == 0


def test_extrapolating_bridge(rig):
    gateway, driver = rig
    driver.settings = CanSettings(interface="virtual", channel="x", bridge="extrapolate",
                                  bridge_samples=2)
    gateway.sample(1, 1.0, 1.0, 0.010)
    driver.read()
    gateway.sample(2, 1.5, 1.5, 0.012)
    driver.read()
    m = driver.read()  # gap: continue the last slope
    assert m[MEAS_TABLE_ACCEL] == pytest.approx(2.0) and m[MEAS_TABLE_DISP] == pytest.approx(
        0.014)


def test_status_bits_disagreement_stroke_and_gateway_fault(rig):
    gateway, driver = rig
    gateway.sample(5, 1.0, 2.0, 0.0, status=0x01)
    status = int(driver.read()[MEAS_STATUS])
    assert status & STATUS_SENSOR_DISAGREE and status & STATUS_STROKE_LIMIT
    gateway.send("GATEWAY_FAULT", _reference_frame("GATEWAY_FAULT", {"FaultCode": 1,
                                                                     "Counter": 1}))
    gateway.sample(6, 1.0, 1.0, 0.0)
    assert int(driver.read()[MEAS_STATUS]) & STATUS_GATEWAY_FAULT
    assert driver.statistics()["disagree"] == 1 and driver.statistics()["gateway_faults"] == 1


def test_counter_wraps_and_heartbeats_go_out(rig):
    gateway, driver = rig
    for k in range(65533, 65540):
        gateway.sample(k, 0.0, 0.0, 0.0)
        assert driver.read()[MEAS_SAMPLE] == k  # unwrapped past 65535
        driver.write(0.001)
    frames = gateway.drives()
    assert [f["SampleCounter"] for f in frames if f["id"] == 0x100] == [
        k % 65536 for k in range(65533, 65540)]
    beats = [f for f in frames if f["id"] == 0x700]
    # every 5 writes; idle although the drive is not zero: the state is the lifecycle's
    assert len(beats) == 1 and beats[0]["NodeState"] == NODE_IDLE
    assert driver.statistics()["missing"] == 0
    assert driver.round_trips_us().size == 7


def test_a_closed_driver_refuses(rig):
    _, driver = rig
    driver.close()
    driver.close()
    with pytest.raises(DriverError):
        driver.read()


def test_a_bus_that_cannot_be_opened_names_interface_and_channel():
    driver = CanDriver(1000.0, CanSettings(interface="no_such_iface", channel="can9"))
    assert driver.bus is None                                 # nothing opened before configure
    with pytest.raises(DriverError, match="interface 'no_such_iface', channel 'can9'"):
        driver.configure()
    assert driver.lifecycle is Lifecycle.UNCONFIGURED
    driver.close()


def test_open_driver_takes_the_configs_driver_can(tmp_path):
    channel = f"test-can-{next(_channels)}"
    text = (REPO / "configs" / "hil-can.toml").read_text()
    text = text.replace('interface = "nsbc_ipc"', 'interface = "virtual"').replace(
        'channel = "/tmp/nsbc-can0"', f'channel = "{channel}"')
    path = tmp_path / "rig.toml"
    path.write_text(text)
    config = load_config(path)
    gateway = Gateway(channel)
    try:
        with open_driver(config.driver.backend, config, latency_capacity=16) as driver:
            assert isinstance(driver, CanDriver) and driver.lifecycle is Lifecycle.INACTIVE
            assert driver.settings is config.driver.settings_of("can")
            assert driver.settings.bridge_samples == 3 and driver._round_trip.size == 16
            gateway.sample(7, 0.5, 0.5, 0.001)
            assert driver.read()[MEAS_SAMPLE] == 7
    finally:
        gateway.bus.shutdown()


# --------------------------------------------------------------------------- lifecycle
def _heard(gateway: Gateway, driver: CanDriver, k: int = 1, state: int = 0) -> None:
    """The gateway's heartbeat, then a sample; the driver reads both."""
    gateway.heartbeat(state)
    gateway.sample(k, 0.0, 0.0, 0.0)
    assert driver.read()[MEAS_SAMPLE] == k


def test_activate_is_refused_while_the_gateway_is_silent(slow_rig):
    gateway, driver = slow_rig
    gateway.sample(1, 0.0, 0.0, 0.0)          # sensor frames, but no heartbeat yet
    driver.read()
    with pytest.raises(DriverError, match="gateway is silent: no gateway heartbeat") as info:
        driver.activate()
    assert "interface 'virtual'" in str(info.value)
    assert driver.lifecycle is Lifecycle.INACTIVE and driver.node_state == NODE_IDLE
    _heard(gateway, driver, 2)
    time.sleep(0.35)                          # > 3 heartbeat periods of 100 ms
    with pytest.raises(DriverError, match=r"went silent: its last heartbeat is \d"):
        driver.activate()
    assert not driver.active
    assert [f for f in gateway.drives() if f["id"] == HEARTBEAT_ID
            and f["NodeState"] == NODE_ENABLED] == []


@pytest.mark.parametrize("latched,fault,what", [
    (True, None, "watchdog latched"),
    (False, FAULT_WATCHDOG, "drive watchdog expired"),
    (False, FAULT_WATCHDOG | FAULT_STROKE_LIMIT, "drive watchdog expired, stroke limit"),
])
def test_activate_is_refused_while_the_gateway_reports_a_fault(slow_rig, latched, fault, what):
    gateway, driver = slow_rig
    _heard(gateway, driver, 1, NODE_WATCHDOG if latched else 0)
    if fault is not None:
        gateway.fault(fault)
        gateway.sample(2, 0.0, 0.0, 0.0)
        driver.read()
    with pytest.raises(DriverError, match=f"gateway reports a fault \\({what}\\)"):
        driver.activate()
    assert driver.lifecycle is Lifecycle.INACTIVE and driver.statistics()["activations"] == 0
    _heard(gateway, driver, 2 if fault is None else 3)   # an OK heartbeat clears it
    driver.activate()
    assert driver.active


def test_the_heartbeat_follows_the_lifecycle(slow_rig):
    gateway, driver = slow_rig
    _heard(gateway, driver, 1)
    driver.write(0.0)
    assert gateway.drives()[0]["id"] == DRIVE_ID
    _heard(gateway, driver, 2)
    driver.activate()                         # the enable heartbeat goes out at once
    frames = gateway.drives()
    assert [(f["id"], f["NodeState"]) for f in frames] == [(HEARTBEAT_ID, NODE_ENABLED)]
    for k in range(3, 203):                   # and every heartbeat while ACTIVE (100 writes)
        gateway.sample(k, 0.0, 0.0, 0.0)
        driver.read()
        driver.write(0.0)
    beats = [f["NodeState"] for f in gateway.drives() if f["id"] == HEARTBEAT_ID]
    assert beats == [NODE_ENABLED, NODE_ENABLED]
    driver.deactivate()                       # a zero drive, then the idle heartbeat
    frames = gateway.drives()
    assert [f["id"] for f in frames] == [DRIVE_ID, HEARTBEAT_ID]
    assert frames[0]["Drive"] == 0.0 and frames[0]["SampleCounter"] == 202
    assert frames[1]["NodeState"] == NODE_IDLE
    driver.deactivate()                       # idempotent: nothing more is sent
    assert gateway.drives() == []
    for k in range(203, 403):
        gateway.sample(k, 0.0, 0.0, 0.0)
        driver.read()
        driver.write(0.001)
    beats = [f["NodeState"] for f in gateway.drives() if f["id"] == HEARTBEAT_ID]
    assert beats == [NODE_IDLE, NODE_IDLE]
    stats = driver.statistics()
    assert (stats["activations"], stats["deactivations"], stats["node_state"]) == (1, 1, 0)


def test_close_while_active_leaves_the_table_commanded_to_zero(slow_rig):
    gateway, driver = slow_rig
    _heard(gateway, driver, 5)
    driver.activate()
    driver.write(0.004)
    gateway.drives()
    driver.close()
    frames = gateway.drives()
    assert [(f["id"], f.get("Drive"), f.get("NodeState")) for f in frames] == [
        (DRIVE_ID, 0.0, None), (HEARTBEAT_ID, None, NODE_IDLE)]


class _RefusingBus(can.BusABC):
    """A bus that receives from ``inner`` and refuses to transmit once ``refuse`` is set."""

    def __init__(self, inner: can.BusABC):
        self.inner, self.refuse = inner, False
        super().__init__(channel="refusing")

    def send(self, msg, timeout=None):
        if self.refuse:
            raise can.CanOperationError("bus off")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()


def test_an_enable_that_cannot_be_sent_refuses_the_arm_and_deactivate_never_raises():
    channel = f"test-can-{next(_channels)}"
    gateway = Gateway(channel)
    inner = can.Bus(interface="virtual", channel=channel)
    bus = _RefusingBus(inner)
    try:
        with CanDriver(1000.0, CanSettings(interface="virtual", channel=channel,
                                           heartbeat_s=0.1), bus=bus) as driver:
            _heard(gateway, driver, 1)
            bus.refuse = True
            with pytest.raises(DriverError, match="cannot send the enable heartbeat"):
                driver.activate()
            assert driver.lifecycle is Lifecycle.INACTIVE and driver.node_state == NODE_IDLE
            bus.refuse = False
            driver.activate()
            bus.refuse = True
            driver.deactivate()               # two sends refused: counted, not raised
            assert driver.lifecycle is Lifecycle.INACTIVE
            assert driver.statistics()["tx_errors"] == 3 + 2
        assert not inner._is_shutdown          # a bus passed in is not shut down
    finally:
        bus.shutdown()
        inner.shutdown()
        gateway.bus.shutdown()


def test_gateway_fault_names():
    assert describe_gateway_faults(0) == []
    assert describe_gateway_faults(0b101) == ["drive watchdog expired", "amplifier off"]
    assert describe_gateway_faults(0x100) == ["bit 8"]


def test_the_frame_table_in_the_docs_is_the_dbcs():
    doc = (DEFAULT_DBC.parents[2] / "docs" / "CAN.md").read_text()
    assert frame_table() in doc
