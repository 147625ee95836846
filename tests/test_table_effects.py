"""Table/actuator effects of the simulated plant (``[plant.table]``, docs/TABLE_EFFECTS.md)."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from nsbc_rt.config import Storey, SystemParams, load_config, parse_config
from nsbc_rt.control.models import stick_state_g0d
from nsbc_rt.drivers.sim.backend import SimPlantDriver
from nsbc_rt.drivers.sim.layout import P_N_STATE, pack_params
from nsbc_rt.drivers.sim.settings import FrictionConfig, PlantConfig, StoreySpring, TableEffects
from nsbc_rt.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
# Paper Section 3.1.1 / 4.1
PAPER = SystemParams(
    table_mass_kg=315.0, table_damping_Ns_per_m=4780.0, table_stiffness_N_per_m=71060.0,
    delay_s=0.004, sliding_mass_kg=225.0, storeys=(Storey(200.0, 120.0, 43000.0),),
)
FS = 1000.0
LOCKED = PlantConfig(accel_noise_rms_mps2=0.0, disp_noise_rms_m=0.0,
                     friction=FrictionConfig(enabled=False))
MODE = TableEffects(mode_enabled=True, mode_freq_hz=30.0, mode_damping_small=0.08,
                    mode_damping_large=0.08)


def run(plant: PlantConfig, drive: np.ndarray, kernel: str = "numba",
        system: SystemParams = PAPER) -> dict[str, np.ndarray]:
    """Open loop: read, write u[k] for every sample."""
    with SimPlantDriver(system=system, plant=plant, sample_rate_hz=FS,
                        record_samples=len(drive), kernel=kernel) as driver:
        for u in drive:
            driver.read()
            driver.write(float(u))
        return driver.recording()


def sine_response(plant: PlantConfig, freq_hz: float, amplitude_m: float,
                  seconds: float = 12.0, settle_s: float = 8.0) -> complex:
    """Steady-state table displacement over drive at ``freq_hz`` (least squares)."""
    n = int(seconds * FS)
    t = np.arange(n) / FS
    drive = amplitude_m * np.sin(2 * np.pi * freq_hz * t)
    rec = run(plant, drive)
    keep = t >= settle_s
    basis = np.column_stack([np.sin(2 * np.pi * freq_hz * t[keep]),
                             np.cos(2 * np.pi * freq_hz * t[keep])])
    coef, *_ = np.linalg.lstsq(basis, rec["table_disp_true"][keep], rcond=None)
    # y = a sin + b cos = Im((a + j b) e^{j w t}) -> complex gain (a + j b) / amplitude
    return complex(coef[0], coef[1]) / amplitude_m


def expected_response(freq_hz: float, zeta: float, delay_s: float) -> complex:
    """Stick-state G0d (eq 21) x actuator mode x delay x zero-order hold, at freq_hz.

    The samples of a ZOH-driven continuous system at the sine's frequency see the
    held input's fundamental: (1 - e^{-sT}) / (sT) (exact for the fundamental).
    """
    s = 2j * np.pi * freq_hz
    num, den = stick_state_g0d(PAPER)
    omega = 2 * np.pi * 30.0
    mode = omega ** 2 / (s * s + 2 * zeta * omega * s + omega ** 2)
    period = 1.0 / FS
    hold = (1 - np.exp(-s * period)) / (s * period)
    return complex(np.polyval(num, s) / np.polyval(den, s) * mode * np.exp(-s * delay_s)
                   * hold)


# --------------------------------------------------------------------------- defaults
def test_effects_are_off_by_default_and_pack_to_zero():
    assert not TableEffects().enabled
    assert PlantConfig().table == TableEffects()
    params = pack_params(PAPER, PlantConfig(), FS)
    # 2 mode states + 4 per storey after the 4 table/sliding states
    assert params[P_N_STATE] == 6 + 4
    rec = run(LOCKED, 0.01 * np.sin(2 * np.pi * 2.0 * np.arange(2000) / FS))
    np.testing.assert_array_equal(rec["effective_drive"][1:], rec["delayed_drive"][1:])


# --------------------------------------------------------------------------- the mode
@pytest.mark.parametrize("freq_hz", [2.0, 10.0, 30.0, 45.0])
def test_mode_with_constant_damping_matches_the_linear_response(freq_hz):
    # constant zeta: the plant is linear, G0d(stick) * omega^2/(s^2 + 2 zeta omega s + omega^2)
    plant = dataclasses.replace(LOCKED, table=MODE)
    measured = sine_response(plant, freq_hz, 0.002)
    expected = expected_response(freq_hz, 0.08, PAPER.delay_s)
    assert abs(measured) == pytest.approx(abs(expected), rel=5e-3)
    assert math.degrees(np.angle(measured / expected)) == pytest.approx(0.0, abs=0.3)


def test_mode_resonance_peak_is_one_over_two_zeta_relative_to_the_table():
    plant = dataclasses.replace(LOCKED, table=MODE)
    with_mode = sine_response(plant, 30.0, 0.002)
    without = sine_response(LOCKED, 30.0, 0.002)
    # |A(j omega_a)| = 1 / (2 zeta) = 6.25 (second-order resonance)
    assert abs(with_mode / without) == pytest.approx(1 / (2 * 0.08), rel=5e-3)


def test_mode_damping_rises_with_actuator_force():
    effects = dataclasses.replace(MODE, mode_damping_large=0.3, mode_force_ref_N=500.0)
    assert effects.mode_damping(0.0) == 0.08
    assert effects.mode_damping(500.0) == pytest.approx(0.19)     # halfway at F_ref
    assert effects.mode_damping(1e9) == pytest.approx(0.3)
    plant = dataclasses.replace(LOCKED, table=effects)
    small = abs(sine_response(plant, 30.0, 0.0005))
    large = abs(sine_response(plant, 30.0, 0.01))
    # small drive: nearly the light damping; large drive: damping near zeta_l
    assert small > 0.8 * abs(expected_response(30.0, 0.08, PAPER.delay_s))
    assert large < 0.6 * small


# --------------------------------------------------------------------------- friction, delay
def test_bearing_friction_is_a_smoothed_coulomb_force_on_the_table():
    effects = TableEffects(bearing_friction_N=60.0, bearing_smoothing_mps=1e-3)
    plant = dataclasses.replace(LOCKED, table=effects)
    system = dataclasses.replace(PAPER, storeys=())
    plant = dataclasses.replace(plant, springs=())
    t = np.arange(20000) / FS
    rec = run(plant, 0.05 * np.sin(2 * np.pi * 0.2 * t), system=system)
    u, y = rec["delayed_drive"], rec["table_disp_true"]
    v, a = rec["table_vel"], rec["table_accel_true"]
    # eq 8 with the locked sliding mass and the bearing force: the residual is the friction
    residual = PAPER.table_stiffness_N_per_m * (u - y) - PAPER.table_damping_Ns_per_m * v \
        - (PAPER.table_mass_kg + PAPER.sliding_mass_kg) * a
    fast = np.abs(v) > 0.01       # tanh(10) = 1 to 4e-9
    np.testing.assert_allclose(residual[fast], 60.0 * np.sign(v[fast]), atol=1e-6)
    # and tanh in between
    slow = (np.abs(v) < 2e-3) & (t > 1.0)
    assert slow.any()
    np.testing.assert_allclose(residual[slow], 60.0 * np.tanh(v[slow] / 1e-3), atol=1e-6)


def test_extra_delay_shifts_the_response_by_whole_samples():
    drive = np.zeros(300)
    drive[10:] = 0.01
    base = run(LOCKED, drive)["table_disp_true"]
    plant = dataclasses.replace(LOCKED, table=TableEffects(extra_delay_s=0.003))
    late = run(plant, drive)["table_disp_true"]
    np.testing.assert_allclose(late[3:], base[:-3], rtol=0, atol=1e-15)
    assert np.all(late[:17] == 0.0) and late[18] > 0.0


# --------------------------------------------------------------------------- numba == python
def test_numba_kernel_equals_python_reference_with_all_effects():
    effects = TableEffects(mode_enabled=True, mode_freq_hz=30.0, mode_damping_small=0.08,
                           mode_damping_large=0.3, mode_force_ref_N=800.0,
                           bearing_friction_N=60.0, bearing_smoothing_mps=1e-3,
                           extra_delay_s=0.0015)
    spring = StoreySpring("trilinear", (0.004, 0.012), (0.5, 0.05))
    plant = PlantConfig(springs=(spring,), table=effects)                 # with noise
    t = np.arange(1500) / FS
    rng = np.random.default_rng(3)
    drive = 0.05 * np.sin(2 * np.pi * 2.0 * t) * np.minimum(t, 1.0) \
        + 0.002 * np.convolve(rng.standard_normal(1500), np.ones(5) / 5, "same")
    fast = run(plant, drive, kernel="numba")
    reference = run(plant, drive, kernel="python")
    assert 0.05 < fast["slipping"].mean() < 0.95
    assert np.ptp(fast["effective_drive"] - fast["delayed_drive"]) > 1e-3   # the mode acts
    for key, value in fast.items():
        scale = max(float(np.max(np.abs(value))), 1e-300) if value.size else 1.0
        np.testing.assert_allclose(reference[key], value, rtol=0, atol=1e-12 * scale,
                                   err_msg=key)


# --------------------------------------------------------------------------- config
BASE = (REPO / "configs" / "paper-sim.toml").read_text()


def test_plant_table_section_parses_and_rejects_mistakes():
    text = BASE.replace("[[plant.storey]]", "[plant.table]\nmode = true\nmode_freq_hz = 25.0\n"
                        "mode_damping_small = 0.05\nbearing_friction_N = 40.0\n\n"
                        "[[plant.storey]]", 1)
    config = parse_config(tomllib.loads(text), "x.toml")
    table = config.plant.table
    assert table.mode_enabled and table.mode_freq_hz == 25.0
    assert table.mode_damping_large == 0.05          # defaults to the small-force damping
    assert table.bearing_friction_N == 40.0 and table.extra_delay_s == 0.0
    for bad, key in (("mode_freq_hz = 30.0\n", "plant.table.mode_freq_hz"),   # mode off
                     ("mode = true\nmode_freq_hz = 600.0\n", "plant.table.mode_freq_hz"),
                     ("bearing_friction_N = -1.0\n", "plant.table.bearing_friction_N"),
                     ("speed = 1.0\n", "plant.table.speed")):
        broken = BASE.replace("[[plant.storey]]", f"[plant.table]\n{bad}\n[[plant.storey]]", 1)
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            parse_config(tomllib.loads(broken), "x.toml")


def test_paper_experiment_config_turns_the_effects_on():
    config = load_config(REPO / "configs" / "paper-experiment.toml")
    table = config.plant.table
    assert table.mode_enabled and 25.0 <= table.mode_freq_hz <= 35.0
    assert table.mode_damping_large > table.mode_damping_small
    assert table.bearing_friction_N == 60.0
    # Sec. 4.1: friction coefficient "approximately 0.2"
    assert config.plant.friction.mu_max == pytest.approx(0.2)
    assert not load_config(REPO / "configs" / "paper-sim.toml").plant.table.enabled
