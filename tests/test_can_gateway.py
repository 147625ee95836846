"""The gateway side of the CAN protocol (drivers/can/gateway.py) around the simulated
plant, on python-can's in-process ``virtual`` bus; and the plant node's CLI errors."""

from __future__ import annotations

import itertools
import subprocess
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from helpers import cli

from nsbc_rt.config import load_config
from nsbc_rt.drivers.can.gateway import Gateway, GatewayFaults
from nsbc_rt.drivers.can.protocol import (
    DEFAULT_DBC,
    GW_STATUS_DISABLED,
    NODE_ENABLED,
    NODE_IDLE,
    crc8_sae_j1850,
    load_protocol,
)
from nsbc_rt.drivers.can.settings import CanSettings
from nsbc_rt.drivers.sim.plant import Plant
from nsbc_rt.errors import ConfigError
from nsbc_rt.hardware.driver import MEAS_TABLE_ACCEL, MEAS_TABLE_DISP

REPO = Path(__file__).resolve().parents[1]
DB = cantools.database.load_file(str(DEFAULT_DBC))
_channels = itertools.count()


def _drive_frame(drive: float, counter: int) -> can.Message:
    message = DB.get_message_by_name("DRIVE_CMD")
    data = bytearray(message.encode({"Drive": drive, "SampleCounter": counter, "Crc": 0}))
    data[-1] = crc8_sae_j1850(data, 7, message.frame_id)
    return can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)


def _heartbeat(state: int, alive: int = 1) -> can.Message:
    """The controller heartbeat: NodeState 1 enables the gateway's amplifier, 0 disables it."""
    message = DB.get_message_by_name("HEARTBEAT_CONTROLLER")
    data = bytearray(message.encode({"NodeState": state, "AliveCounter": alive, "Crc": 0}))
    data[-1] = crc8_sae_j1850(data, 3, message.frame_id)
    return can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)


@pytest.fixture()
def bench():
    config = load_config(REPO / "configs" / "hil-can.toml")
    channel = f"gw-{next(_channels)}"
    controller = can.Bus(interface="virtual", channel=channel)
    table = can.Bus(interface="virtual", channel=channel)
    made = []

    def make(faults: GatewayFaults | None = None, enabled: bool = True,
             **can_changes) -> Gateway:
        """A gateway; ``enabled``: the controller heartbeat has enabled it (one tick)."""
        settings = CanSettings(gateway_drive_wait_s=0.0, gateway_watchdog_s=0.05,
                               gateway_ramp_mps=0.1, heartbeat_s=0.01, **can_changes)
        plant = Plant(config.system, config.plant, config.sample_rate_hz)
        gateway = Gateway(plant, load_protocol(), settings, table, faults,
                          config.plant.accel_noise_rms_mps2)
        made.append(gateway)
        assert not gateway.enabled                          # it starts disabled
        if enabled:
            _sensor_frames(controller)                      # sample 0's
            controller.send(_heartbeat(NODE_ENABLED))
            controller.send(_drive_frame(0.0, 0))
            gateway.tick()
            assert gateway.enabled
        return gateway

    yield make, controller
    controller.shutdown()
    table.shutdown()


def _sensor_frames(bus: can.BusABC) -> list[dict]:
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(DB.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
                   | {"id": msg.arbitration_id})
    return out


