"""The compiled RUNNING cycle (nsbc_rt.rt.compiled_cycle) against the Python cycle.

Reference: the hard loop's Python cycle (``HardLoop.cycle``, itself tested
against plain-Python kernels in test_cycle.py) on the same plan and plant.
The compiled cycle runs the very same kernels in the same order, so every
field of every ring row must agree bit for bit (except the compute time),
and the events must be the same, at the same samples: through a whole run,
a supervisor fault, and a command that arrives mid-run.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import run_hard_loop

from nsbc_rt.config import load_config
from nsbc_rt.drivers.sim.layout import NOISE_ROWS
from nsbc_rt.drivers.sim.settings import FaultInjection
from nsbc_rt.hardware.registry import open_driver
from nsbc_rt.rt import compiled_cycle as cc
from nsbc_rt.rt import cycle

REPO = Path(__file__).resolve().parents[1]
PAPER_CONFIG = REPO / "configs" / "paper-sim.toml"
_EVENT_KEYS = ("type", "sample", "state", "faults", "reason", "flags")


def _both(tmp_path: Path, config, **kwargs) -> tuple:
    (tmp_path / "python").mkdir()
    (tmp_path / "compiled").mkdir()
    plain = run_hard_loop(tmp_path / "python", config, **kwargs)
    compiled = run_hard_loop(tmp_path / "compiled", config, compiled=True, **kwargs)
    return plain, compiled


def _assert_same(plain: tuple, compiled: tuple) -> None:
    (rows_p, events_p), (rows_c, events_c) = plain, compiled
    assert rows_p.keys() == rows_c.keys()
    assert rows_p["sample"].size == rows_c["sample"].size
    for name in rows_p:
        if name in ("compute_us", "cycle_start_s"):  # wall-clock facts, not the run
            continue
        np.testing.assert_array_equal(rows_c[name], rows_p[name], err_msg=name)
    assert ([{k: e.get(k) for k in _EVENT_KEYS} for e in events_c]
            == [{k: e.get(k) for k in _EVENT_KEYS} for e in events_p])


def test_whole_run_matches_the_python_cycle_bit_for_bit(tmp_path):
    config = load_config(PAPER_CONFIG)
    plain, compiled = _both(tmp_path, config, scale=0.8)
    _assert_same(plain, compiled)
    rows, events = compiled
    assert rows["sample"].size > 4000
    assert [e["type"] for e in events].count("run_end") == 1
    assert np.count_nonzero(rows["fault_flags"]) == 0
    # the chunk calls the very kernels the Python cycle calls, with the same types
    assert len(cycle.running_step.signatures) == 1
    assert len(cycle.finish_sample.signatures) == 1


def test_a_supervisor_fault_is_handed_back_at_the_same_sample(tmp_path):
    config = load_config(PAPER_CONFIG)
    config = dataclasses.replace(config, safety=dataclasses.replace(config.safety,
                                                                    drive_stroke_m=0.02))
    plain, compiled = _both(tmp_path, config, scale=0.8)
    _assert_same(plain, compiled)
    faults = [e for e in compiled[1] if e["type"] == "fault"]
    assert len(faults) == 1 and "DRIVE_STROKE" in faults[0]["faults"], faults
    assert np.max(np.abs(compiled[0]["drive"])) <= 0.02 + 1e-12


def test_a_command_mid_run_is_handled_by_the_next_cycle(tmp_path):
    config = load_config(PAPER_CONFIG)
    plain, compiled = _both(tmp_path, config, scale=0.8, stop_at_sample=1234)
    _assert_same(plain, compiled)
    ramp = [e for e in compiled[1] if e["type"] == "state" and e["state"] == "RAMP_DOWN"]
    assert len(ramp) == 1 and ramp[0]["reason"] == "stop", ramp


def test_sim_driver_offers_compiled_io_only_when_write_is_the_kernel():
    config = load_config(PAPER_CONFIG)
    with open_driver("sim", config) as driver:
        io = driver.compiled_io()
        assert io is not None and io.measurement is driver.read()
        assert io.sample() == 0 and 0 < io.budget()
    faulty = dataclasses.replace(config.plant, faults=FaultInjection(nan_at_s=1.0))
    with open_driver("sim", config, plant=faulty) as driver:
        assert driver.compiled_io() is None
    with open_driver("sim", config, kernel="python") as driver:
        assert driver.compiled_io() is None


def test_compiled_advance_equals_write(tmp_path):
    """The kernel plus commit does what ``write`` does, across a noise refill."""
    config = load_config(PAPER_CONFIG)
    with open_driver("sim", config) as plain, open_driver("sim", config) as fast:
        io = fast.compiled_io()
        n = io.budget()
        drives = 0.01 * np.sin(2 * np.pi * 1.5 * np.arange(n) / config.sample_rate_hz)
        for k, drive in enumerate(drives):
            np.testing.assert_array_equal(plain.read(), fast.read())
            plain.write(float(drive))
            cc.call_io(io, io.sample() + k, float(drive))
        io.commit(n, float(drives[-1]))
        np.testing.assert_array_equal(plain.read(), fast.read())
        assert fast.plant.sample_index == plain.plant.sample_index
        # the next sample refills the noise: budget() does that first, then the
        # kernel may go on for a whole block
        assert io.budget() == NOISE_ROWS
        for k in range(3):
            plain.write(0.002 * k)
            cc.call_io(io, io.sample() + k, 0.002 * k)
        io.commit(3, 0.004)
        np.testing.assert_array_equal(plain.read(), fast.read())
        plain.write(0.0)  # and write goes on from there without refilling twice
        fast.write(0.0)
        np.testing.assert_array_equal(plain.read(), fast.read())


def test_compiled_clock_is_time_monotonic_ns():
    ts = np.zeros(2, dtype=np.int64)
    cc.monotonic_ns(ts)  # compiled or loaded
    before = time.monotonic_ns()
    now = cc.monotonic_ns(ts)
    after = time.monotonic_ns()
    assert before <= now <= after


@pytest.mark.parametrize("rate", [2000.0, 5000.0])
def test_whole_run_matches_at_other_rates(tmp_path, rate):
    text = PAPER_CONFIG.read_text().replace("sample_rate_hz = 1000.0",
                                            f"sample_rate_hz = {rate}")
    assert f"sample_rate_hz = {rate}" in text
    path = tmp_path / "rate.toml"
    path.write_text(text)
    config = load_config(path)
    plain, compiled = _both(tmp_path, config, scale=0.5)
    _assert_same(plain, compiled)


def test_an_offline_run_is_the_same_compiled_or_not_recording_included():
    """run_offline's compiled stretches against its Python cycle: rows and the plant's
    recording (written by the compiled kernel as ``write`` writes it) bit for bit."""
    from nsbc_rt.control.design import design_from_config
    from nsbc_rt.records.prepare import prepare_reference
    from nsbc_rt.records.synthetic import synthetic_record
    from nsbc_rt.rt.controller import NsbcController
    from nsbc_rt.rt.offline import run_offline

    config = load_config(PAPER_CONFIG)
    ref = prepare_reference(synthetic_record(), config.sample_rate_hz, 0.8, config.reference)
    reference = np.vstack([ref.accel_mps2, ref.vel_mps, ref.disp_m])
    design = design_from_config(config, "nsbc", "LM1")
    fast, plain = (run_offline(config, NsbcController(design), reference, compiled=compiled)
                   for compiled in (True, False))
    assert fast.rows.keys() == plain.rows.keys() and fast.rows["sample"].size > 10_000
    for name in fast.rows:
        if name not in ("compute_us", "cycle_start_s"):
            np.testing.assert_array_equal(fast.rows[name], plain.rows[name], err_msg=name)
    assert fast.plant.keys() == plain.plant.keys()
    for name in fast.plant:
        np.testing.assert_array_equal(fast.plant[name], plain.plant[name], err_msg=name)
    assert fast.plant["drive"].size == fast.rows["drive"].size
    np.testing.assert_array_equal(fast.plant["drive"], fast.rows["drive"])
