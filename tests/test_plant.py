"""The nonlinear plant simulator (paper eq 8, 22-24) against exact and physical facts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import signal

from nsbc_rt.config import Storey, SystemParams
from nsbc_rt.drivers.sim import plant as plant_module
from nsbc_rt.drivers.sim.backend import SimPlantDriver
from nsbc_rt.drivers.sim.plant import Plant, split_delay
from nsbc_rt.drivers.sim.settings import FrictionConfig, PlantConfig, StoreySpring
from nsbc_rt.errors import ConfigError

# Paper Section 3.1.1 (Tables 1-3)
PAPER = SystemParams(
    table_mass_kg=315.0, table_damping_Ns_per_m=4780.0, table_stiffness_N_per_m=71060.0,
    delay_s=0.004, sliding_mass_kg=225.0, storeys=(Storey(200.0, 120.0, 43000.0),),
)
TWO_STOREYS = dataclasses.replace(
    PAPER, storeys=(Storey(120.0, 150.0, 50000.0), Storey(80.0, 90.0, 30000.0)))
PAPER_SPRING = StoreySpring("trilinear", (0.03, 0.15), (0.5, 0.05))
QUIET = PlantConfig(accel_noise_rms_mps2=0.0, disp_noise_rms_m=0.0, springs=(PAPER_SPRING,))
LOCKED_LINEAR = PlantConfig(accel_noise_rms_mps2=0.0, disp_noise_rms_m=0.0,
                            friction=FrictionConfig(enabled=False))


def run(system: SystemParams, plant: PlantConfig, drive: np.ndarray, fs: float = 1000.0,
        kernel: str = "numba") -> dict[str, np.ndarray]:
    """Open-loop run: read, write u[k], for every sample of ``drive``."""
    driver = SimPlantDriver(system=system, plant=plant, sample_rate_hz=fs,
                            record_samples=len(drive), kernel=kernel)
    with driver:
        for u in drive:
            driver.read()
            driver.write(float(u))
        return driver.recording()


def smooth_random_drive(n: int, fs: float, rms_m: float, seed: int = 7,
                        band_hz: tuple[float, float] = (0.3, 8.0)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    sos = signal.butter(4, band_hz, "bandpass", fs=fs, output="sos")
    drive = signal.sosfilt(sos, rng.standard_normal(n))
    return drive * (rms_m / np.std(drive))


def ramped_sine(n: int, fs: float, amplitude_m: float, freq_hz: float) -> np.ndarray:
    t = np.arange(n) / fs
    return amplitude_m * np.sin(2 * np.pi * freq_hz * t) * np.minimum(t, 1.0)


# --------------------------------------------------------------------------- exact references
def stick_state_space(system: SystemParams):
    """Stick-state model in absolute coordinates (sliding mass rigid with the table).

    DOFs: y0 (table + sliding mass), y2 .. y_{N+1}; input u (force k0 u on the
    table); output the table acceleration.
    """
    masses = [system.table_mass_kg + system.sliding_mass_kg]
    masses += [s.mass_kg for s in system.storeys]
    n = len(masses)
    stiffness = np.zeros((n, n))
    damping = np.zeros((n, n))
    stiffness[0, 0] = system.table_stiffness_N_per_m
    damping[0, 0] = system.table_damping_Ns_per_m
    for i, storey in enumerate(system.storeys, start=1):
        for matrix, value in ((stiffness, storey.stiffness_N_per_m),
                              (damping, storey.damping_Ns_per_m)):
            matrix[i - 1, i - 1] += value
            matrix[i, i] += value
            matrix[i - 1, i] -= value
            matrix[i, i - 1] -= value
    inv_mass = np.diag(1.0 / np.array(masses))
    force = np.zeros((n, 1))
    force[0, 0] = system.table_stiffness_N_per_m
    a = np.block([[np.zeros((n, n)), np.eye(n)],
                  [-inv_mass @ stiffness, -inv_mass @ damping]])
    b = np.vstack([np.zeros((n, 1)), inv_mass @ force])
    return a, b, a[n:n + 1, :], b[n:n + 1, :]


def bare_table_state_space(system: SystemParams):
    """eq 27: m0 y0'' + c0 y0' + k0 y0 = k0 u; output y0''."""
    m0, c0, k0 = (system.table_mass_kg, system.table_damping_Ns_per_m,
                  system.table_stiffness_N_per_m)
    a = np.array([[0.0, 1.0], [-k0 / m0, -c0 / m0]])
    b = np.array([[0.0], [k0 / m0]])
    return a, b, a[1:2, :], b[1:2, :]