def test_the_mean_of_the_accelerometers_is_the_simulators_reading(bench):
    make, controller = bench
    gateway = make()
    frames = []
    for k in range(1, 51):
        reading = gateway.plant.measurement.copy()
        frames = _sensor_frames(controller)
        accel = next(f for f in frames if f["id"] == 0x080)
        disp = next(f for f in frames if f["id"] == 0x081)
        assert accel["SampleCounter"] == disp["SampleCounter"] == k
        # quantised to the DBC's 0.001 m/s^2 and 1e-8 m
        assert 0.5 * (accel["Accel1"] + accel["Accel2"]) == pytest.approx(
            reading[MEAS_TABLE_ACCEL], abs=1e-3)
        assert disp["Disp"] == pytest.approx(reading[MEAS_TABLE_DISP], abs=1e-8)
        controller.send(_drive_frame(0.001, k))
        gateway.tick()
    assert gateway.output_m == pytest.approx(0.001)
    stats = gateway.statistics()
    assert stats["drive_frames"] == 51 and stats["drive_late"] == 0
    assert stats["drives_ignored"] == 0 and stats["enables"] == 1 and stats["enabled"]


def test_the_newest_drive_wins_and_old_ones_are_stale(bench):
    make, controller = bench
    gateway = make()
    controller.send(_drive_frame(0.002, 1))
    controller.send(_drive_frame(0.001, 0))  # older: stale
    gateway.tick()
    assert gateway.output_m == pytest.approx(0.002)
    gateway.tick()  # no drive for sample 2: held, counted late
    assert gateway.output_m == pytest.approx(0.002)
    assert gateway.statistics()["stale_drives"] == 1 and gateway.statistics()["drive_late"] == 1


def test_the_watchdog_latches_ramps_to_zero_and_unlatches_on_zero(bench):
    make, controller = bench
    gateway = make()
    controller.send(_drive_frame(0.01, 1))
    gateway.tick()
    assert gateway.output_m == pytest.approx(0.01)
    gateway._last_valid_ns -= 10**9  # a second of silence from the controller
    gateway.tick()
    assert gateway.latched and gateway.statistics()["watchdog_trips"] == 1
    frames = _sensor_frames(controller)
    assert any(f["id"] == 0x010 and f["FaultCode"] & 1 for f in frames)
    for _ in range(200):
        gateway._last_valid_ns -= 10**9
        gateway.tick()
    assert gateway.output_m == 0.0  # 0.01 m at 0.1 mm per sample: 100 samples
    status = [f["Status"] for f in _sensor_frames(controller) if f["id"] == 0x080]
    assert status and all(s & 0x02 for s in status)
    controller.send(_drive_frame(0.005, gateway.sample & 0xFFFF))  # not zero: stays latched
    gateway.tick()
    assert gateway.latched and gateway.output_m == 0.0
    controller.send(_drive_frame(0.0, gateway.sample & 0xFFFF))
    gateway.tick()
    assert not gateway.latched


def test_injected_faults_drop_corrupt_and_stale(bench):
    make, controller = bench
    faults = GatewayFaults(drop_fraction=0.1, corrupt_fraction=0.1, stale_at_s=0.0,
                           stale_samples=5, time_base="node", seed=4)
    gateway = make(faults, enabled=False)
    protocol = load_protocol()
    packers = {0x080: protocol["SENSOR_ACCEL"], 0x081: protocol["SENSOR_DISP"]}
    frames = []
    for k in range(400):
        controller.send(_drive_frame(0.0, k))
        gateway.tick()
        while (msg := controller.recv(timeout=0)) is not None:
            if msg.arbitration_id in packers:
                frames.append(msg)
    stats = gateway.statistics()
    assert len(frames) == stats["sensor_frames_sent"]
    assert stats["frames_dropped"] == pytest.approx(0.1 * 802, rel=0.4)
    bad_crc = sum(not packers[m.arbitration_id].crc_ok(m.data) for m in frames)
    assert bad_crc == stats["frames_corrupted"] > 0
    counters = [packers[0x080].unpack(m.data)[2] for m in frames
                if m.arbitration_id == 0x080 and packers[0x080].crc_ok(m.data)]
    assert any(b <= a for a, b in zip(counters, counters[1:], strict=False))  # stale ones
    assert stats["stale_counters_sent"] >= 1
    with pytest.raises(ConfigError, match="drop_fraction"):
        GatewayFaults(drop_fraction=1.5)


