"""Driver ABC and its lifecycle, backend registry and the sim backend's driver behaviour."""

from __future__ import annotations

import dataclasses
import gc
import tracemalloc
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from nsbc_rt.config import Storey, SystemParams, load_config
from nsbc_rt.drivers.sim.backend import SimPlantDriver
from nsbc_rt.drivers.sim.settings import FrictionConfig, PlantConfig, StoreySpring
from nsbc_rt.errors import DriverError
from nsbc_rt.hardware import registry
from nsbc_rt.hardware.driver import (
    MEAS_SAMPLE,
    MEAS_STATUS,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    MEASUREMENT_SIZE,
    STATUS_STROKE_LIMIT,
    Driver,
    Lifecycle,
)
from nsbc_rt.hardware.registry import available_backends, open_driver, register_backend

PAPER = SystemParams(
    table_mass_kg=315.0, table_damping_Ns_per_m=4780.0, table_stiffness_N_per_m=71060.0,
    delay_s=0.004, sliding_mass_kg=225.0, storeys=(Storey(200.0, 120.0, 43000.0),),
)
PLANT = PlantConfig(springs=(StoreySpring("trilinear", (0.03, 0.15), (0.5, 0.05)),))
QUIET = dataclasses.replace(PLANT, accel_noise_rms_mps2=0.0, disp_noise_rms_m=0.0)
SIM_KWARGS = {"system": PAPER, "plant": PLANT, "sample_rate_hz": 1000.0}
REPO = Path(__file__).resolve().parents[1]
#: a loaded config, for the registry's open_driver(name, config)
CONFIG = load_config(REPO / "configs" / "paper-sim.toml")


def opened(driver: Driver) -> Driver:
    """``driver``, configured (read/write work from here)."""
    driver.configure()
    return driver


class CountingDriver(Driver):
    """A minimal backend: records its lifecycle hooks; ``fail`` makes activate refuse."""

    def __init__(self, sample_rate_hz: float = 1000.0, fail: BaseException | None = None):
        super().__init__(sample_rate_hz)
        self.measurement = np.zeros(MEASUREMENT_SIZE)
        self.calls: list[str] = []
        self.fail = fail

    @classmethod
    def from_config(cls, config, **overrides) -> CountingDriver:
        return cls(config.sample_rate_hz, **overrides)

    def read(self) -> np.ndarray:
        return self.measurement

    def write(self, drive_m: float) -> None:
        self.measurement[MEAS_TABLE_DISP] = drive_m

    def _on_configure(self) -> None:
        self.calls.append("configure")

    def _on_activate(self) -> None:
        self.calls.append("activate")
        if self.fail is not None:
            raise self.fail

    def _on_deactivate(self) -> None:
        self.calls.append("deactivate")

    def _on_close(self) -> None:
        self.calls.append("close")

    @property
    def close_calls(self) -> int:
        return self.calls.count("close")


@pytest.fixture
def no_entry_points(monkeypatch):
    monkeypatch.setattr(metadata, "entry_points", lambda **kw: [])


@pytest.fixture
def clean_registry(monkeypatch):
    monkeypatch.setattr(registry, "_registered", {})
    monkeypatch.setattr(registry, "_registered_settings", {})


def fake_entry_points(*entries: tuple[str, str]):
    group = registry.ENTRY_POINT_GROUP
    eps = [metadata.EntryPoint(name, value, group) for name, value in entries]
    return lambda **kw: eps if kw.get("group") == group else []


# --------------------------------------------------------------------------- the ABC
def test_driver_needs_read_and_write():
    class Incomplete(Driver):
        def read(self) -> np.ndarray:
            return np.zeros(MEASUREMENT_SIZE)

    with pytest.raises(TypeError):
        Incomplete(1000.0)  # type: ignore[abstract]