def zoh_accel(model, delay_s: float, fs: float, drive: np.ndarray) -> np.ndarray:
    """Exact ZOH response with tau = (d + theta) T, per the delay semantics.

    Over [kT, kT + theta T) the plant sees u[k-d-1], over the rest of the
    period u[k-d]; the sample at kT is the right limit.
    """
    a, b, c, d_mat = model
    period = 1.0 / fs
    samples = delay_s * fs
    whole = round(samples) if abs(samples - round(samples)) < 1e-9 else math.floor(samples)
    theta = samples - whole if abs(samples - round(samples)) >= 1e-9 else 0.0
    padded = np.concatenate([np.zeros(whole + 1), drive])   # padded[j + whole + 1] = u[j]

    def u_at(j: int) -> float:
        return float(padded[j + whole + 1]) if j >= -whole - 1 else 0.0

    if theta > 0.0:
        a1, b1, *_ = signal.cont2discrete((a, b, c, d_mat), theta * period, "zoh")
        a2, b2, *_ = signal.cont2discrete((a, b, c, d_mat), (1.0 - theta) * period, "zoh")
    else:
        a2, b2, *_ = signal.cont2discrete((a, b, c, d_mat), period, "zoh")
    state = np.zeros((a.shape[0], 1))
    accel = np.empty(len(drive))
    for k in range(len(drive)):
        if theta > 0.0:
            early, late = u_at(k - whole - 1), u_at(k - whole)
            accel[k] = (c @ state)[0, 0] + d_mat[0, 0] * early
            state = a2 @ (a1 @ state + b1 * early) + b2 * late
        else:
            late = u_at(k - whole)
            accel[k] = (c @ state)[0, 0] + d_mat[0, 0] * late
            state = a2 @ state + b2 * late
    return accel


# --------------------------------------------------------------------------- delay split
def test_split_delay_guards_round_off():
    assert split_delay(0.004, 1000.0) == (4, 0.0)
    assert split_delay(0.004, 500.0) == (2, 0.0)
    assert split_delay(0.004, 10000.0) == (40, 0.0)
    whole, theta = split_delay(0.0043, 1000.0)
    assert whole == 4 and theta == pytest.approx(0.3, abs=1e-12)
    whole, theta = split_delay(0.0005, 1000.0)
    assert whole == 0 and theta == pytest.approx(0.5)
    with pytest.raises(ConfigError):
        split_delay(1e-15, 1000.0)


