"""The one executor: the driver lifecycle through the hard loop's commands, the
supervisor in offline runs, and plans checked before a kernel sees them.

References: the state machine of nsbc_rt.rt.states and the driver lifecycle of
nsbc_rt.hardware.driver (ros2_control's hardware components); the ramp-down law
of nsbc_rt.rt.ramp (tested on its own in test_ramp.py) for the offline ramp.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import write_plan
from hypothesis import given, settings
from hypothesis import strategies as st

from nsbc_rt.config import load_config
from nsbc_rt.control.design import design_from_config
from nsbc_rt.drivers.sim.backend import SimPlantDriver
from nsbc_rt.errors import DriverError
from nsbc_rt.hardware.driver import Lifecycle
from nsbc_rt.records import read_record
from nsbc_rt.records.capability import check_capability, table_limits
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.records.synthetic import synthetic_record
from nsbc_rt.rt import control_block as cb
from nsbc_rt.rt.controller import pack_design
from nsbc_rt.rt.executor import Pacing
from nsbc_rt.rt.plan import PlanError, load_plan, save_plan, validate_packed
from nsbc_rt.rt.ramp import RampDown
from nsbc_rt.rt.ring import EventRing, SampleRing
from nsbc_rt.rt.states import Command, State
from nsbc_rt.service.hardloop import HardLoop
from nsbc_rt.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "configs" / "paper-sim.toml"
KOBE = "kobe1995_jma_ns.AT2"


class RefusingDriver(SimPlantDriver):
    """The simulated plant behind an amplifier that is never ready."""

    def _on_activate(self) -> None:
        raise DriverError("amplifier not ready: interlock chain open")


@contextlib.contextmanager
def hard_loop(tmp_path: Path, config, driver_class=SimPlantDriver):
    """An in-process HardLoop on ``driver_class``, unpaced; yields (loop, send, cycles)."""
    samples = SampleRing(tmp_path / "samples", 20_000, create=True)
    events = EventRing(tmp_path / "events", 512, create=True)
    control = cb.ControlBlock(tmp_path / "control", create=True)
    driver = driver_class.from_config(config)
    try:
        with driver:
            loop = HardLoop(config, driver, samples, events, control)
            loop.executor.pacing = Pacing.NONE

            def send(code: Command, argument: str = "") -> tuple[bool, str]:
                control.post(code, argument)
                loop.executor.run_once()
                return control.answer()

            def cycles(until_rest: bool = True) -> None:
                while loop.executor.running:
                    loop.executor.run_once()

            yield loop, send, cycles, events
    finally:
        control.close()
        samples.close()
        events.close()


def _events(events: EventRing) -> list[dict]:
    return [json.loads(m) for m in events.read(0)[0]]


# --------------------------------------------------------------------------- lifecycle
def test_arm_activates_and_disarm_unload_shutdown_deactivate_the_sim_driver(tmp_path):
    config = load_config(PAPER)
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, window_s=(0.0, 1.0))
    with hard_loop(tmp_path, config) as (loop, send, _, _):
        driver = loop.executor.driver
        assert driver.lifecycle is Lifecycle.INACTIVE        # configured, not armed
        assert send(Command.LOAD, str(plan))[0] and driver.lifecycle is Lifecycle.INACTIVE
        assert send(Command.ARM)[0] and driver.lifecycle is Lifecycle.ACTIVE
        assert send(Command.DISARM)[0] and driver.lifecycle is Lifecycle.INACTIVE
        assert send(Command.ARM)[0] and send(Command.UNLOAD)[0]
        assert driver.lifecycle is Lifecycle.INACTIVE and loop.executor.state == State.IDLE
        assert send(Command.LOAD, str(plan))[0] and send(Command.ARM)[0]
        assert send(Command.SHUTDOWN)[0]
        assert driver.lifecycle is Lifecycle.INACTIVE and loop.shutdown
        stats = driver.statistics()
        assert stats["activations"] == 3 and stats["deactivations"] == 3


def test_a_run_deactivates_only_once_the_ramp_rests(tmp_path):
    config = load_config(PAPER)
    plan = tmp_path / "plan.npz"
    n = write_plan(plan, config, window_s=(0.0, 1.0))
    with hard_loop(tmp_path, config) as (loop, send, _, _):
        executor, driver = loop.executor, loop.executor.driver
        for command in (Command.LOAD, Command.ARM, Command.START):
            assert send(command, str(plan) if command == Command.LOAD else "")[0]
        seen = set()
        while executor.running:
            seen.add((executor.state, driver.lifecycle))
            executor.run_once()
        assert (State.RUNNING, Lifecycle.ACTIVE) in seen
        assert (State.RAMP_DOWN, Lifecycle.ACTIVE) in seen          # ramping: still enabled
        assert not any(life is Lifecycle.INACTIVE for _, life in seen)
        assert executor.state == State.IDLE and executor.k == n
        assert driver.lifecycle is Lifecycle.INACTIVE and executor.last_drive == 0.0


def test_a_fault_deactivates_after_its_ramp_and_the_table_rests_in_fault(tmp_path):
    config = load_config(PAPER)
    config = dataclasses.replace(config, safety=dataclasses.replace(config.safety,
                                                                    drive_stroke_m=0.01))
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, scale=0.8)
    with hard_loop(tmp_path, config) as (loop, send, cycles, events):
        for command in (Command.LOAD, Command.ARM, Command.START):
            assert send(command, str(plan) if command == Command.LOAD else "")[0]
        cycles()
        assert loop.executor.state == State.FAULT
        assert loop.executor.driver.lifecycle is Lifecycle.INACTIVE
        run_end = [e for e in _events(events) if e["type"] == "run_end"][-1]
        assert "DRIVE_STROKE" in run_end["faults"] and not run_end["completed"]
        # start is refused until the fault is cleared and the table armed again
        assert not send(Command.START)[0]
        assert send(Command.CLEAR)[0] and loop.executor.state == State.IDLE


def test_a_driver_that_refuses_to_activate_refuses_the_arm_with_its_reason(tmp_path):
    config = load_config(PAPER)
    plan = tmp_path / "plan.npz"
    write_plan(plan, config, window_s=(0.0, 1.0))
    with hard_loop(tmp_path, config, RefusingDriver) as (loop, send, _, events):
        assert send(Command.LOAD, str(plan))[0]
        ok, reply = send(Command.ARM)
        assert not ok and "interlock chain open" in reply
        assert loop.executor.state == State.LOADED
        assert loop.executor.driver.lifecycle is Lifecycle.INACTIVE
        refused = [e for e in _events(events) if e["type"] == "refused"]
        assert refused and "interlock chain open" in refused[-1]["reason"]
        ok, reply = send(Command.START)                  # not armed: nothing moves
        assert not ok and loop.executor.last_drive == 0.0


# --------------------------------------------------------------------------- offline supervisor
def test_simulate_trips_divergence_offline_and_ramps_down_like_the_daemon(record_path):
    """LM1 on the experiment table diverges (paper Fig. 15); the executor's ramp follows."""
    config = load_config(REPO / "configs" / "paper-experiment.toml")
    reference = prepare_reference(read_record(record_path(KOBE)), config.sample_rate_hz, 0.1,
                                  config.reference)
    result = simulate(config, reference, "nsbc", "LM1")
    assert "DIVERGENCE" in result.faults and not result.completed
    drive = result.parts["drive"]
    trip = int(np.flatnonzero(result.state != int(State.RUNNING))[0]) - 1
    assert result.state[trip] == int(State.RUNNING) and drive[-1] == 0.0
    # from the trip sample on the drive is the ramp from the last two written drives
    ramp = RampDown(config.safety, config.sample_rate_hz)
    ramp.start_from_drives(drive[trip - 1], drive[trip - 2])
    expected = np.array([ramp.step() for _ in range(drive.size - trip)])
    np.testing.assert_array_equal(drive[trip:], expected)
    assert result.summary()["faults"] == result.faults


