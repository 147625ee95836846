"""The safety supervisor: each fault at its boundary, the divergence detector on
synthetic, physically unstable and healthy runs, numba against the reference."""

from __future__ import annotations

import dataclasses
import gc
import json
import math
import tracemalloc

import numpy as np
import pytest

from nsbc_rt.config import load_config, parse_config
from nsbc_rt.config.safety import SupervisorLimits, limits_from_mapping
from nsbc_rt.control.design import design_from_config
from nsbc_rt.control.stability import analyse
from nsbc_rt.errors import ConfigError
from nsbc_rt.records import read_record
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.rt.controller import NsbcController
from nsbc_rt.rt.offline import run_offline
from nsbc_rt.rt.supervisor import (
    FAULT_DIVERGENCE,
    FAULT_DRIVE_ACCEL,
    FAULT_DRIVE_MASK,
    FAULT_DRIVE_STROKE,
    FAULT_DRIVE_VELOCITY,
    FAULT_NAMES,
    FAULT_OVERRUN,
    FAULT_SENSOR_NAN,
    FAULT_SENSOR_RANGE,
    FAULT_SENSOR_STUCK,
    FAULT_SENSOR_TIMEOUT,
    L_ACC_STEP,
    L_VEL_STEP,
    RAMP_FATAL_MASK,
    S_PREV1,
    S_PREV2,
    S_SIGMA_POWER,
    S_TRIP_SAMPLE,
    STATE_SIZE,
    Supervisor,
    describe_flags,
    limits_array,
    supervise,
    supervise_reference,
)
from nsbc_rt.simulate import simulate

CONFIG = "configs/paper-sim.toml"
KOBE = "kobe1995_jma_ns.AT2"
FS = 1000.0
#: no drive or sensor limit can trip: only the divergence detector (and NaN) remains
DIVERGENCE_ONLY = SupervisorLimits(drive_stroke_m=1e9, drive_velocity_mps=1e9,
                                   drive_accel_mps2=1e9, accel_range_mps2=1e9,
                                   disp_range_m=1e9, sensor_stuck_samples=10**9)
#: nothing can trip, and the end-of-reference ramp lands at once: the loop as it would
#: run without a supervisor
UNSUPERVISED = dataclasses.replace(DIVERGENCE_ONLY, divergence_enabled=False,
                                   ramp_velocity_mps=1e9, ramp_accel_mps2=1e9)
#: the defaults without the stuck-sensor check (these signals feed a constant accel)
NO_STUCK = SupervisorLimits(sensor_stuck_samples=10**9)


def _supervisor(**changes) -> Supervisor:
    return Supervisor(dataclasses.replace(SupervisorLimits(), **changes), FS)


def _check(sup: Supervisor, accel=0.0, disp=0.0, drive=0.0, sigma=0.0, ref=0.0, new=True,
           overrun=0) -> int:
    return sup.check(accel, disp, drive, sigma, ref, new, overrun)


# ------------------------------------------------------------------ [safety] validation
def test_limits_defaults_and_values():
    assert limits_from_mapping({}, "f.toml") == SupervisorLimits()
    limits = limits_from_mapping({"drive_stroke_m": 0.3, "sensor_timeout_samples": 4,
                                  "divergence_enabled": False}, "f.toml")
    assert (limits.drive_stroke_m, limits.sensor_timeout_samples) == (0.3, 4)
    assert limits.divergence_enabled is False
    assert isinstance(limits_from_mapping({"drive_stroke_m": 1}, "f.toml").drive_stroke_m,
                      float)


