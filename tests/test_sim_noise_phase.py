"""The simulated plant's sensor noise follows the run's sample index, not the plant's.

The daemon's hard loop cycles the plant at rest, with zero drive, while IDLE or
ARMED, for as many samples as the operator (or a busy machine) takes before
START.  At the run start (``SimPlantDriver.mark_run_start``) the noise restarts
(``Plant.restart_noise``), so from the run's sample 1 on the run sees the same
noise sample by sample however long the plant idled: with the numba kernel,
the plain-Python reference and the compiled I/O alike.  The reading of the
run's sample 0 was delivered before the start and keeps the idle noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nsbc_rt.config import load_config
from nsbc_rt.drivers.sim.backend import SimPlantDriver
from nsbc_rt.drivers.sim.layout import NOISE_ROWS, R_TABLE_ACCEL_TRUE, R_TABLE_DISP_TRUE
from nsbc_rt.drivers.sim.plant import Plant
from nsbc_rt.hardware.driver import MEAS_SAMPLE, MEAS_TABLE_ACCEL, MEAS_TABLE_DISP
from nsbc_rt.rt import compiled_cycle as cc

REPO = Path(__file__).resolve().parents[1]
PAPER_CONFIG = REPO / "configs" / "paper-sim.toml"
#: idle samples before the run start: different, neither a multiple of NOISE_ROWS,
#: nor their difference
IDLE = (300, 1337)
#: every column of the reading but the sample counter (absolute: it differs by the idle)
MEASURED = [i for i in range(4) if i != MEAS_SAMPLE]


def _config():
    config = load_config(PAPER_CONFIG)
    assert config.plant.accel_noise_rms_mps2 > 0 and config.plant.disp_noise_rms_m > 0
    return config


def _drive(n: int, fs: float) -> np.ndarray:
    """A 2 Hz sine ramped up to 40 mm [m]: the sliding mass slips."""
    t = np.arange(n) / fs
    return 0.04 * np.minimum(1.0, t / 0.5) * np.sin(2 * np.pi * 2.0 * t)


def _driver(config, kernel: str = "numba", record: int = 0) -> SimPlantDriver:
    driver = SimPlantDriver.from_config(config, kernel=kernel, record_samples=record)
    driver.configure()
    return driver


def _idle(driver: SimPlantDriver, samples: int) -> None:
    for _ in range(samples):
        driver.read()
        driver.write(0.0)


def _readings(driver: SimPlantDriver, drive: np.ndarray, mark: bool = True) -> np.ndarray:
    """The run's readings (n + 1, 4): sample 0, then one per drive, ``mark_run_start``
    between the first read and its write (sample 0 taken after it, as the executor does)."""
    rows = np.empty((drive.size + 1, 4))
    rows[0] = driver.read()
    if mark:
        driver.mark_run_start()
        rows[0] = driver.read()
    for k, u in enumerate(drive):
        driver.write(float(u))
        rows[k + 1] = driver.read()
    return rows


@pytest.mark.parametrize(("kernel", "samples"), [("numba", 3000), ("python", 800)])
def test_idle_before_the_run_does_not_change_the_run(kernel, samples):
    config = _config()
    drive = _drive(samples, config.sample_rate_hz)
    runs = []
    for idle in IDLE:
        driver = _driver(config, kernel)
        _idle(driver, idle)
        state = driver.plant.state[:driver.plant.n_state]
        np.testing.assert_array_equal(state, 0.0)        # at rest: the same state
        runs.append(_readings(driver, drive))
        assert driver.plant.noise_origin == idle
    first, second = runs
    # every reading of the run, sample 0 included (delivered anew at the run's start)
    np.testing.assert_array_equal(first[:, MEASURED], second[:, MEASURED])
    np.testing.assert_array_equal(second[:, MEAS_SAMPLE] - first[:, MEAS_SAMPLE],
                                  IDLE[1] - IDLE[0])
    # and it is the run of a plant that starts at its sample 0, as run_offline's does
    fresh = _readings(_driver(config, kernel), drive)
    np.testing.assert_array_equal(first[:, MEASURED], fresh[:, MEASURED])
    # without the restart the idle length shows in the noise
    unmarked = []
    for idle in IDLE:
        driver = _driver(config, kernel)
        _idle(driver, idle)
        unmarked.append(_readings(driver, drive[:NOISE_ROWS], mark=False))
    assert np.all(unmarked[0][1:, MEAS_TABLE_ACCEL] != unmarked[1][1:, MEAS_TABLE_ACCEL])


@pytest.mark.parametrize("kernel", ["numba", "python"])
def test_restart_noise_gives_the_noise_of_a_reset_plant(kernel):
    """Noise (reading minus true value) after a restart at sample 777 against a plant
    reset at 0, over four noise blocks and under a drive; then reset() as before."""
    config = _config()
    n = 4 * NOISE_ROWS + 10

    def noise(plant: Plant, count: int, drive: float) -> np.ndarray:
        rows = np.empty((count, 2))
        for k in range(count):
            plant.advance(drive * np.sin(0.01 * k))
            rows[k] = (plant.measurement[MEAS_TABLE_ACCEL] - plant.report[R_TABLE_ACCEL_TRUE],
                       plant.measurement[MEAS_TABLE_DISP] - plant.report[R_TABLE_DISP_TRUE])
        return rows

    fs = config.sample_rate_hz
    reference = noise(Plant(config.system, config.plant, fs, kernel=kernel), n, 0.0)
    plant = Plant(config.system, config.plant, fs, kernel=kernel)
    noise(plant, 777, 0.01)                                    # not at rest: any state
    plant.restart_noise()
    assert plant.noise_origin == plant.sample_index == 777
    after = noise(plant, n, 0.02)
    # equal but for the round-off of (true + noise) - true on the other true values
    np.testing.assert_allclose(after[:, 0], reference[:, 0], rtol=0, atol=1e-12)  # [m/s^2]
    np.testing.assert_allclose(after[:, 1], reference[:, 1], rtol=0, atol=1e-15)  # [m]
    assert np.std(after[:, 0]) == pytest.approx(config.plant.accel_noise_rms_mps2, rel=0.1)
    plant.reset()                                              # reset: origin 0 again
    assert plant.noise_origin == 0
    np.testing.assert_array_equal(noise(plant, n, 0.0), reference)


def test_a_restart_at_sample_0_after_reset_changes_nothing():
    """run_offline starts its run at the driver's sample 0: its runs are as before."""
    config = _config()
    drive = _drive(2 * NOISE_ROWS + 50, config.sample_rate_hz)
    plain, marked = _driver(config), _driver(config)
    np.testing.assert_array_equal(_readings(plain, drive, mark=False),
                                  _readings(marked, drive, mark=True))
    np.testing.assert_array_equal(plain.plant.state, marked.plant.state)