# --------------------------------------------------------------------------- (a) exact ZOH
@pytest.mark.parametrize(("system", "fs", "delay_s"), [
    (PAPER, 1000.0, 0.004),
    (PAPER, 1000.0, 0.0043),
    (PAPER, 500.0, 0.004),
    (PAPER, 10000.0, 0.004),
    (TWO_STOREYS, 1000.0, 0.0043),
], ids=["1kHz-4ms", "1kHz-4.3ms", "500Hz-4ms", "10kHz-4ms", "2storeys-1kHz-4.3ms"])
def test_locked_linear_plant_equals_exact_zoh(system, fs, delay_s):
    system = dataclasses.replace(system, delay_s=delay_s)
    n = int(4.0 * fs)
    drive = smooth_random_drive(n, fs, rms_m=0.01)
    rec = run(system, LOCKED_LINEAR, drive, fs=fs)
    expected = zoh_accel(stick_state_space(system), delay_s, fs, drive)
    assert np.max(np.abs(expected)) > 0.5          # a real response, not ~0
    np.testing.assert_allclose(rec["table_accel"], expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(rec["table_accel"], rec["table_accel_true"])
    assert not rec["slipping"].any()
    np.testing.assert_array_equal(rec["sliding_disp"], 0.0)


def test_delayed_drive_follows_the_right_limit_semantics():
    system = dataclasses.replace(PAPER, delay_s=0.0043)
    drive = np.arange(1.0, 21.0) * 1e-3
    rec = run(system, LOCKED_LINEAR, drive)
    # theta > 0: just after kT the table sees u[k - d - 1] = u[k - 5]
    np.testing.assert_array_equal(rec["delayed_drive"][:5], 0.0)
    np.testing.assert_array_equal(rec["delayed_drive"][5:], drive[:-5])
    np.testing.assert_array_equal(rec["drive"], drive)
    rec = run(PAPER, LOCKED_LINEAR, drive)       # theta = 0: u[k - 4]
    np.testing.assert_array_equal(rec["delayed_drive"][4:], drive[:-4])


# --------------------------------------------------------------------------- (b) free mass
def test_frictionless_interface_leaves_the_bare_table_of_eq27():
    free = PlantConfig(accel_noise_rms_mps2=0.0, disp_noise_rms_m=0.0, springs=(PAPER_SPRING,),
                       friction=FrictionConfig(mu_max=0.0, mu_min=0.0))
    drive = smooth_random_drive(4000, 1000.0, rms_m=0.01)
    rec = run(PAPER, free, drive)
    expected = zoh_accel(bare_table_state_space(PAPER), PAPER.delay_s, 1000.0, drive)
    np.testing.assert_allclose(rec["table_accel"], expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(rec["friction_coeff"], 0.0)
    assert np.max(np.abs(rec["sliding_disp"])) > 1e-3     # the mass is left behind


# --------------------------------------------------------------------------- (c) Karnopp
def test_karnopp_stick_slip_friction_limits():
    rec = run(PAPER, QUIET, ramped_sine(6000, 1000.0, 0.03, 2.0))
    mu = rec["friction_coeff"]
    slipping = rec["slipping"]
    mu_max = QUIET.friction.mu_max
    assert 0.1 < slipping.mean() < 0.9                       # it slides and sticks
    assert np.max(np.abs(rec["sliding_disp"])) > 0.01
    # breakaway samples (slip decided with x1' = 0) report exactly mu(0) = mu_max
    breakaway = slipping & (rec["sliding_vel"] == 0.0)
    assert breakaway.sum() >= 2
    np.testing.assert_allclose(np.abs(mu[breakaway]), mu_max, rtol=0, atol=1e-12)
    assert np.max(np.abs(mu)) == pytest.approx(mu_max, abs=1e-12)
    assert np.all(np.abs(mu) <= mu_max + 1e-12)
    assert np.all(np.abs(mu[~slipping]) < mu_max)
    np.testing.assert_array_equal(rec["sliding_vel"][~slipping], 0.0)
    # eq 24: kinematic friction between mu_min and mu_max, opposing the sliding velocity
    moving = slipping & (np.abs(rec["sliding_vel"]) > 0)
    assert np.all(np.abs(mu[moving]) >= QUIET.friction.mu_min - 1e-12)
    assert np.all(mu[moving] * rec["sliding_vel"][moving] < 0)
    # sliding displacement only changes while slipping
    change = np.diff(rec["sliding_disp"])
    assert np.all(change[(~slipping[:-1]) & (~slipping[1:])] == 0.0)


def test_constant_friction_with_gamma_zero():
    plant = dataclasses.replace(QUIET, friction=FrictionConfig(gamma_s_per_m=0.0))
    rec = run(PAPER, plant, ramped_sine(4000, 1000.0, 0.03, 2.0))
    assert rec["slipping"].any()
    np.testing.assert_allclose(np.abs(rec["friction_coeff"][rec["slipping"]]), 0.22,
                               rtol=0, atol=1e-12)


def test_weak_drive_never_slides():
    rec = run(PAPER, QUIET, ramped_sine(4000, 1000.0, 0.01, 2.0))
    assert not rec["slipping"].any()
    np.testing.assert_array_equal(rec["sliding_disp"], 0.0)
    assert 0.1 < np.max(np.abs(rec["friction_coeff"])) < QUIET.friction.mu_max


# --------------------------------------------------------------------------- (d) trilinear
def test_trilinear_spring_clips_and_has_the_expected_stiffnesses():
    limits, (r1, r2) = (0.01, 0.03), (0.5, 0.05)
    k = 43000.0
    system = dataclasses.replace(PAPER, storeys=(Storey(200.0, 0.0, k),))   # c2 = 0: shear = f_k
    plant = dataclasses.replace(LOCKED_LINEAR, springs=(StoreySpring("trilinear", limits,
                                                                     (r1, r2)),))
    rec = run(system, plant, ramped_sine(6000, 1000.0, 0.02, 1.8))
    drift = rec["storey_drift"][:, 0]
    force = rec["storey_shear"][:, 0]
    z1, z2 = rec["storey_z1"][:, 0], rec["storey_z2"][:, 0]
    assert np.all(np.abs(z1) <= limits[0]) and np.all(np.abs(z2) <= limits[1])
    at1, at2 = np.abs(z1) == limits[0], np.abs(z2) == limits[1]
    assert at1.any() and at2.any()
    # tangent stiffness between consecutive samples in one regime (eq 23)
    d_drift, d_force = np.diff(drift), np.diff(force)
    big = np.abs(d_drift) > 1e-5
    elastic = ~at1[:-1] & ~at1[1:] & ~at2[:-1] & ~at2[1:] & big
    first = at1[:-1] & at1[1:] & (z1[:-1] == z1[1:]) & ~at2[:-1] & ~at2[1:] & big
    both = at1[:-1] & at1[1:] & at2[:-1] & at2[1:] & (z2[:-1] == z2[1:]) & big
    for regime, ratio in ((elastic, 1.0), (first, r1), (both, r2)):
        assert regime.sum() > 20
        np.testing.assert_allclose(d_force[regime] / d_drift[regime], ratio * k, rtol=1e-6)
    # peak-to-peak secant of the last full loop: both z saturate at both peaks, so
    # k_sec / k = r2 + (1 - r1) Delta_1 / D + (r1 - r2) Delta_2 / D, D = half the range
    # (the sampled peaks lie up to one sample past the true ones: z2 is within 1e-6)
    last = slice(len(drift) - 600, None)                 # > one period at 1.8 Hz
    top, bottom = np.argmax(drift[last]), np.argmin(drift[last])
    assert z2[last][top] == pytest.approx(limits[1], abs=1e-6)
    assert z2[last][bottom] == pytest.approx(-limits[1], abs=1e-6)
    half_range = 0.5 * (drift[last][top] - drift[last][bottom])
    secant = (force[last][top] - force[last][bottom]) / (2.0 * half_range) / k
    expected = r2 + ((1 - r1) * limits[0] + (r1 - r2) * limits[1]) / half_range
    assert secant == pytest.approx(expected, rel=1e-4)
    assert secant < 0.75                                 # clearly softened


# --------------------------------------------------------------------------- (e) convergence
def test_halving_the_substep_barely_changes_the_response():
    """Open-loop convergence at the paper's parameters with stick, slip and yield.

    Stated amount: halving substep_s from 5e-5 s to 2.5e-5 s changes the rms of
    the table acceleration by < 2e-4 (relative) and the rms of the difference
    is < 2e-3 of the rms (measured ~7e-5 and ~4e-4; Karnopp event timing is
    first order in the step, so isolated samples differ by ~0.01 m/s^2).
    """
    drive = ramped_sine(5000, 1000.0, 0.04, 1.5)
    coarse = run(PAPER, QUIET, drive)["table_accel"]
    fine_plant = dataclasses.replace(QUIET, substep_s=2.5e-5)
    rec = run(PAPER, fine_plant, drive)
    fine = rec["table_accel"]
    assert 0.3 < rec["slipping"].mean() < 0.9
    rms = np.sqrt(np.mean(fine ** 2))
    assert rms > 1.0
    assert abs(np.sqrt(np.mean(coarse ** 2)) - rms) / rms < 2e-4
    assert np.sqrt(np.mean((coarse - fine) ** 2)) / rms < 2e-3


# --------------------------------------------------------------------------- (f) numba == python
@pytest.mark.parametrize("system", [PAPER, TWO_STOREYS], ids=["1storey", "2storeys"])
def test_numba_kernel_equals_python_reference(system):
    springs = tuple(StoreySpring("trilinear", (0.004, 0.012), (0.5, 0.05))
                    for _ in system.storeys)
    plant = PlantConfig(springs=springs, stroke_m=0.5)        # with noise
    drive = ramped_sine(1500, 1000.0, 0.05, 2.0) + smooth_random_drive(1500, 1000.0, 0.003)
    fast = run(system, plant, drive, kernel="numba")
    reference = run(system, plant, drive, kernel="python")
    assert 0.05 < fast["slipping"].mean() < 0.95
    assert np.any(np.abs(fast["storey_z1"]) == 0.004)        # yields
    for key, value in fast.items():
        scale = max(float(np.max(np.abs(value))), 1e-300) if value.size else 1.0
        np.testing.assert_allclose(reference[key], value, rtol=0, atol=1e-12 * scale,
                                   err_msg=key)


# --------------------------------------------------------------------------- misc
def test_noise_is_seeded_and_reset_reproduces_the_run():
    plant = dataclasses.replace(QUIET, accel_noise_rms_mps2=0.02, disp_noise_rms_m=1e-5, seed=3)
    driver = SimPlantDriver(system=PAPER, plant=plant, sample_rate_hz=1000.0,
                            record_samples=3000)
    driver.configure()
    drive = ramped_sine(3000, 1000.0, 0.03, 2.0)
    runs = []
    for _ in range(2):
        for u in drive:
            driver.read()
            driver.write(u)
        runs.append(driver.recording())
        driver.reset()
    for key in runs[0]:
        np.testing.assert_array_equal(runs[0][key], runs[1][key], err_msg=key)
    accel_noise = runs[0]["table_accel"] - runs[0]["table_accel_true"]
    disp_noise = runs[0]["table_disp"] - runs[0]["table_disp_true"]
    assert np.std(accel_noise) == pytest.approx(0.02, rel=0.05)
    assert np.std(disp_noise) == pytest.approx(1e-5, rel=0.05)
    assert abs(np.corrcoef(accel_noise, disp_noise)[0, 1]) < 0.1
    other = SimPlantDriver(system=PAPER, plant=dataclasses.replace(plant, seed=4),
                           sample_rate_hz=1000.0)
    other.configure()
    assert other.read()[0] != runs[0]["table_accel"][0]


def test_inconsistent_parameters_are_config_errors():
    with pytest.raises(ConfigError):
        Plant(PAPER, dataclasses.replace(QUIET, springs=(PAPER_SPRING, PAPER_SPRING)), 1000.0)
    with pytest.raises(ConfigError):
        Plant(PAPER, QUIET, 1000.0, kernel="fortran")


def test_substeps_never_straddle_the_input_switch():
    params = Plant(dataclasses.replace(PAPER, delay_s=0.0043), QUIET, 1000.0).params
    early = params[plant_module.P_N_SUB_EARLY] * params[plant_module.P_H_EARLY]
    late = params[plant_module.P_N_SUB_LATE] * params[plant_module.P_H_LATE]
    assert early == pytest.approx(0.3e-3, abs=1e-15) and late == pytest.approx(0.7e-3, abs=1e-15)
    assert params[plant_module.P_N_SUB_EARLY] == 6 and params[plant_module.P_N_SUB_LATE] == 14
    params = Plant(PAPER, QUIET, 1000.0).params
    assert params[plant_module.P_N_SUB_EARLY] == 0 and params[plant_module.P_N_SUB_LATE] == 20