def test_a_silent_gateway_sends_nothing(bench):
    make, controller = bench
    gateway = make(GatewayFaults(silent_at_s=0.0, silent_for_s=10.0, time_base="node"),
                   enabled=False)
    for k in range(20):
        controller.send(_drive_frame(0.0, k))
        gateway.tick()
    assert _sensor_frames(controller) == []
    assert gateway.statistics()["silent_ticks"] == 21  # sample 0 (at construction) + 20


def test_a_disabled_gateway_holds_zero_and_ignores_drives(bench):
    make, controller = bench
    gateway = make(enabled=False)
    for k in range(20):
        controller.send(_drive_frame(0.01, k))
        gateway.tick()
    assert gateway.output_m == 0.0 and gateway.plant.measurement[MEAS_TABLE_DISP] == \
        pytest.approx(0.0, abs=1e-4)                       # the noise, no motion
    stats = gateway.statistics()
    assert stats["drives_ignored"] == stats["drive_frames"] == 20 and not stats["enabled"]
    assert stats["drive_late"] == 0
    status = [f["Status"] for f in _sensor_frames(controller) if f["id"] == 0x080]
    assert status and all(s & GW_STATUS_DISABLED for s in status)
    gateway._last_valid_ns -= 10**9                        # no watchdog while disabled
    gateway.tick()
    assert not gateway.latched and gateway.statistics()["watchdog_trips"] == 0
    _sensor_frames(controller)
    controller.send(_heartbeat(NODE_ENABLED))              # armed: it follows from here
    gateway.tick()
    assert gateway.enabled and gateway.output_m == 0.0     # nothing from before the enable
    controller.send(_drive_frame(0.003, gateway.sample & 0xFFFF))
    gateway.tick()
    assert gateway.output_m == pytest.approx(0.003)
    assert not any(f["Status"] & GW_STATUS_DISABLED for f in _sensor_frames(controller)
                   if f["id"] == 0x080)


def test_disabling_ramps_the_output_to_zero(bench):
    make, controller = bench
    gateway = make()
    controller.send(_drive_frame(0.005, gateway.sample & 0xFFFF))
    gateway.tick()
    assert gateway.output_m == pytest.approx(0.005)
    controller.send(_heartbeat(NODE_IDLE))                 # disarmed while away from zero
    outputs = []
    for _ in range(60):
        controller.send(_drive_frame(0.005, gateway.sample & 0xFFFF))  # ignored
        gateway.tick()
        outputs.append(gateway.output_m)
    steps = -np.diff([0.005, *outputs])
    # 0.1 m/s at 1 kHz: 0.1 mm per sample, 50 samples to zero (to rounding), then zero
    np.testing.assert_allclose(steps[:49], 1e-4, rtol=1e-9)
    assert abs(outputs[49]) < 1e-12 and set(outputs[51:]) == {0.0}
    assert not gateway.enabled and gateway.statistics()["drives_ignored"] == 60


def test_the_plant_node_refuses_a_bus_it_cannot_open(tmp_path):
    result = subprocess.run([*cli(), "plant", "--config", str(REPO / "configs/hil-can.toml"),
                             "--channel", str(tmp_path / "no-broker"), "--duration", "1"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "interface 'nsbc_ipc', channel" in result.stderr and "no-broker" in result.stderr


def test_the_plant_node_refuses_a_dbc_that_does_not_match(tmp_path):
    dbc = tmp_path / "old.dbc"
    dbc.write_text(DEFAULT_DBC.read_text().replace("SG_ Accel2 ", "SG_ AccelB "))
    config = tmp_path / "hil.toml"
    config.write_text((REPO / "configs" / "hil-can.toml").read_text().replace(
        'dbc = ""', f'dbc = "{dbc}"'))
    result = subprocess.run([*cli(), "plant", "--config", str(config), "--duration", "1"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "missing SENSOR_ACCEL.Accel2" in result.stderr