def test_context_manager_and_idempotent_close():
    with CountingDriver() as driver:
        assert isinstance(driver, CountingDriver) and not driver.closed
        driver.write(0.1)
        assert driver.read()[MEAS_TABLE_DISP] == 0.1
    assert driver.closed and driver.close_calls == 1
    driver.close()
    driver.close()
    assert driver.close_calls == 1
    with pytest.raises(DriverError, match="finalized"):
        driver.read()
    with pytest.raises(DriverError, match="finalized"):
        driver.write(0.0)
    assert "finalized" in repr(driver)


def test_exit_closes_on_error_without_swallowing_it():
    with pytest.raises(ZeroDivisionError), CountingDriver() as driver:
        1 / 0  # noqa: B018
    assert driver.closed


def test_sim_driver_before_configure_and_after_close_raises():
    driver = SimPlantDriver(**SIM_KWARGS)
    assert not driver.hardware_paced
    with pytest.raises(DriverError, match="unconfigured"):
        driver.read()
    with pytest.raises(DriverError, match="unconfigured"):
        driver.write(0.0)
    with driver:
        driver.read()
        driver.write(0.0)
    with pytest.raises(DriverError):
        driver.read()
    with pytest.raises(DriverError):
        driver.write(0.0)
    driver.close()


# --------------------------------------------------------------------------- registry
def test_sim_is_found_without_entry_points(no_entry_points, clean_registry):
    assert available_backends() == ["can", "sim"]
    with open_driver("sim", CONFIG) as driver:
        assert isinstance(driver, SimPlantDriver)
        assert driver.sample_rate_hz == 1000.0 and driver.lifecycle is Lifecycle.INACTIVE
        driver.write(driver.read()[MEAS_TABLE_DISP] * 0.0)   # configured: usable at once


def test_entry_points_are_listed_and_loaded_lazily(monkeypatch, clean_registry):
    monkeypatch.setattr(metadata, "entry_points", fake_entry_points(
        ("sim", "nsbc_rt.drivers.sim.backend:SimPlantDriver"),
        ("sim2", "nsbc_rt.drivers.sim.backend:SimPlantDriver"),
        ("broken", "no_such_module_nsbc:Driver"),
    ))
    assert available_backends() == ["broken", "can", "sim", "sim2"]    # nothing imported for this
    with open_driver("sim2", CONFIG) as driver:
        assert isinstance(driver, SimPlantDriver)
    with pytest.raises(DriverError, match="broken") as info:
        open_driver("broken", CONFIG)
    assert isinstance(info.value.__cause__, ImportError)


def test_installed_entry_point_matches_the_builtin():
    # pyproject.toml declares the same target as the builtin fallback map
    text = (REPO / "pyproject.toml").read_text()
    assert 'sim = "nsbc_rt.drivers.sim.backend:SimPlantDriver"' in text
    assert registry.BUILTIN_BACKENDS["sim"] == "nsbc_rt.drivers.sim.backend:SimPlantDriver"
    assert "sim" in available_backends()     # whether or not the package is installed
    assert 'can = "nsbc_rt.drivers.can.backend:CanDriver"' in text
    assert registry.BUILTIN_BACKENDS["can"] == "nsbc_rt.drivers.can.backend:CanDriver"
    for name in ("sim", "can"):   # and the settings parsers, light modules
        target = registry.BUILTIN_SETTINGS[name]
        assert f'{name} = "{target}"' in text
        assert target == f"nsbc_rt.drivers.{name}.settings:parse_settings"


def test_unknown_backend_lists_the_known_ones(no_entry_points, clean_registry):
    register_backend("counting", CountingDriver)
    with pytest.raises(DriverError, match=r"unknown driver backend 'nope'.*counting, sim"):
        open_driver("nope", CONFIG)