def test_compiled_io_follows_the_noise_origin():
    """The compiled I/O in budget()-sized stretches after an idle of 300 samples, against
    ``write`` after an idle of 1337: the same readings and recording from the run's sample
    1 on, across several noise refills."""
    config = _config()
    samples = 5 * NOISE_ROWS + 77
    drive = _drive(samples, config.sample_rate_hz)
    plain = _driver(config, record=IDLE[1] + samples + 1)
    fast = _driver(config, record=IDLE[0] + samples + 1)
    _idle(plain, IDLE[1])
    _idle(fast, IDLE[0])
    expected = _readings(plain, drive)
    fast.read()
    fast.mark_run_start()
    io = fast.compiled_io()
    assert io is not None
    assert io.budget() == NOISE_ROWS - 1                       # the refill is due at 256
    done = 0
    while done < samples:
        n = min(io.budget(), samples - done)
        assert n > 0
        start = io.sample()
        for k in range(n):
            cc.call_io(io, start + k, float(drive[done + k]))
        io.commit(n, float(drive[done + n - 1]))
        done += n
        np.testing.assert_array_equal(fast.read()[MEASURED], expected[done, MEASURED])
    fast_rec, plain_rec = fast.recording(), plain.recording()
    for key in ("table_accel", "table_disp", "table_accel_true", "drive", "sliding_vel"):
        np.testing.assert_array_equal(fast_rec[key][IDLE[0] + 1:],
                                      plain_rec[key][IDLE[1] + 1:], err_msg=key)