@pytest.mark.parametrize("table,key,message", [
    ({"drive_strok_m": 0.3}, "safety.drive_strok_m", "not a known key"),
    ({"drive_stroke_m": 0.0}, "safety.drive_stroke_m", "> 0"),
    ({"drive_velocity_mps": -1.0}, "safety.drive_velocity_mps", "> 0"),
    ({"accel_range_mps2": math.inf}, "safety.accel_range_mps2", "finite"),
    ({"disp_range_m": math.nan}, "safety.disp_range_m", "finite"),
    ({"drive_accel_mps2": "1000"}, "safety.drive_accel_mps2", "must be a number"),
    ({"drive_accel_mps2": True}, "safety.drive_accel_mps2", "must be a number"),
    ({"sensor_timeout_samples": 2.5}, "safety.sensor_timeout_samples", "integer"),
    ({"max_consecutive_overruns": 0}, "safety.max_consecutive_overruns", ">= 1"),
    ({"growth_windows": True}, "safety.growth_windows", "integer"),
    ({"divergence_enabled": 1}, "safety.divergence_enabled", "true or false"),
    ({"growth_factor": 1.0}, "safety.growth_factor", "> 1"),
    ({"ramp_velocity_mps": 4.0}, "safety.ramp_velocity_mps", "drive_velocity_mps"),
    ({"ramp_accel_mps2": 2000.0}, "safety.ramp_accel_mps2", "drive_accel_mps2"),
])
def test_limits_errors_name_the_key_and_the_file(table, key, message):
    with pytest.raises(ConfigError, match=message) as info:
        limits_from_mapping(table, "rig.toml")
    assert info.value.key == key and info.value.file == "rig.toml"
    assert f"rig.toml: [{key}]" in str(info.value)


def test_limits_must_be_a_table():
    with pytest.raises(ConfigError, match="must be a table") as info:
        limits_from_mapping([1, 2], "rig.toml")
    assert info.value.key == "safety"


def test_safety_table_through_the_config_loader(tmp_path):
    import tomllib

    data = tomllib.loads(open(CONFIG, "rb").read().decode())
    data["safety"] = {"drive_stroke_m": 0.4}
    assert parse_config(data, "x.toml").safety.drive_stroke_m == 0.4
    data["safety"] = {"drive_stroke_mm": 400}
    with pytest.raises(ConfigError, match=r"x\.toml: \[safety\.drive_stroke_mm\]"):
        parse_config(data, "x.toml")


def test_describe_flags():
    assert describe_flags(0) == []
    assert describe_flags(FAULT_DIVERGENCE | FAULT_DRIVE_STROKE) == ["DRIVE_STROKE",
                                                                    "DIVERGENCE"]
    assert describe_flags((1 << len(FAULT_NAMES)) - 1) == list(FAULT_NAMES)
    assert RAMP_FATAL_MASK & FAULT_DRIVE_MASK == 0 and not RAMP_FATAL_MASK & FAULT_DIVERGENCE


# ------------------------------------------------------------------ each fault at its boundary
def test_drive_stroke_boundary_and_non_finite():
    limit = SupervisorLimits().drive_stroke_m
    free = dict(drive_velocity_mps=1e9, drive_accel_mps2=1e9, divergence_enabled=False)
    def held_at(value: float) -> Supervisor:  # the command already rests at ``value``
        sup = _supervisor(**free)
        sup.state[S_PREV1] = sup.state[S_PREV2] = value
        return sup

    for value in (limit, -limit, 0.0):
        assert _check(held_at(value), drive=value) == 0
    for value in (np.nextafter(limit, 1.0), -np.nextafter(limit, 1.0), 1.0):
        assert _check(held_at(value), drive=value) == FAULT_DRIVE_STROKE
    for value in (math.nan, math.inf, -math.inf):   # a non-finite command fails all three
        assert _check(_supervisor(), drive=value) & FAULT_DRIVE_MASK == FAULT_DRIVE_MASK


def test_drive_stroke_counts_the_ramps_stopping_distance():
    """Moving outward at 1 m/s from 0.44 m, the ramp (50 m/s^2) needs 10 mm + one
    sample to stop: 0.451 m > 0.45 m trips; the same speed inward does not."""
    free = dict(drive_velocity_mps=1e9, drive_accel_mps2=1e9, divergence_enabled=False)
    step = 1.0 / FS  # 1 m/s
    for start, drive, expected in ((0.44 - step, 0.44, FAULT_DRIVE_STROKE),
                                   (0.44 + step, 0.44, 0),
                                   (0.40 - step, 0.40, 0)):
        sup = _supervisor(**free)
        sup.state[S_PREV1] = sup.state[S_PREV2] = start
        assert _check(sup, drive=drive) == expected, (start, drive)