def _velocity_limited(config, reference):
    """``config`` with a drive velocity limit between the reference's peak and the drive's."""
    healthy = simulate(config, reference, "nsbc", "LM1")
    assert healthy.completed and not healthy.faults
    fs = config.sample_rate_hz
    running = healthy.state == int(State.RUNNING)
    drive_peak = float(np.max(np.abs(np.diff(healthy.parts["drive"][running]))) * fs)
    reference_peak = float(np.max(np.abs(reference.vel_mps)))
    limit = 0.5 * (drive_peak + reference_peak)
    assert reference_peak < limit < drive_peak
    safety = dataclasses.replace(config.safety, drive_velocity_mps=limit)
    return dataclasses.replace(config, safety=safety), limit


def test_a_velocity_limit_the_record_check_passes_trips_offline():
    config = load_config(PAPER)
    reference = prepare_reference(synthetic_record(), config.sample_rate_hz, 0.8,
                                  config.reference)
    limited, _ = _velocity_limited(config, reference)
    capability = check_capability(reference.accel_mps2, reference.vel_mps, reference.disp_m,
                                  table_limits(limited), 0.8)
    assert capability.fits                                    # the record check lets it by
    result = simulate(limited, reference, "nsbc", "LM1")
    assert "DRIVE_VELOCITY" in result.faults and not result.completed
    assert result.summary()["completed"] is False