def test_register_backend_class_and_string(no_entry_points, clean_registry):
    register_backend("counting", CountingDriver)
    with open_driver("counting", CONFIG) as driver:
        assert isinstance(driver, CountingDriver) and driver.sample_rate_hz == 1000.0
        assert driver.calls == ["configure"]                  # open_driver configures
    register_backend("sim-alias", "nsbc_rt.drivers.sim.backend:SimPlantDriver")
    with open_driver("sim-alias", CONFIG, record_samples=5) as sim:
        assert isinstance(sim, SimPlantDriver) and sim.record_capacity == 5
    register_backend("missing", "nsbc_rt.drivers.sim.backend:NoSuchClass")
    with pytest.raises(DriverError, match="missing") as info:
        open_driver("missing", CONFIG)
    assert isinstance(info.value.__cause__, AttributeError)
    register_backend("not-a-driver", "numpy:ndarray")
    with pytest.raises(DriverError, match="not a Driver subclass"):
        open_driver("not-a-driver", CONFIG)
    for bad in (42, "no-colon", dict):
        with pytest.raises(DriverError):
            register_backend("bad", bad)  # type: ignore[arg-type]
    with pytest.raises(DriverError):
        register_backend("", CountingDriver)


def test_open_driver_closes_a_driver_whose_configure_fails(no_entry_points, clean_registry):
    made = []

    class Failing(CountingDriver):
        def _on_configure(self) -> None:
            made.append(self)
            raise DriverError("no such device")

    register_backend("failing", Failing)
    with pytest.raises(DriverError, match="no such device"):
        open_driver("failing", CONFIG)
    assert made[0].closed and made[0].close_calls == 0      # nothing acquired, nothing closed


# --------------------------------------------------------------------------- lifecycle
def test_lifecycle_order_is_enforced():
    driver = CountingDriver()
    assert driver.lifecycle is Lifecycle.UNCONFIGURED and not driver.active
    with pytest.raises(DriverError, match="unconfigured"):
        driver.activate()                                     # before configure
    with pytest.raises(DriverError, match="unconfigured"):
        driver.read()
    driver.deactivate()                                       # nothing to deactivate
    driver.configure()
    driver.configure()                                        # idempotent
    assert driver.lifecycle is Lifecycle.INACTIVE and driver.calls == ["configure"]
    driver.write(0.25)
    assert driver.read()[MEAS_TABLE_DISP] == 0.25             # the class's own methods now
    driver.activate()
    assert driver.active and driver.lifecycle is Lifecycle.ACTIVE
    with pytest.raises(DriverError, match="active"):
        driver.activate()                                     # twice
    driver.deactivate()
    driver.deactivate()                                       # idempotent: one hook call
    assert driver.lifecycle is Lifecycle.INACTIVE
    driver.activate()
    driver.close()                                            # deactivates first
    assert driver.calls == ["configure", "activate", "deactivate", "activate", "deactivate",
                            "close"]
    assert driver.lifecycle is Lifecycle.FINALIZED
    for transition in (driver.configure, driver.activate):
        with pytest.raises(DriverError, match="closed|finalized"):
            transition()
    driver.deactivate()
    driver.close()
    assert driver.close_calls == 1


def test_closing_an_unconfigured_driver_releases_nothing():
    driver = CountingDriver()
    driver.close()
    assert driver.closed and driver.calls == []


def test_a_refused_activation_leaves_the_driver_inactive_with_the_reason():
    driver = opened(CountingDriver(fail=DriverError("interlock open: door 2")))
    with pytest.raises(DriverError, match="interlock open: door 2"):
        driver.activate()
    assert driver.lifecycle is Lifecycle.INACTIVE and not driver.active
    assert driver.calls == ["configure", "activate", "deactivate"]  # left commanded to zero
    driver.write(0.0)                                        # still usable
    driver.fail = None
    driver.activate()
    assert driver.active
    driver.close()


def test_a_backend_failure_in_activate_is_a_driver_error_with_its_cause():
    driver = opened(CountingDriver(fail=OSError("amplifier does not answer")))
    with pytest.raises(DriverError, match="activation failed: amplifier does not answer") as info:
        driver.activate()
    assert isinstance(info.value.__cause__, OSError)
    assert driver.lifecycle is Lifecycle.INACTIVE
    driver.close()


