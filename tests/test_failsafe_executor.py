"""Fail-safe behaviour of the executor, in process: stop and abort in every state and
ahead of any command, the abort ramp, no catch-up after a stall, and the log fault.

References: the state machine of nsbc_rt.rt.states (stop and abort accepted
everywhere), the ramp law of nsbc_rt.rt.ramp (per-sample bounds v T and a T^2),
the pacer's re-anchoring of nsbc_rt.rt.loop.  The same behaviour through the
real daemon, with real signals, is tests/test_failsafe_daemon.py.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from helpers import write_plan
from test_executor import PAPER, _events, hard_loop

from nsbc_rt.config import load_config
from nsbc_rt.drivers.sim.backend import SimPlantDriver
from nsbc_rt.hardware.driver import MEAS_STATUS, STATUS_GATEWAY_FAULT, Lifecycle
from nsbc_rt.rt.executor import Pacing
from nsbc_rt.rt.limits import describe_flags
from nsbc_rt.rt.ring import FIELD_INDEX
from nsbc_rt.rt.states import Command, State


def _config(**safety):
    config = load_config(PAPER)
    return dataclasses.replace(config, safety=dataclasses.replace(config.safety, **safety))


def _to_running(send, plan, cycles_after_start: int, loop) -> None:
    for command in (Command.LOAD, Command.ARM, Command.START):
        ok, reply = send(command, str(plan) if command == Command.LOAD else "")
        assert ok, reply
    while loop.executor.k < cycles_after_start:   # a compiled stretch runs many samples
        loop.executor.run_once()
    assert loop.executor.state == State.RUNNING


def _ramp_drives(loop) -> np.ndarray:
    drives = []
    while loop.executor.running:
        loop.executor.run_once()
        drives.append(loop.executor.last_drive)
    return np.array(drives)


@pytest.mark.parametrize("command", [Command.STOP, Command.ABORT])
def test_stop_and_abort_are_accepted_in_every_state_and_never_leave_the_table_armed(
        tmp_path, command):
    config = load_config(PAPER)
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, window_s=(5.0, 7.0), scale=0.5)
    with hard_loop(tmp_path, config) as (loop, send, cycles, _):
        executor, driver = loop.executor, loop.executor.driver
        assert send(command) == (True, "at rest (IDLE)") and executor.state == State.IDLE
        assert send(Command.LOAD, str(plan))[0]
        assert send(command)[0] and executor.state == State.LOADED
        assert send(Command.ARM)[0] and driver.lifecycle is Lifecycle.ACTIVE
        assert send(command) == (True, "disarmed")
        assert executor.state == State.LOADED and driver.lifecycle is Lifecycle.INACTIVE
        ok, reply = send(Command.START)                 # refused until armed again
        assert not ok and "ARMED" in reply and executor.state == State.LOADED
        assert send(Command.ARM)[0] and send(Command.START)[0]
        while executor.k < 500:                         # into the record, the table moving
            executor.run_once()
        ok, reply = send(command)
        assert ok and reply.startswith("ramping down") and executor.state == State.RAMP_DOWN
        assert executor.ramp.aborting is (command == Command.ABORT)
        assert send(command)[0] and executor.state == State.RAMP_DOWN
        cycles()
        assert executor.state == State.IDLE and driver.lifecycle is Lifecycle.INACTIVE


def test_the_priority_channel_is_served_before_a_start_waiting_in_the_mailbox(tmp_path):
    config = load_config(PAPER)
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, window_s=(0.0, 1.0))
    with hard_loop(tmp_path, config) as (loop, send, _, events):
        executor, control = loop.executor, loop.control
        assert send(Command.LOAD, str(plan))[0] and send(Command.ARM)[0]
        control.post(Command.START)               # both arrive before the same cycle
        seq = control.request_halt(abort=True)
        executor.run_once()
        assert control.halt_served(seq, abort=True)
        assert control.answer() == (False, "cannot start in LOADED: a run starts only from "
                                           "ARMED")
        assert executor.state == State.LOADED and executor.driver.lifecycle is Lifecycle.INACTIVE
        kinds = [e["type"] for e in _events(events)]
        assert "run_start" not in kinds and kinds.index("halt") < kinds.index("refused")


def test_abort_ramps_with_its_own_faster_bounds_and_switches_a_stop_in_progress(tmp_path):
    config = load_config(PAPER)
    safety = config.safety
    assert safety.abort_accel_mps2 > safety.ramp_accel_mps2
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, window_s=(5.0, 25.0), scale=0.3)
    fs = config.sample_rate_hz
    lengths = {}
    for command in (Command.STOP, Command.ABORT):
        (tmp_path / command.name).mkdir()
        with hard_loop(tmp_path / command.name, config) as (loop, send, _, _):
            _to_running(send, plan, int(3.0 * fs), loop)
            start, before = loop.executor.last_drive, loop.executor.prev_drive
            assert abs(start) > 0.01, start
            assert send(command)[0]          # this cycle writes the ramp's first drive
            drives = np.concatenate([[before, start, loop.executor.last_drive],
                                     _ramp_drives(loop)])
            step = np.diff(drives)[1:]
            v_max = (safety.abort_velocity_mps if command == Command.ABORT
                     else safety.ramp_velocity_mps)
            a_max = (safety.abort_accel_mps2 if command == Command.ABORT
                     else safety.ramp_accel_mps2)
            assert drives[-1] == 0.0
            # the ramp law's bounds per sample (rt/ramp.py): after braking the run's
            # own velocity, |step| <= v T; always |step change| <= a T^2
            assert np.max(np.abs(np.diff(step))) <= a_max / fs ** 2 * (1 + 1e-9)
            lengths[command] = drives.size
            assert np.max(np.abs(step[-drives.size // 2:])) <= v_max / fs * (1 + 1e-9)
    assert lengths[Command.ABORT] < lengths[Command.STOP]
    # a stop's ramp in progress switches to the abort bounds
    (tmp_path / "switch").mkdir()
    with hard_loop(tmp_path / "switch", config) as (loop, send, _, _):
        _to_running(send, plan, int(3.0 * fs), loop)
        assert send(Command.STOP)[0] and not loop.executor.ramp.aborting
        assert send(Command.ABORT)[1] == "ramping down, now with the abort limits"
        assert loop.executor.ramp.aborting
        switched = 2 + _ramp_drives(loop).size
    assert switched < lengths[Command.STOP]


def test_a_stall_trips_stall_at_once_and_the_ramp_holds_against_wall_time(tmp_path):
    config = _config(max_late_periods=20)
    fs = config.sample_rate_hz
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, window_s=(5.0, 25.0), scale=0.3)
    with hard_loop(tmp_path, config) as (loop, send, _, events):
        executor = loop.executor
        _to_running(send, plan, int(2.0 * fs), loop)
        executor.pacing = Pacing.REALTIME
        executor.start_clock()
        for _ in range(200):
            executor.run_once()
        assert executor.state == State.RUNNING, executor.fault_flags
        held = executor.last_drive
        first_after = executor.samples.write_count
        time.sleep(0.3)                          # the process is stalled for 300 periods
        executor.run_once()
        assert executor.state == State.RAMP_DOWN and executor.fault_flags & (1 << 9)
        while executor.running:
            executor.run_once()
        assert executor.state == State.FAULT
        rows = executor.samples.read(first_after)[0]
        faults = [e for e in _events(events) if e["type"] == "fault"]
        assert faults[-1]["faults"] == ["STALL"] and faults[-1]["late_ms"] > 250.0
    starts = rows[:, FIELD_INDEX["cycle_start_s"]]
    drives = rows[:, FIELD_INDEX["drive"]]
    # the stalled cycle is the ramp's first sample: from the held drive, at rest
    assert abs(drives[0] - held) <= config.safety.ramp_accel_mps2 / fs ** 2 * (1 + 1e-9)
    gaps = np.diff(starts)
    assert gaps.min() >= 0.5 / fs                # never two samples within half a period
    velocity = np.abs(np.diff(drives)) / gaps
    assert velocity.max() <= config.safety.ramp_velocity_mps * (1 + 1e-6)


@pytest.mark.parametrize("action", ["stop", "continue"])
def test_a_log_fault_latches_log_fault_and_applies_the_configured_action(tmp_path, action):
    config = _config(on_log_fault=action)
    fs = config.sample_rate_hz
    plan = tmp_path / "plan.npz"
    n = write_plan(plan, config, window_s=(5.0, 10.0), scale=0.5)
    with hard_loop(tmp_path, config) as (loop, send, cycles, events):
        executor = loop.executor
        _to_running(send, plan, int(1.0 * fs), loop)
        loop.control.set("log_fault", 28)        # ENOSPC, as the logger reports it
        executor.run_once()
        assert executor.fault_flags & (1 << 10)
        expected = State.RAMP_DOWN if action == "stop" else State.RUNNING
        assert executor.state == expected
        cycles()
        assert executor.state == State.FAULT
        assert (executor.k == n) is (action == "continue")
        fault = [e for e in _events(events) if e["type"] == "fault"][-1]
        assert fault["faults"] == ["LOG_FAULT"] and fault["errno"] == 28
        assert fault["action"] == action


class GatewayFaultDriver(SimPlantDriver):
    """The simulated plant whose readings report a gateway fault from sample 1500 on."""

    def read(self):
        measurement = super().read()
        if self.sample_index >= 1500:
            measurement[MEAS_STATUS] = float(STATUS_GATEWAY_FAULT)
        return measurement


def test_a_driver_that_reports_its_table_not_following_trips_driver_fault(tmp_path):
    config = load_config(PAPER)
    config = dataclasses.replace(config, realtime=dataclasses.replace(config.realtime,
                                                                      compiled_cycle=False))
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, window_s=(5.0, 25.0), scale=0.3)
    with hard_loop(tmp_path, config, GatewayFaultDriver) as (loop, send, cycles, events):
        _to_running(send, plan, 10, loop)
        cycles()
        executor = loop.executor
        assert executor.state == State.FAULT and describe_flags(executor.fault_flags) == [
            "DRIVER_FAULT"]
        fault = [e for e in _events(events) if e["type"] == "fault"][-1]
        assert fault["driver_status"] == STATUS_GATEWAY_FAULT
        assert executor.k < 1500