# --------------------------------------------------------------------------- plans
def _packed(config) -> dict:
    return pack_design(design_from_config(config, "nsbc", "LM1"))


@pytest.mark.parametrize("name,change,message", [
    ("sos", lambda p: p["sos"][:, :5], "sos must have shape"),
    ("sos", lambda p: np.vstack([p["sos"], [[1, 0, 0, 2.0, 0, 0]]]), "a0 = 2.0"),
    ("sos", lambda p: np.where(np.arange(6) == 0, np.nan, p["sos"]), "finite"),
    ("sections", lambda p: np.array([0, 2, 1, 99, 0, 0, 0, 0]), "outside"),
    ("sections", lambda p: p["sections"][:6], "8 integers"),
    ("sections", lambda p: p["sections"].astype(float), "8 integers"),
    ("gains", lambda p: p["gains"][:2], "gains must be 3"),
    ("delay_samples", lambda p: np.array(0), "between 1"),
    ("delay_samples", lambda p: np.array([4, 4]), "one integer"),
])
def test_a_bad_design_is_refused_naming_the_array(name, change, message):
    packed = _packed(load_config(PAPER))
    packed[name] = change(packed)
    with pytest.raises(PlanError, match=message) as error:
        validate_packed(packed, "run-7.plan.npz")
    assert str(error.value).startswith(f"run-7.plan.npz: {name}")


def test_overlapping_or_empty_section_ranges_are_refused():
    packed = _packed(load_config(PAPER))
    sections = packed["sections"].copy()
    sections[2] = sections[0]                     # the model overlaps the feedforward
    with pytest.raises(PlanError, match="overlaps"):
        validate_packed({**packed, "sections": sections})
    sections = packed["sections"].copy()
    sections[3] = sections[2]                     # no model sections at all
    with pytest.raises(PlanError, match="model range is empty"):
        validate_packed({**packed, "sections": sections})


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(-3, 12), min_size=8, max_size=8))
def test_a_validated_plan_never_indexes_outside_its_sections(sections):
    packed = _packed(load_config(PAPER))
    packed["sections"] = np.array(sections, dtype=np.int64)
    try:
        validate_packed(packed)
    except PlanError:
        return
    n = packed["sos"].shape[0]
    pairs = list(zip(sections[::2], sections[1::2], strict=True))
    assert all(0 <= lo <= hi <= n for lo, hi in pairs)
    assert pairs[1][1] > pairs[1][0] and pairs[2][1] > pairs[2][0]


def test_plan_files_round_trip_and_bad_ones_are_refused_at_load(tmp_path):
    config = load_config(PAPER)
    good = tmp_path / "good.npz"
    n = write_plan(good, config, window_s=(0.0, 1.0))
    plan = load_plan(good)
    assert plan.n_samples == n and plan.reference.shape == (3, n)
    with pytest.raises(PlanError, match="reference_vel must hold finite"):
        accel = plan.reference[0]
        save_plan(tmp_path / "nan.npz", plan.packed, accel, np.full(n, np.nan), accel)
    with np.load(good) as data:
        arrays = dict(data)
    arrays["reference_disp"] = arrays["reference_disp"][:-1]
    np.savez(tmp_path / "short.npz", **arrays)
    with pytest.raises(PlanError, match="one length"):
        load_plan(tmp_path / "short.npz")
    del arrays["gains"]
    np.savez(tmp_path / "missing.npz", **arrays)
    with pytest.raises(PlanError, match="gains is missing"):
        load_plan(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(PlanError, match="not a readable plan"):
        load_plan(tmp_path / "junk.npz")


def test_the_hard_loop_refuses_a_bad_plan_and_stays_idle(tmp_path):
    config = load_config(PAPER)
    good = tmp_path / "good.npz"
    write_plan(good, config, window_s=(0.0, 1.0))
    with np.load(good) as data:
        arrays = dict(data)
    arrays["sos"] = arrays["sos"][:, :5]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with hard_loop(tmp_path, config) as (loop, send, _, events):
        ok, reply = send(Command.LOAD, str(bad))
        assert not ok and f"{bad}: sos must have shape" in reply
        assert loop.executor.state == State.IDLE and loop.executor.controller is None
        assert send(Command.LOAD, str(good))[0]