def test_stuck_accelerometer_while_the_drive_moves():
    limits = dataclasses.replace(DIVERGENCE_ONLY, sensor_stuck_samples=5)
    sup = Supervisor(limits, FS)
    flags = [_check(sup, accel=0.25, drive=1e-4 * k) for k in range(1, 8)]
    # the first reading is new; then 5 identical ones while the drive moves trip
    assert flags[:5] == [0] * 5 and flags[5] & FAULT_SENSOR_STUCK
    quiet = Supervisor(limits, FS)  # the same value with the drive at rest: no fault
    assert all(_check(quiet, accel=0.25, drive=0.0) == 0 for _ in range(20))
    noisy = Supervisor(limits, FS)
    rng = np.random.default_rng(1)
    assert all(_check(noisy, accel=float(rng.normal()), drive=1e-4 * k) == 0
               for k in range(200))


def _exact(sup: Supervisor, index: int, value: float) -> Supervisor:
    """Set one per-sample limit to a power of two, so the test arithmetic is exact."""
    sup.limits_array[index] = value
    return sup


def test_drive_velocity_boundary():
    free = dict(drive_accel_mps2=1e9, divergence_enabled=False)
    sup = _supervisor(**free)
    step = sup.limits_array[L_VEL_STEP]           # 3 m/s * 1 ms, as configured
    assert _check(sup, drive=step) == 0           # from rest: |du| = limit exactly
    sup = _supervisor(**free)
    assert _check(sup, drive=np.nextafter(step, 1.0)) == FAULT_DRIVE_VELOCITY
    exact = 2.0 ** -9
    sup = _exact(_supervisor(**free), L_VEL_STEP, exact)
    for drive in (exact, 0.0, -exact, -2 * exact, -exact, 0.0):
        assert _check(sup, drive=drive) == 0
    assert _check(sup, drive=3 * exact) == FAULT_DRIVE_VELOCITY
    sup = _supervisor(**free)
    _check(sup, drive=0.2)                         # first call: a jump from rest
    assert _check(sup, drive=0.2 + 0.999 * step) == 0
    assert _check(sup, drive=0.2 + 0.999 * step - 1.001 * step) == FAULT_DRIVE_VELOCITY


def test_drive_accel_boundary():
    sup = _supervisor(divergence_enabled=False)
    astep = sup.limits_array[L_ACC_STEP]          # 1000 m/s^2 * 1 ms^2, as configured
    assert _check(sup, drive=astep) == 0          # from rest: second difference = limit
    sup = _supervisor(divergence_enabled=False)
    assert _check(sup, drive=np.nextafter(astep, 1.0)) == FAULT_DRIVE_ACCEL
    astep = 2.0 ** -12
    sup = _exact(_supervisor(divergence_enabled=False), L_ACC_STEP, astep)
    for drive in (astep, 3 * astep, 5 * astep, 6 * astep, 6 * astep, 5 * astep):
        assert _check(sup, drive=drive) == 0      # |second difference| <= A throughout
    assert _check(sup, drive=6 * astep) == FAULT_DRIVE_ACCEL   # step -A to +A: 2 A


@pytest.mark.parametrize("n", [1, 3, 10])
def test_sensor_timeout_counts_consecutive_samples_without_a_reading(n):
    sup = _supervisor(sensor_timeout_samples=n)
    for _ in range(3):                           # a new reading resets the count each time
        for _ in range(n - 1):
            assert _check(sup, new=False) == 0
        assert _check(sup, new=True) == 0
    for _ in range(n - 1):
        assert _check(sup, new=False) == 0
    assert _check(sup, new=False) == FAULT_SENSOR_TIMEOUT       # the n-th in a row
    assert _check(sup, new=False) == FAULT_SENSOR_TIMEOUT
    assert _check(sup, new=True) == 0
    assert sup.trip_info()["samples_without_reading"] == n


