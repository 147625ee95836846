"""Sensor-fault injection of the simulated plant (``[plant.faults]``), driver level.

Each fault is compared with a fault-free twin driver (same plant, same seed,
same drives): outside its window the reading is the twin's, bit for bit; inside
it is what the fault says; the simulated table itself never changes.  The last
tests run the real :class:`~nsbc_rt.service.hardloop.HardLoop` cycle in process
(unpaced, rings in a temporary folder) to show where each fault is caught.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from helpers import run_hard_loop

from nsbc_rt.config import Storey, SystemParams, load_config
from nsbc_rt.drivers.sim.backend import SimPlantDriver
from nsbc_rt.drivers.sim.faults import FaultInjector
from nsbc_rt.drivers.sim.settings import FaultInjection, PlantConfig, StoreySpring
from nsbc_rt.errors import ConfigError
from nsbc_rt.hardware.driver import (
    MEAS_SAMPLE,
    MEAS_STATUS,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    Driver,
)
from nsbc_rt.rt.supervisor import SupervisorLimits

REPO = Path(__file__).resolve().parents[1]
PAPER_CONFIG = REPO / "configs" / "paper-sim.toml"
FS = 1000.0
PAPER = SystemParams(
    table_mass_kg=315.0, table_damping_Ns_per_m=4780.0, table_stiffness_N_per_m=71060.0,
    delay_s=0.004, sliding_mass_kg=225.0, storeys=(Storey(200.0, 120.0, 43000.0),),
)
PLANT = PlantConfig(springs=(StoreySpring("trilinear", (0.03, 0.15), (0.5, 0.05)),))
N = 600
# a drive that moves the table: 2 Hz, 20 mm
DRIVES = 0.02 * np.sin(2 * np.pi * 2.0 * np.arange(N) / FS)


def _driver(kernel: str = "numba", **faults) -> SimPlantDriver:
    plant = dataclasses.replace(PLANT, faults=FaultInjection(**faults))
    driver = SimPlantDriver(system=PAPER, plant=plant, sample_rate_hz=FS, record_samples=N,
                            kernel=kernel)
    driver.configure()
    return driver


def _play(driver: Driver, drives: np.ndarray = DRIVES, start_run_at: int | None = None
          ) -> np.ndarray:
    """Readings (n, 4) of a read -> write loop; ``mark_run_start`` at that sample."""
    readings = np.zeros((drives.size, 4))
    for k, u in enumerate(drives):
        readings[k] = driver.read()
        if k == start_run_at:
            driver.mark_run_start()
        driver.write(u)
    return readings


def _twin_pair(**faults) -> tuple[np.ndarray, np.ndarray, SimPlantDriver, SimPlantDriver]:
    clean, faulty = _driver(), _driver(time_base="driver", **faults)
    return _play(clean), _play(faulty), clean, faulty


# --------------------------------------------------------------------------- configuration
def test_no_faults_by_default_and_nothing_added_per_sample():
    driver = SimPlantDriver(system=PAPER, plant=PLANT, sample_rate_hz=FS)
    driver.configure()
    assert not PLANT.faults.enabled and driver.faults is None
    assert driver.read() is driver.plant.measurement   # the plant's own array, no copy
    paper = load_config(PAPER_CONFIG)
    assert paper.plant.faults == FaultInjection()


def _config_with(tmp_path: Path, table: str) -> Path:
    path = tmp_path / "faults.toml"
    path.write_text(PAPER_CONFIG.read_text() + "\n[plant.faults]\n" + table + "\n")
    return path


def test_faults_table_loads_with_units_and_defaults(tmp_path):
    config = load_config(_config_with(tmp_path, """
