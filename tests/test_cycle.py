"""The fused per-sample kernels of nsbc_rt.rt.cycle and the loop's pre-warm.

References: each kernel against its plain-Python reference (same arithmetic,
same order); the whole HardLoop with the compiled kernels against the same
loop with the references; and the loop with the pre-warm against the loop
without it (it must change nothing, bit for bit).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import run_hard_loop

from nsbc_rt.config import load_config
from nsbc_rt.control.design import design_from_config
from nsbc_rt.hardware.registry import open_driver
from nsbc_rt.rt import control_block as cb
from nsbc_rt.rt import cycle
from nsbc_rt.rt.controller import NsbcController
from nsbc_rt.rt.ring import H_WRITE_COUNT, N_FIELDS
from nsbc_rt.rt.supervisor import Supervisor

REPO = Path(__file__).resolve().parents[1]
PAPER_CONFIG = REPO / "configs" / "paper-sim.toml"


def _arrays(config, kernel: str) -> tuple:
    controller = NsbcController(design_from_config(config, "nsbc", "LM1"), kernel=kernel)
    supervisor = Supervisor(config.safety, config.sample_rate_hz, kernel=kernel)
    return (controller.sos, controller.zi, controller.sections, controller.gains,
            controller.drive_history, controller.history_pos, controller.out,
            supervisor.state, supervisor.limits_array)


def test_running_step_equals_its_reference():
    config = load_config(PAPER_CONFIG)
    rng = np.random.default_rng(7)
    n = 600
    reference = np.ascontiguousarray(rng.normal(0.0, [[2.0], [0.1], [0.01]], (3, n)))
    accel = rng.normal(0.0, 2.0, n)
    disp = rng.normal(0.0, 0.01, n)
    accel[400] = np.nan  # a sensor fault: both must flag it the same way
    compiled, plain = _arrays(config, "numba"), _arrays(config, "python")
    row_c, row_p = np.zeros(N_FIELDS), np.zeros(N_FIELDS)
    flags_seen = 0
    for k in range(n):
        new_reading = k % 97 != 0
        overrun = k % 50 == 0
        drive_c, flags_c = cycle.running_step(*compiled, reference, k, accel[k], disp[k],
                                              new_reading, int(overrun), row_c)
        drive_p, flags_p = cycle.running_step_reference(*plain, reference, k, accel[k],
                                                        disp[k], new_reading, int(overrun),
                                                        row_p)
        assert flags_c == flags_p
        flags_seen |= flags_c
        # tolerance: the compiled and reference controller agree to 1e-12 (test_controller)
        np.testing.assert_allclose(drive_c, drive_p, rtol=0, atol=1e-12, equal_nan=True)
        np.testing.assert_allclose(row_c, row_p, rtol=0, atol=1e-12, equal_nan=True)
    assert flags_seen != 0  # the NaN was caught


def test_finish_sample_equals_its_reference_and_publishes_after_the_row():
    rng = np.random.default_rng(3)
    inputs = rng.normal(size=(12, N_FIELDS))
    capacity = 5
    results = []
    for finish in (cycle.finish_sample, cycle.finish_sample_reference):
        rows = np.zeros((capacity, N_FIELDS))
        header = np.zeros(16, dtype=np.int64)
        words = cb.scratch_words()
        row = np.zeros(N_FIELDS)
        counts = []
        for k in range(12):  # wraps the ring twice
            row[:] = inputs[k]
            counts.append(finish(rows, header, row, words, 1000.0, 3, 0.5 * k, 0.01 * k,
                                 -0.02 * k, 1500 * k, k // 3, k // 4, k + 1))
        results.append((rows.copy(), header.copy(), words.copy(), counts))
        assert counts == list(range(12))
        assert header[H_WRITE_COUNT] == 12
        assert words[0]["heartbeat"] == 12 and words[0]["sample"] == 12
        assert rows[11 % capacity, 0] == 11 and rows[11 % capacity, 1] == pytest.approx(0.011)
    for compiled, plain in zip(results[0][:3], results[1][:3], strict=True):
        np.testing.assert_array_equal(compiled, plain)


def test_hard_loop_with_compiled_kernels_matches_the_references(tmp_path):
    config = load_config(PAPER_CONFIG)
    (tmp_path / "numba").mkdir()
    (tmp_path / "python").mkdir()
    compiled, events_c = run_hard_loop(tmp_path / "numba", config, scale=0.8)
    plain, events_p = run_hard_loop(tmp_path / "python", config, scale=0.8, kernel="python")
    assert [e["type"] for e in events_c] == [e["type"] for e in events_p]
    assert compiled["sample"].size == plain["sample"].size > 4000
    for name in ("drive", "u_r", "u_sigma", "sigma", "model_accel", "table_accel",
                 "fault_flags", "state"):
        np.testing.assert_allclose(compiled[name], plain[name], rtol=0, atol=1e-9,
                                   err_msg=name)
    # the loop compiled each kernel exactly once: no type drift between warm-up and run
    assert len(cycle.running_step.signatures) == 1
    assert len(cycle.finish_sample.signatures) == 1


def test_prewarm_changes_nothing(tmp_path):
    config = load_config(PAPER_CONFIG)
    (tmp_path / "plain").mkdir()
    (tmp_path / "warm").mkdir()
    plain, events_plain = run_hard_loop(tmp_path / "plain", config, scale=0.8)
    warm, events_warm = run_hard_loop(tmp_path / "warm", config, scale=0.8, prewarm=True)
    assert plain.keys() == warm.keys()
    for name in plain:
        if name in ("compute_us", "cycle_start_s"):  # wall-clock facts, not the run
            continue
        np.testing.assert_array_equal(plain[name], warm[name], err_msg=name)
    assert [e["type"] for e in events_plain] == [e["type"] for e in events_warm]


def test_sim_driver_prewarm_leaves_the_plant_untouched():
    config = load_config(PAPER_CONFIG)
    with open_driver("sim", config) as plain, open_driver("sim", config) as warm:
        for k in range(300):
            drive = 0.01 * np.sin(2 * np.pi * 2.0 * k / config.sample_rate_hz)
            warm.prewarm()
            warm.prewarm()
            np.testing.assert_array_equal(plain.read(), warm.read())
            plain.write(drive)
            warm.write(drive)
        np.testing.assert_array_equal(plain.plant.state, warm.plant.state)