@pytest.mark.parametrize("accel,disp", [(math.nan, 0.0), (0.0, math.nan), (math.inf, 0.0),
                                        (0.0, -math.inf), (math.nan, math.nan)])
def test_non_finite_sensor_values(accel, disp):
    sup = _supervisor()
    assert _check(sup, accel=accel, disp=disp, sigma=accel) == FAULT_SENSOR_NAN
    assert _check(sup) == 0
    assert math.isfinite(sup.state[S_SIGMA_POWER])   # the averages skipped the NaN


def test_non_finite_sigma_with_good_sensors_is_divergence():
    sup = _supervisor()
    assert _check(sup, sigma=math.nan) == FAULT_DIVERGENCE
    assert _check(sup, sigma=0.0) == 0 and sup.state[S_SIGMA_POWER] == 0.0
    assert _check(_supervisor(divergence_enabled=False), sigma=math.nan) == 0


def test_sensor_ranges_full_scale_counts_as_saturated():
    limits = SupervisorLimits()
    a, d = limits.accel_range_mps2, limits.disp_range_m
    for accel, disp in ((np.nextafter(a, 0.0), 0.0), (0.0, np.nextafter(-d, 0.0)),
                        (-np.nextafter(a, 0.0), np.nextafter(d, 0.0))):
        assert _check(_supervisor(), accel=accel, disp=disp) == 0
    for accel, disp in ((a, 0.0), (-a, 0.0), (0.0, d), (0.0, -d), (1e3, 1e3)):
        assert _check(_supervisor(), accel=accel, disp=disp) == FAULT_SENSOR_RANGE


@pytest.mark.parametrize("k", [1, 2, 5, 20])
def test_k_consecutive_overruns_trip_and_k_minus_one_do_not(k):
    sup = _supervisor(max_consecutive_overruns=k)
    for _ in range(3):
        for _ in range(k - 1):
            assert _check(sup, overrun=1) == 0
        assert _check(sup, overrun=0) == 0         # the streak is broken
    for _ in range(k - 1):
        assert _check(sup, overrun=1) == 0
    assert _check(sup, overrun=1) == FAULT_OVERRUN
    assert sup.trip_info()["consecutive_overruns"] == k
    # the pacer's own count of consecutive overruns may be passed as it is
    sup = _supervisor(max_consecutive_overruns=k)
    for count in range(1, k):
        assert _check(sup, overrun=count) == 0
    assert _check(sup, overrun=k) == FAULT_OVERRUN
    sup = _supervisor(max_consecutive_overruns=k)
    assert _check(sup, overrun=k) == FAULT_OVERRUN


# ------------------------------------------------------------------ the three divergence rules
def test_sigma_level_rule_floor_and_reference_ratio():
    limits = SupervisorLimits()
    for level, expected in ((0.99, 0), (1.01, FAULT_DIVERGENCE)):
        sup = _supervisor()
        flags = [_check(sup, sigma=level * limits.divergence_floor_mps2) for _ in range(3000)]
        assert flags[-1] == expected
    ref = 2.0                              # constant reference: R = 2, threshold = 6 R
    for level, expected in ((0.99, 0), (1.01, FAULT_DIVERGENCE)):
        sup = _supervisor()
        sigma = level * limits.divergence_ratio * ref
        assert [_check(sup, sigma=sigma, ref=ref) for _ in range(3000)][-1] == expected
    info = sup.trip_info()
    assert info["sigma_threshold_mps2"] == pytest.approx(12.0)
    assert info["sigma_rms_mps2"] == pytest.approx(12.0, rel=1e-3)