time_base = "driver"
stuck_at_s = 2.5
stuck_channel = "accel"
nan_at_s = 3.0
nan_duration_s = 0.25
timeout_at_s = 4
spike_at_s = 5.0
spike_samples = 3
spike_accel_mps2 = 80.0
"""))
    faults = config.plant.faults
    assert faults.enabled
    assert faults == FaultInjection(
        time_base="driver", stuck_at_s=2.5, stuck_channel="accel", nan_at_s=3.0,
        nan_duration_s=0.25, timeout_at_s=4.0, spike_at_s=5.0, spike_samples=3,
        spike_accel_mps2=80.0)
    assert faults.stuck_duration_s == math.inf and faults.timeout_duration_s == math.inf
    assert faults.spike_disp_m == 0.0


@pytest.mark.parametrize("table,key,what", [
    ("stuk_at_s = 1.0", "stuk_at_s", "not a known key"),
    ("stuck_at_s = -1.0", "stuck_at_s", ">= 0"),
    ("nan_at_s = nan", "nan_at_s", "finite"),
    ("nan_at_s = 1.0\nnan_duration_s = 0.0", "nan_duration_s", "> 0"),
    ("timeout_at_s = '1'", "timeout_at_s", "must be a number"),
    ("stuck_at_s = 1.0\nstuck_channel = 'velocity'", "stuck_channel", "one of both, accel, disp"),
    ("time_base = 'wall'", "time_base", "one of run, driver"),
    ("timeout_duration_s = 1.0", "timeout_duration_s", "no effect without timeout_at_s"),
    ("nan_channel = 'disp'", "nan_channel", "no effect without nan_at_s"),
    ("spike_accel_mps2 = 60.0", "spike_accel_mps2", "no effect without spike_at_s"),
    ("spike_at_s = 1.0", "spike_at_s", "non-zero spike_accel_mps2 or spike_disp_m"),
    ("spike_at_s = 1.0\nspike_disp_m = 1.0\nspike_samples = 0", "spike_samples", ">= 1"),
    ("spike_at_s = 1.0\nspike_accel_mps2 = inf", "spike_accel_mps2", "finite"),
])
def test_bad_fault_keys_name_key_and_file(tmp_path, table, key, what):
    path = _config_with(tmp_path, table)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert str(path) in message and f"[plant.faults.{key}]" in message, message
    assert what in message, message


# --------------------------------------------------------------------------- each fault
def test_stuck_sensor_freezes_both_readings_but_keeps_counting():
    clean, faulty, clean_driver, faulty_driver = _twin_pair(stuck_at_s=0.2,
                                                            stuck_duration_s=0.1)
    np.testing.assert_array_equal(faulty[:200], clean[:200])
    for channel in (MEAS_TABLE_ACCEL, MEAS_TABLE_DISP):
        np.testing.assert_array_equal(faulty[200:300, channel], clean[200, channel])
        assert np.ptp(clean[200:300, channel]) > 0   # the table did move meanwhile
    np.testing.assert_array_equal(faulty[:, MEAS_SAMPLE], np.arange(N))  # new readings
    np.testing.assert_array_equal(faulty[300:], clean[300:])           # and it recovers
    # the table itself is untouched; the recording shows what read() returned
    true_clean, true_faulty = clean_driver.recording(), faulty_driver.recording()
    np.testing.assert_array_equal(true_faulty["table_accel_true"], true_clean["table_accel_true"])
    np.testing.assert_array_equal(true_faulty["table_accel"], faulty[:, MEAS_TABLE_ACCEL])


def test_stuck_accelerometer_only():
    clean, faulty, _, _ = _twin_pair(stuck_at_s=0.1, stuck_channel="accel")
    np.testing.assert_array_equal(faulty[100:, MEAS_TABLE_ACCEL], clean[100, MEAS_TABLE_ACCEL])
    np.testing.assert_array_equal(faulty[:, MEAS_TABLE_DISP], clean[:, MEAS_TABLE_DISP])


@pytest.mark.parametrize("channel,nan_columns", [("both", [0, 1]), ("accel", [0]),
                                                  ("disp", [1])])
def test_nan_readings_over_their_window(channel, nan_columns):
    clean, faulty, _, _ = _twin_pair(nan_at_s=0.25, nan_duration_s=0.05, nan_channel=channel)
    window = slice(250, 300)
    others = [c for c in range(4) if c not in nan_columns]
    assert np.all(np.isnan(faulty[window][:, nan_columns]))
    np.testing.assert_array_equal(faulty[window][:, others], clean[window][:, others])
    np.testing.assert_array_equal(faulty[:250], clean[:250])
    np.testing.assert_array_equal(faulty[300:], clean[300:])


def test_timeout_repeats_the_last_measurement_counter_included():
    clean, faulty, _, _ = _twin_pair(timeout_at_s=0.3, timeout_duration_s=0.02)
    np.testing.assert_array_equal(faulty[:300], clean[:300])
    np.testing.assert_array_equal(faulty[300:320], np.tile(clean[299], (20, 1)))
    assert faulty[319, MEAS_SAMPLE] == 299                 # no new reading for 20 samples
    np.testing.assert_array_equal(faulty[320:], clean[320:])


def test_spike_offsets_the_readings_for_its_samples():
    clean, faulty, _, _ = _twin_pair(spike_at_s=0.4, spike_samples=3, spike_accel_mps2=80.0,
                                     spike_disp_m=-0.6)
    offset = np.zeros_like(clean)
    offset[400:403, MEAS_TABLE_ACCEL] = 80.0
    offset[400:403, MEAS_TABLE_DISP] = -0.6
    np.testing.assert_array_equal(faulty, clean + offset)
    assert faulty[401, MEAS_TABLE_ACCEL] >= 50.0 and faulty[401, MEAS_TABLE_DISP] <= -0.5


def test_overlapping_faults_timeout_first_then_stuck_nan_spike():
    clean, faulty, _, _ = _twin_pair(stuck_at_s=0.1, stuck_channel="accel", nan_at_s=0.2,
                                     nan_channel="disp", spike_at_s=0.3, spike_samples=10,
                                     spike_accel_mps2=5.0, timeout_at_s=0.305,
                                     timeout_duration_s=0.002)
    held = clean[100, MEAS_TABLE_ACCEL]
    row = faulty[303]                                     # stuck + NaN + spike
    assert row[MEAS_TABLE_ACCEL] == held + 5.0 and math.isnan(row[MEAS_TABLE_DISP])
    np.testing.assert_array_equal(faulty[305:307], np.tile(faulty[304], (2, 1)))
    assert faulty[307, MEAS_SAMPLE] == 307 and faulty[307, MEAS_TABLE_ACCEL] == held + 5.0
    assert faulty[310, MEAS_TABLE_ACCEL] == held                   # the spike is over
    np.testing.assert_array_equal(faulty[:, MEAS_STATUS], clean[:, MEAS_STATUS])


# --------------------------------------------------------------------------- time bases
def test_run_time_base_counts_from_mark_run_start_and_rearms_every_run():
    driver = _driver(nan_at_s=0.05, nan_duration_s=0.01)      # time_base = "run"
    before = _play(driver, DRIVES[:200])
    assert np.all(np.isfinite(before))                         # nothing before a run
    first = _play(driver, DRIVES[:200], start_run_at=30)       # run starts at driver 230
    bad = np.flatnonzero(np.isnan(first[:, MEAS_TABLE_ACCEL]))
    np.testing.assert_array_equal(bad, np.arange(80, 90))      # run samples 50..59
    assert driver.faults.run_start_sample == 230
    second = _play(driver, DRIVES[:200], start_run_at=100)     # re-armed by the next run
    np.testing.assert_array_equal(np.flatnonzero(np.isnan(second[:, MEAS_TABLE_ACCEL])),
                                  np.arange(150, 160))
    driver.reset()                                             # disarmed again
    assert np.all(np.isfinite(_play(driver, DRIVES[:200])))


def test_a_fault_at_run_time_zero_acts_from_run_sample_one():
    driver = _driver(timeout_at_s=0.0, timeout_duration_s=0.005)
    readings = _play(driver, DRIVES[:40], start_run_at=10)
    counter = readings[:, MEAS_SAMPLE]
    np.testing.assert_array_equal(counter[10:17], [10, 10, 10, 10, 10, 10, 16])


def test_driver_time_base_counts_from_sample_zero_and_reset():
    driver = _driver(time_base="driver", spike_at_s=0.0, spike_accel_mps2=1.0)
    assert driver.read()[MEAS_TABLE_ACCEL] >= 0.9              # sample 0 itself
    driver.mark_run_start()                                    # ignored by this time base
    assert driver.faults.schedule()["spike"] == (0.0, 1.0)
    _play(driver, DRIVES[:5])
    driver.reset()
    assert driver.read()[MEAS_TABLE_ACCEL] >= 0.9


def test_schedule_rounds_to_whole_samples_and_a_duration_lasts_at_least_one():
    injector = FaultInjector(FaultInjection(time_base="run", stuck_at_s=0.0104,
                                            stuck_duration_s=1e-5, nan_at_s=1.0), FS)
    injector.mark_run_start(1000)
    schedule = injector.schedule()
    assert schedule["stuck"] == (1010.0, 1011.0)
    assert schedule["nan"] == (2000.0, math.inf)
    assert schedule["timeout"] == (math.inf, math.inf)


def test_the_python_kernel_matches_numba():
    faults = {"stuck_at_s": 0.1, "stuck_duration_s": 0.05, "nan_at_s": 0.2,
              "nan_duration_s": 0.01, "timeout_at_s": 0.3, "timeout_duration_s": 0.03,
              "spike_at_s": 0.4, "spike_accel_mps2": 60.0}
    compiled = _play(_driver("numba", **faults), start_run_at=0)
    reference = _play(_driver("python", **faults), start_run_at=0)
    np.testing.assert_array_equal(compiled, reference)


def test_no_allocation_per_sample_with_faults_on():
    driver = _driver(stuck_at_s=0.5, stuck_duration_s=0.3, nan_at_s=1.0, nan_duration_s=0.2,
                     timeout_at_s=1.4, timeout_duration_s=0.1, spike_at_s=1.7, spike_samples=50,
                     spike_accel_mps2=1.0)
    drives = (0.01 * np.sin(np.arange(2400) * 0.01)).tolist()
    read, write = driver.read, driver.write
    driver.mark_run_start()
    for u in drives[:300]:
        read()
        write(u)
    gc.collect()
    tracemalloc.start()
    try:
        for u in drives[300:500]:
            read()
            write(u)
        before = tracemalloc.take_snapshot()
        for u in drives[500:2400]:      # through every fault window
            read()
            write(u)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__)]
    growth = after.filter_traces(ignore).compare_to(before.filter_traces(ignore), "traceback")
    assert sum(s.count_diff for s in growth if s.count_diff > 0) <= 1
    numpy_domain = [tracemalloc.DomainFilter(True, np.lib.tracemalloc_domain)]
    numpy_growth = after.filter_traces(numpy_domain).compare_to(
        before.filter_traces(numpy_domain), "traceback")
    assert sum(stat.count_diff for stat in numpy_growth) == 0


def test_base_driver_hook_is_a_no_op():
    class Bare(Driver):
        def read(self):
            return np.zeros(4)

        def write(self, drive_m):
            pass

    assert Bare(1000.0).mark_run_start() is None


# --------------------------------------------------------------------------- in the hard loop
def _hard_loop_run(tmp_path: Path, faults: dict, scale: float = 1.0, model: str = "LM1",
                   samples_before: int = 50) -> tuple[dict, list[dict]]:
    """A short synthetic run in an in-process HardLoop with these faults injected."""
    config = load_config(PAPER_CONFIG)
    config = dataclasses.replace(config, plant=dataclasses.replace(
        config.plant, faults=FaultInjection(**faults)))
    return run_hard_loop(tmp_path, config, model=model, scale=scale,
                         samples_before=samples_before)


def _fault_event(events: list[dict]) -> dict:
    faults = [e for e in events if e["type"] == "fault"]
    assert len(faults) == 1, events
    return faults[0]


@pytest.mark.parametrize("faults,flag,trip_sample", [
    ({"nan_at_s": 1.5}, "SENSOR_NAN", 1500),
    ({"timeout_at_s": 1.5}, "SENSOR_TIMEOUT", 1509),          # 10 samples without a reading
    ({"spike_at_s": 1.5, "spike_accel_mps2": 80.0}, "SENSOR_RANGE", 1500),
    ({"spike_at_s": 1.5, "spike_disp_m": 0.6}, "SENSOR_RANGE", 1500),
])
def test_hard_loop_catches_sensor_faults_at_the_planned_run_sample(tmp_path, faults, flag,
                                                                   trip_sample):
    rows, events = _hard_loop_run(tmp_path, faults)
    event = _fault_event(events)
    assert flag in event["faults"] and event["trip_sample"] == trip_sample, event
    assert rows["fault_flags"][trip_sample] != 0
    assert np.count_nonzero(rows["fault_flags"][:trip_sample]) == 0
    # the final state change comes before run_end, so a run's log holds it
    assert events[-2]["type"] == "state" and events[-2]["state"] == "FAULT"
    assert events[-1]["type"] == "run_end" and events[-1]["final_state"] == "FAULT"
    assert rows["drive"][-1] == 0.0 and np.all(np.isfinite(rows["drive"]))


def test_hard_loop_catches_a_stuck_accelerometer(tmp_path):
    """A stuck accelerometer that keeps counting is finite and in range: the
    supervisor sees it as bit-identical readings while the drive moves."""
    rows, events = _hard_loop_run(tmp_path, {"stuck_at_s": 1.5, "stuck_channel": "accel"})
    event = _fault_event(events)
    stuck = rows["table_accel"][1500]
    np.testing.assert_array_equal(rows["table_accel"][1500:event["trip_sample"] + 1], stuck)
    assert "SENSOR_STUCK" in event["faults"], event
    stuck_samples = SupervisorLimits().sensor_stuck_samples
    assert 1500 + stuck_samples - 1 <= event["trip_sample"] <= 1500 + stuck_samples + 5, event