def test_deactivate_never_raises():
    class Flaky(CountingDriver):
        def _on_deactivate(self) -> None:
            super()._on_deactivate()
            raise OSError("bus off")

    driver = opened(Flaky())
    driver.activate()
    driver.deactivate()                                       # swallowed by contract
    assert driver.lifecycle is Lifecycle.INACTIVE
    driver.activate()
    driver.close()
    assert driver.calls[-2:] == ["deactivate", "close"] and driver.closed


def test_sim_lifecycle_counts_and_changes_no_number():
    plain, armed = (opened(SimPlantDriver(**SIM_KWARGS, record_samples=400)) for _ in range(2))
    assert armed.statistics() == {"activations": 0, "deactivations": 0}
    drive = 0.02 * np.sin(2 * np.pi * 2.0 * np.arange(400) / 1000.0)
    for k, u in enumerate(drive):
        if k == 100:
            armed.activate()
        if k == 300:
            armed.deactivate()
        for driver in (plain, armed):
            driver.read()
            driver.write(float(u))
    armed.activate()
    armed.close()
    assert armed.statistics() == {"activations": 2, "deactivations": 2}
    a, b = plain.recording(), armed.recording()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# --------------------------------------------------------------------------- sim cycle
def test_cycle_semantics_and_measurement_layout():
    driver = opened(SimPlantDriver(system=PAPER, plant=QUIET, sample_rate_hz=1000.0))
    first = driver.read()
    assert first.dtype == np.float64 and first.shape == (MEASUREMENT_SIZE,)
    np.testing.assert_array_equal(first, 0.0)          # k = 0, at rest, no noise
    assert driver.read() is first                      # the driver's own array
    for k in range(10):
        measurement = driver.read()
        assert measurement is first and measurement[MEAS_SAMPLE] == k
        driver.write(0.01)
    # tau = 4 ms: u[0] reaches the table over [4T, 5T); its sample 4 is the first response
    assert driver.sample_index == 10
    driver.reset()
    assert driver.read()[MEAS_SAMPLE] == 0 and driver.read()[MEAS_TABLE_ACCEL] == 0.0


def test_first_sample_carries_noise():
    driver = opened(SimPlantDriver(**SIM_KWARGS))
    measurement = driver.read()
    assert measurement[MEAS_TABLE_ACCEL] != 0.0 and measurement[MEAS_TABLE_DISP] != 0.0
    assert abs(measurement[MEAS_TABLE_ACCEL]) < 0.2


def test_delay_shows_in_the_measurement():
    driver = opened(SimPlantDriver(system=PAPER, plant=QUIET, sample_rate_hz=1000.0))
    accel = []
    for _ in range(8):
        accel.append(driver.read()[MEAS_TABLE_ACCEL])
        driver.write(0.01)
    assert accel[:4] == [0.0] * 4
    # right limit at 4T: the step of k0 u / (m0 + m1) appears at once (direct feedthrough)
    assert accel[4] == pytest.approx(71060.0 * 0.01 / 540.0, rel=1e-12)


def test_recording_keys_shapes_and_capacity():
    driver = opened(SimPlantDriver(**SIM_KWARGS, record_samples=50))
    for k in range(80):
        driver.read()
        driver.write(1e-3 * k)
    rec = driver.recording()
    expected = {"time_s", "table_accel_true", "table_accel", "table_disp_true", "table_disp",
                "table_vel", "drive", "delayed_drive", "sliding_disp", "sliding_vel",
                "friction_coeff", "slipping", "storey_drift", "storey_shear", "storey_z1",
                "storey_z2", "stroke_hits", "actuator_force", "effective_drive"}
    assert set(rec) == expected
    for key, value in rec.items():
        assert len(value) == 50, key
    assert rec["storey_drift"].shape == (50, 1) and rec["storey_shear"].shape == (50, 1)
    np.testing.assert_allclose(rec["time_s"], np.arange(50) / 1000.0)
    np.testing.assert_allclose(rec["drive"], 1e-3 * np.arange(50))
    assert rec["slipping"].dtype == bool and rec["stroke_hits"].dtype == np.int64
    driver.reset()
    assert len(driver.recording()["time_s"]) == 0