def test_drive_level_rule_on_a_sustained_oscillation():
    n, f = 3000, 30.0
    omega_t = 2 * np.pi * f / FS
    # amplitude whose second difference has an rms of drive_level_mps2
    amplitude = 200.0 * math.sqrt(2) / ((2 - 2 * math.cos(omega_t)) * FS ** 2)
    drive_flags = {}
    for factor in (0.95, 1.05):
        sup = Supervisor(DIVERGENCE_ONLY, FS)
        drive = factor * amplitude * np.sin(omega_t * np.arange(n))
        flags = sup.run(np.zeros(n), np.zeros(n), drive, np.zeros(n), np.zeros(n))
        drive_flags[factor] = flags[1000:]
    assert not drive_flags[0.95].any()
    assert np.all(drive_flags[1.05] == FAULT_DIVERGENCE)


def test_growth_rule_counts_consecutive_growing_windows():
    window = 50
    limits = SupervisorLimits()                   # 50 ms windows, factor 1.4, 6 windows
    for factor, trips in ((1.5, True), (1.3, False)):
        sup = _supervisor()
        levels = 0.35 * factor ** (0.5 * np.arange(12))   # sigma rms, window by window
        sigma = np.repeat(levels, window)
        flags = sup.run(np.zeros(sigma.size), np.zeros(sigma.size), np.zeros(sigma.size),
                        sigma, np.full(sigma.size, 10.0))    # R = 10: the level rule is far
        if trips:
            first = int(np.argmax(flags != 0))
            assert first == limits.growth_windows * window - 1   # the end of the 6th window
            assert sup.trip_info()["growing_windows"] == limits.growth_windows
        else:
            assert not flags.any()
    # one window that does not grow resets the count
    sup = _supervisor()
    levels = np.concatenate([0.35 * 1.5 ** (0.5 * np.arange(5)), [0.3],
                             0.35 * 1.5 ** (0.5 * np.arange(5))])
    sigma = np.repeat(levels, window)
    assert not sup.run(np.zeros(sigma.size), np.zeros(sigma.size), np.zeros(sigma.size),
                       sigma, np.full(sigma.size, 10.0)).any()


def test_disabled_detector_never_trips_on_divergence():
    sup = _supervisor(divergence_enabled=False)
    assert not any(_check(sup, sigma=1e3) for _ in range(1000))


