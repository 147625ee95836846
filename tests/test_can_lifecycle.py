"""ARM, DISARM and the end of a run reach the CAN gateway through the hard loop.

The hard loop's executor on the ``can`` backend (hardware paced by the gateway's
sensor frames) and the simulated table's real gateway (nsbc_rt.drivers.can.gateway
around the sim plant), ticking in a thread, on python-can's in-process ``virtual``
bus.  Reference: the lifecycle of nsbc_rt.hardware.driver and docs/CAN.md: the
gateway follows drive frames only while the controller's heartbeat says enabled,
which it says from ARM until the table rests.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from pathlib import Path

import can
import pytest
from helpers import write_plan

from nsbc_rt.config import load_config
from nsbc_rt.drivers.can.gateway import Gateway
from nsbc_rt.drivers.can.protocol import load_protocol
from nsbc_rt.drivers.sim.plant import Plant
from nsbc_rt.hardware.driver import Lifecycle
from nsbc_rt.hardware.registry import open_driver
from nsbc_rt.rt import control_block as cb
from nsbc_rt.rt.limits import describe_flags
from nsbc_rt.rt.ring import EventRing, SampleRing
from nsbc_rt.rt.states import Command, State
from nsbc_rt.service.hardloop import HardLoop

REPO = Path(__file__).resolve().parents[1]
_channels = itertools.count()
RATE_HZ = 500.0


class GatewayThread:
    """The simulated table's gateway, one tick per sample period, in a thread."""

    def __init__(self, config, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)
        plant = Plant(config.system, config.plant, config.sample_rate_hz)
        self.gateway = Gateway(plant, load_protocol(), config.driver.settings_of("can"),
                               self.bus, accel_noise_rms_mps2=config.plant.accel_noise_rms_mps2)
        self.period_s = 1.0 / config.sample_rate_hz
        self.running = threading.Event()
        self.running.set()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        due = time.monotonic()
        while self.running.is_set():
            self.gateway.tick()
            due += self.period_s
            time.sleep(max(0.0, due - time.monotonic()))

    @property
    def enabled(self) -> bool:
        return bool(self.gateway.statistics()["enabled"])

    def stop(self) -> None:
        self.running.clear()
        self.thread.join(timeout=10)
        self.bus.shutdown()


@pytest.fixture()
def can_loop(tmp_path):
    text = (REPO / "configs" / "hil-can.toml").read_text()
    channel = f"test-lifecycle-{next(_channels)}"
    for old, new in (('interface = "nsbc_ipc"', 'interface = "virtual"'),
                     ('channel = "/tmp/nsbc-can0"', f'channel = "{channel}"'),
                     ("sample_rate_hz = 1000.0", f"sample_rate_hz = {RATE_HZ}")):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "can.toml"
    path.write_text(text)
    config = load_config(path)
    gateway = GatewayThread(config, channel)
    samples = SampleRing(tmp_path / "samples", 20_000, create=True)
    events = EventRing(tmp_path / "events", 512, create=True)
    control = cb.ControlBlock(tmp_path / "control", create=True)
    try:
        with open_driver("can", config) as driver:
            loop = HardLoop(config, driver, samples, events, control)
            loop.warm_up()  # as the hard-loop process does: no compilation inside a run
            executor = loop.executor

            def send(code: Command, argument: str = "") -> tuple[bool, str]:
                control.post(code, argument)
                executor.run_once()
                return control.answer()

            def cycles(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    executor.run_once()

            def heard(timeout_s: float = 10.0) -> None:
                """Cycle until the next gateway heartbeat has come in (a fresh one)."""
                before = driver.statistics()["gateway_heartbeats"]
                end = time.monotonic() + timeout_s
                while driver.statistics()["gateway_heartbeats"] == before:
                    assert time.monotonic() < end, "no gateway heartbeat"
                    executor.run_once()

            yield config, loop, gateway, send, cycles, heard, events
    finally:
        gateway.stop()
        control.close()
        samples.close()
        events.close()


def test_arm_enables_the_gateway_and_disarm_and_the_run_end_disable_it(can_loop, tmp_path):
    config, loop, gateway, send, cycles, heard, events = can_loop
    executor, driver = loop.executor, loop.executor.driver
    plan = tmp_path / "plan.npz"
    n = write_plan(plan, config, window_s=(0.0, 1.0), scale=0.5)
    cycles(0.3)                                   # synchronised; heartbeats both ways
    assert not gateway.enabled and driver.lifecycle is Lifecycle.INACTIVE
    assert send(Command.LOAD, str(plan))[0]
    heard()                                       # the gateway is alive right now
    assert send(Command.ARM) == (True, "armed") and driver.lifecycle is Lifecycle.ACTIVE
    cycles(0.05)
    assert gateway.enabled
    assert send(Command.DISARM)[0] and driver.lifecycle is Lifecycle.INACTIVE
    cycles(0.05)
    assert not gateway.enabled and gateway.gateway.output_m == 0.0
    heard()
    assert send(Command.ARM) == (True, "armed")
    assert send(Command.START, json.dumps({"run_id": 1}))[0]
    moved = commanded = 0.0
    while executor.running:
        executor.run_once()
        moved = max(moved, abs(gateway.gateway.output_m))
        commanded = max(commanded, abs(executor.last_drive))
    assert executor.state == State.IDLE and executor.k == n
    assert commanded > 1e-4 and moved > 0.5 * commanded   # the gateway followed the drive
    assert driver.lifecycle is Lifecycle.INACTIVE
    cycles(0.05)
    assert not gateway.enabled
    stats = driver.statistics()
    assert stats["activations"] == 2 and stats["deactivations"] == 2


def test_a_silent_gateway_refuses_the_arm_with_its_reason(can_loop, tmp_path):
    config, loop, gateway, send, cycles, _, events = can_loop
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, window_s=(0.0, 1.0))
    cycles(0.3)
    assert send(Command.LOAD, str(plan))[0]
    gateway.stop()                                # the table's gateway loses power
    cycles(0.5)                                   # longer than three heartbeat periods
    ok, reply = send(Command.ARM)
    assert not ok and "gateway" in reply and "silent" in reply, reply
    assert loop.executor.state == State.LOADED
    assert loop.executor.driver.lifecycle is Lifecycle.INACTIVE
    refused = [json.loads(m) for m in events.read(0)[0]]
    assert any(e["type"] == "refused" and "silent" in e["reason"] for e in refused)


def test_a_loop_silent_past_the_gateway_watchdog_stalls_and_the_gateway_holds_zero(
        can_loop, tmp_path):
    """The loop is stalled for 0.6 s mid-run: it trips STALL on its own at the first
    reading after, and the gateway's watchdog (250 ms) has taken its output to zero."""
    config, loop, gateway, send, cycles, heard, events = can_loop
    executor = loop.executor
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, window_s=(0.0, 3.0), scale=0.5)
    cycles(0.3)
    assert send(Command.LOAD, str(plan))[0]
    heard()
    assert send(Command.ARM)[0] and send(Command.START, json.dumps({"run_id": 1}))[0]
    while executor.k < 200:
        executor.run_once()
    time.sleep(0.6)
    executor.run_once()
    assert executor.state == State.RAMP_DOWN
    assert describe_flags(executor.fault_flags) == ["STALL"]
    while executor.running:
        executor.run_once()
    assert executor.state == State.FAULT
    assert gateway.gateway.statistics()["watchdog_trips"] >= 1
    cycles(0.3)
    assert gateway.gateway.output_m == 0.0