def test_from_config_with_the_paper_config():
    cfg = CONFIG
    with SimPlantDriver.from_config(cfg, record_samples=10) as driver:
        assert driver.sample_rate_hz == cfg.sample_rate_hz
        assert driver.n_storeys == 1
        driver.read()
        driver.write(0.0)
        assert len(driver.recording()["time_s"]) == 1


def test_stroke_end_stop():
    stroke = 0.005
    plant = dataclasses.replace(QUIET, stroke_m=stroke)
    driver = opened(SimPlantDriver(system=PAPER, plant=plant, sample_rate_hz=1000.0,
                                   record_samples=3000))
    flags = []
    t = np.arange(3000) / 1000.0
    for u in 0.02 * np.sin(2 * np.pi * 1.0 * t):
        flags.append(driver.read()[MEAS_STATUS])
        driver.write(u)
    rec = driver.recording()
    disp = rec["table_disp_true"]
    assert np.all(np.abs(disp) <= stroke)
    at_stop = np.abs(disp) == stroke
    assert at_stop.sum() > 100 and (~at_stop).sum() > 100       # hits and leaves again
    flags = np.array(flags)
    assert np.all(flags[at_stop] == STATUS_STROKE_LIMIT)
    assert np.all(flags[np.abs(disp) < 0.9 * stroke] == 0)
    hits = rec["stroke_hits"]
    assert np.all(np.diff(hits) >= 0) and 4 <= hits[-1] <= 8    # ~2 impacts per cycle
    # held at the stop: no outward acceleration reported
    assert np.all(rec["table_accel_true"][at_stop] * disp[at_stop] <= 0.0)


def test_locked_interface_does_not_slip():
    plant = dataclasses.replace(QUIET, friction=FrictionConfig(enabled=False))
    driver = opened(SimPlantDriver(system=PAPER, plant=plant, sample_rate_hz=1000.0,
                                   record_samples=2000))
    for u in 0.05 * np.sin(2 * np.pi * 2.0 * np.arange(2000) / 1000.0):
        driver.read()
        driver.write(u)
    rec = driver.recording()
    assert not rec["slipping"].any()
    assert np.max(np.abs(rec["friction_coeff"])) > 0.22      # the demand exceeds mu_max
    np.testing.assert_array_equal(rec["sliding_disp"], 0.0)


# --------------------------------------------------------------------------- allocation
@pytest.mark.parametrize("record_samples", [0, 3000])
def test_steady_state_read_write_does_not_allocate(record_samples):
    driver = opened(SimPlantDriver(**SIM_KWARGS, record_samples=record_samples))
    drive = 0.03 * np.sin(2 * np.pi * 2.0 * np.arange(2500) / 1000.0)
    drive_values = drive.tolist()       # Python floats, as a controller would pass them
    read, write = driver.read, driver.write
    for u in drive_values[:600]:        # warm-up, past two noise refills
        read()
        write(u)
    gc.collect()
    tracemalloc.start()
    try:
        for u in drive_values[600:900]:     # warm-up under tracing (one-off allocations)
            read()
            write(u)
        before = tracemalloc.take_snapshot()
        for u in drive_values[900:1900]:    # 1000 samples, three noise refills
            read()
            write(u)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__)]
    growth = after.filter_traces(ignore).compare_to(before.filter_traces(ignore), "traceback")
    grown = [stat for stat in growth if stat.count_diff > 0]
    # at most the int object of the sample counter may be replaced by a larger one
    assert sum(stat.count_diff for stat in grown) <= 1, [s.traceback.format() for s in grown]
    numpy_domain = [tracemalloc.DomainFilter(True, np.lib.tracemalloc_domain)]
    numpy_growth = after.filter_traces(numpy_domain).compare_to(
        before.filter_traces(numpy_domain), "traceback")
    assert sum(stat.count_diff for stat in numpy_growth) == 0