# ------------------------------------------------------------------ (a) synthetic 30 Hz growth
def _growing(n: int, alpha: float, sigma0: float, drive_per_sigma: float,
             freq: float = 30.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(n) / FS
    envelope = sigma0 * np.exp(alpha * t)
    return (envelope * np.sin(2 * np.pi * freq * t),
            drive_per_sigma * envelope * np.sin(2 * np.pi * freq * t - 0.7), envelope)


@pytest.mark.parametrize("case,alpha,sigma0,drive_per_sigma,ref,max_samples", [
    # quiet table, sigma and drive grow together (10 mm of drive per m/s^2 of sigma)
    ("quiet", 3.0, 0.01, 1e-2, 0.0, 1700),
    # strong shaking (reference 3 m/s^2: rule 1 waits for 18 m/s^2), only sigma grows
    ("shaking, sigma only", 6.0, 0.05, 0.0, 3.0, 800),
    # only the drive grows (sigma stays zero)
    ("drive only", 3.0, 0.01, 1e-2, 0.0, 1700),
])
def test_trips_on_exponentially_growing_30hz_oscillation(case, alpha, sigma0,
                                                         drive_per_sigma, ref, max_samples):
    n = 4000
    sigma, drive, envelope = _growing(n, alpha, sigma0, drive_per_sigma)
    if case == "drive only":
        sigma = np.zeros(n)
    reference = ref * np.sin(2 * np.pi * 1.5 * np.arange(n) / FS)
    sup = Supervisor(NO_STUCK, FS)
    flags = sup.run(np.zeros(n), np.zeros(n), drive, sigma, reference)
    assert flags.any()
    first = int(np.argmax(flags != 0))
    assert sup.trip_info()["trip_faults"] == ["DIVERGENCE"]
    assert first <= max_samples, first
    # before the drive oscillation reaches 12 mm (the stroke limit is 450 mm)
    assert drive_per_sigma * envelope[first] <= 0.012 or drive_per_sigma == 0.0
    assert envelope[first] <= 3.0                # sigma amplitude at the trip [m/s^2]


def test_bounded_oscillation_below_the_levels_does_not_trip():
    n = 20000
    t = np.arange(n) / FS
    sigma = 0.9 * np.sin(2 * np.pi * 30 * t)             # rms 0.64 < 1 m/s^2 floor
    drive = 0.005 * np.sin(2 * np.pi * 30 * t)           # accel rms 125 < 200 m/s^2
    sup = Supervisor(NO_STUCK, FS)
    assert not sup.run(np.zeros(n), np.zeros(n), drive, sigma, np.zeros(n)).any()


# ------------------------------------------------------------------ numba == reference
def test_numba_kernel_equals_python_reference():
    rng = np.random.default_rng(7)
    n = 6000
    limits = dataclasses.replace(SupervisorLimits(), growth_window_s=0.005, growth_windows=2,
                                 sensor_timeout_samples=3, max_consecutive_overruns=3)
    per_sample = limits_array(limits, FS)
    accel = rng.normal(0, 15, n)
    disp = rng.normal(0, 0.2, n)
    drive = np.cumsum(rng.normal(0, 1e-3, n))
    sigma = rng.normal(0, 1, n) * np.exp(np.linspace(-3, 2, n))
    ref = rng.normal(0, 1, n)
    for array in (accel, disp, drive, sigma, ref):
        array[rng.integers(0, n, 20)] = rng.choice([math.nan, math.inf, -math.inf], 20)
    reading = rng.random(n) > 0.3
    overrun = (rng.random(n) > 0.6).astype(np.int64) * rng.integers(1, 3, n)
    compiled, reference = np.zeros(STATE_SIZE), np.zeros(STATE_SIZE)
    compiled[S_TRIP_SAMPLE] = reference[S_TRIP_SAMPLE] = -1.0
    for k in range(n):
        args = (float(accel[k]), float(disp[k]), float(drive[k]), float(sigma[k]),
                float(ref[k]), bool(reading[k]), int(overrun[k]))
        a = supervise(compiled, per_sample, *args)
        b = supervise_reference(reference, per_sample, *args)
        assert a == b, k
        np.testing.assert_allclose(compiled, reference, rtol=1e-12, atol=0)
    sup = Supervisor(limits, FS, kernel="python")
    np.testing.assert_array_equal(
        sup.run(accel[:500], disp[:500], drive[:500], sigma[:500], ref[:500], reading[:500],
                overrun[:500]),
        Supervisor(limits, FS).run(accel[:500], disp[:500], drive[:500], sigma[:500],
                                   ref[:500], reading[:500], overrun[:500]))


# ------------------------------------------------------------------ the object
def test_trip_info_reset_and_json():
    sup = _supervisor(divergence_enabled=False)
    assert not sup.tripped and sup.trip_info() == {} and sup.latched == 0
    for _ in range(5):
        _check(sup)
    assert _check(sup, accel=math.nan, drive=0.002) == FAULT_SENSOR_NAN | FAULT_DRIVE_ACCEL
    _check(sup, disp=1.0)
    info = sup.trip_info()
    assert info["trip_sample"] == 5 and info["trip_time_s"] == pytest.approx(0.005)
    assert info["trip_faults"] == ["DRIVE_ACCEL", "SENSOR_NAN"]
    assert info["table_accel_mps2"] == "nan" and info["drive_m"] == 0.002
    assert info["drive_velocity_mps"] == pytest.approx(2.0)
    assert info["drive_accel_mps2"] == pytest.approx(2000.0)
    json.dumps(info, allow_nan=False)
    assert sup.latched == FAULT_SENSOR_NAN | FAULT_DRIVE_ACCEL | FAULT_SENSOR_RANGE
    sup.reset()
    assert not sup.tripped and sup.latched == 0 and _check(sup) == 0


def test_unknown_kernel_and_mismatched_arrays_are_refused():
    with pytest.raises(ValueError, match="kernel"):
        Supervisor(None, FS, kernel="c")
    with pytest.raises(ValueError, match="equal length"):
        Supervisor(None, FS).run(np.zeros(3), np.zeros(3), np.zeros(2), np.zeros(3),
                                 np.zeros(3))


def test_steady_state_check_does_not_allocate():
    sup = Supervisor(None, FS)
    check = sup.check
    values = (0.1 * np.sin(np.arange(2000) / 50.0)).tolist()
    for v in values[:200]:
        check(v, 0.01, 0.001 * v, 0.1 * v, v, True, 0)
    gc.collect()
    tracemalloc.start()
    try:
        for v in values[200:500]:
            check(v, 0.01, 0.001 * v, 0.1 * v, v, True, 0)
        before = tracemalloc.take_snapshot()
        for v in values[500:1500]:
            check(v, 0.01, 0.001 * v, 0.1 * v, v, True, 0)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    ignore = [tracemalloc.Filter(False, tracemalloc.__file__)]
    growth = after.filter_traces(ignore).compare_to(before.filter_traces(ignore), "traceback")
    assert sum(stat.count_diff for stat in growth) <= 1
    assert sum(stat.size_diff for stat in growth) <= 256


# ------------------------------------------------------------------ real closed loops (Kobe)
@pytest.fixture(scope="module")
def config():
    return load_config(CONFIG)


@pytest.fixture(scope="module")
def kobe(record_path):
    return read_record(record_path(KOBE))


@pytest.fixture(scope="module")
def kobe_run(config, kobe):
    """``kobe_run(controller, model, scale, plant_delay_s=None)``: a cached simulation."""
    cache: dict = {}

    def run(controller: str, model: str, scale: float, plant_delay_s: float | None = None):
        key = (controller, model, scale, plant_delay_s)
        if key not in cache:
            cfg = config if plant_delay_s is None else _delayed_plant(config, plant_delay_s)
            if plant_delay_s is not None:  # the unstable loops: no supervisor in the way
                cfg = dataclasses.replace(cfg, safety=UNSUPERVISED)
            reference = prepare_reference(kobe, cfg.sample_rate_hz, scale, cfg.reference)
            cache[key] = simulate(cfg, reference, controller, model)
        return cache[key]

    return run


def _delayed_plant(config, delay_s: float):
    """The paper's plant with a true delay ``delay_s``; the models keep tau_bar = 4 ms."""
    return dataclasses.replace(config, system=dataclasses.replace(config.system,
                                                                  delay_s=delay_s))


def _offline(result, limits: SupervisorLimits | None = None) -> Supervisor:
    sup = Supervisor(limits, result.sample_rate_hz)
    sup.run(result.table_accel, result.plant["table_disp"], result.parts["drive"],
            result.parts["sigma"], result.reference_accel)
    return sup


HEALTHY_CASES = [(c, m, s) for s in (0.1, 0.2, 0.4, 0.6, 0.8, 1.0)
                 for c, m in (("ibc", "LM1"), ("nsbc", "LM1"), ("nsbc", "LM1.5"))]


def _assert_healthy(result) -> dict:
    sup = _offline(result)
    assert sup.latched == 0, (result.controller, result.model, result.scale, sup.trip_info())
    stats = sup.statistics()
    # margins: the statistics stay well below their thresholds (1.0)
    nsbc = result.controller == "nsbc"
    assert stats["sigma_level_ratio"] < (0.3 if nsbc else 0.8)
    assert stats["drive_level_ratio"] < 0.6
    assert stats["growth_ratio"] <= 0.5
    return stats


@pytest.mark.parametrize("controller,model", [("ibc", "LM1"), ("nsbc", "LM1"),
                                              ("nsbc", "LM1.5")])
def test_healthy_full_scale_kobe_does_not_trip(kobe_run, controller, model):
    """The largest statistics of the sweep come from 100 % Kobe (see the slow test)."""
    _assert_healthy(kobe_run(controller, model, 1.0))


@pytest.mark.slow
def test_healthy_paper_sweep_does_not_trip(kobe_run):
    """Tables 1-3: IBC/LM1, NSBC/LM1, NSBC/LM1.5 at 10-100 % Kobe, all flags checked."""
    for case in HEALTHY_CASES:
        _assert_healthy(kobe_run(*case))


UNSTABLE_CASES = [
    # LM1 with a 25 ms table (model 4 ms): unstable from rest at 10 % (as Fig. 15)
    ("LM1", 0.025, 0.1),
    # LM1 with a 15 ms table: stable while the specimen sticks, diverges once it slides
    ("LM1", 0.015, 1.0),
]


@pytest.mark.parametrize("model,delay_s,scale", UNSTABLE_CASES)
def test_divergence_trips_before_the_stroke_on_a_physically_unstable_loop(
        config, kobe_run, model, delay_s, scale):
    plant = _delayed_plant(config, delay_s)
    assert not analyse(config.model(model), plant.system).stable      # eq 19 says unstable
    assert analyse(config.model(model), config.system).stable         # the 4 ms table is not
    result = kobe_run("nsbc", model, scale, delay_s)
    table_disp = result.plant["table_disp_true"]
    at_stroke = np.flatnonzero(np.abs(table_disp) >= 0.99 * config.plant.stroke_m)
    assert at_stroke.size, "the unsupervised loop should run into the stroke"
    sup = _offline(result, DIVERGENCE_ONLY)                  # the detector on its own
    info = sup.trip_info()
    assert info["trip_faults"] == ["DIVERGENCE"]
    trip = info["trip_sample"]
    # well before the stroke: more than 0.5 s earlier, the table still where a healthy
    # run would have it (|x| < 0.15 m; the healthy run's largest |x| is 0.22 m at 100 %)
    assert at_stroke[0] - trip > 0.5 * FS
    assert np.max(np.abs(table_disp[: trip + 1])) < 0.15


def _supervised_run(config, reference, model: str, limits: SupervisorLimits):
    """The executor's run with the supervisor and the ramp in it (what the hard loop does).

    Returns the first trip's sample (None if nothing tripped), the fault event, the
    written drives and the plant's recording.
    """
    cfg = dataclasses.replace(config, safety=limits)
    controller = NsbcController(design_from_config(cfg, "nsbc", model))
    run = run_offline(cfg, controller, np.vstack([reference.accel_mps2, reference.vel_mps,
                                                  reference.disp_m]))
    faults = [e for e in run.events if e["type"] == "fault"]
    trip = int(np.flatnonzero(run.rows["fault_flags"])[0]) if faults else None
    return trip, (faults[0] if faults else {}), run.rows["drive"], run.plant


@pytest.mark.parametrize("model,delay_s,scale", UNSTABLE_CASES)
def test_supervised_unstable_loop_ramps_down_before_the_stroke(config, kobe, model, delay_s,
                                                               scale):
    plant_config = _delayed_plant(config, delay_s)
    reference = prepare_reference(kobe, FS, scale, config.reference)
    limits = SupervisorLimits()
    trip, fault, drives, plant = _supervised_run(plant_config, reference, model, limits)
    assert trip is not None
    assert fault["trip_faults"][0] in ("DRIVE_VELOCITY", "DIVERGENCE")
    # the table never reached its end stops; the drive rests at exactly 0
    assert np.max(np.abs(plant["table_disp_true"])) < 0.5 * config.plant.stroke_m
    assert plant["stroke_hits"][-1] == 0
    assert drives[-1] == 0.0 and drives[-2] == 0.0
    # the ramp: no step, bounded velocity and acceleration from the last written drive
    ramp = drives[trip - 2:]                      # from the last two written drives
    period = 1.0 / FS
    assert np.max(np.abs(np.diff(ramp, 2))) <= limits.ramp_accel_mps2 * period ** 2 + 1e-15
    braked = int(np.ceil(limits.drive_velocity_mps / limits.ramp_accel_mps2 * FS))
    assert np.max(np.abs(np.diff(ramp[braked:])), initial=0.0) <= (
        limits.ramp_velocity_mps * period + 1e-15)
