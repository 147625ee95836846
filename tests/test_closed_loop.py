"""Closed loop: controller + simulated plant, against the paper and closed-form facts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nsbc_rt.config import load_config
from nsbc_rt.drivers.sim.settings import StoreySpring
from nsbc_rt.records import read_record
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.records.synthetic import synthetic_record
from nsbc_rt.simulate import simulate

CONFIG = "configs/paper-sim.toml"
KOBE = "kobe1995_jma_ns.AT2"

# The paper's Tables 1-3 (Section 3.2-3.3): scale -> (S_f, S_t) [%]
PAPER_TABLES = {
    ("ibc", "LM1"): {0.1: (99.41, 95.86), 0.2: (81.07, 67.51), 0.4: (37.91, 29.74),
                     0.6: (26.08, 20.67), 0.8: (21.04, 16.95), 1.0: (18.62, 15.13)},
    ("nsbc", "LM1"): {0.1: (99.73, 94.99), 0.2: (99.13, 95.73), 0.4: (98.61, 95.44),
                      0.6: (98.84, 96.38), 0.8: (98.80, 96.46), 1.0: (99.03, 96.84)},
    ("nsbc", "LM1.5"): {0.1: (99.58, 94.82), 0.2: (98.69, 95.14), 0.4: (97.53, 94.13),
                        0.6: (97.95, 95.05), 0.8: (97.97, 95.19), 1.0: (98.23, 95.70)},
}


@pytest.fixture(scope="module")
def config():
    return load_config(CONFIG)


@pytest.fixture(scope="module")
def kobe(record_path):
    return read_record(record_path(KOBE))


def _linear(config, sample_rate_hz=None, delay_s=None):
    """The paper's plant with the interface locked, a linear spring and no noise:
    exactly the stick-state linear model LM1."""
    plant = dataclasses.replace(
        config.plant, accel_noise_rms_mps2=0.0, disp_noise_rms_m=0.0,
        friction=dataclasses.replace(config.plant.friction, enabled=False),
        springs=(StoreySpring(),))
    system = config.system
    models = dict(config.models)
    if delay_s is not None:
        system = dataclasses.replace(system, delay_s=delay_s)
        models["LM1"] = dataclasses.replace(models["LM1"], system=system, delay_s=delay_s)
    fs = sample_rate_hz or config.sample_rate_hz
    plant = dataclasses.replace(plant, substep_s=min(plant.substep_s, 1.0 / fs))
    return dataclasses.replace(config, plant=plant, system=system, models=models,
                               sample_rate_hz=fs)


@pytest.mark.parametrize("fs,delay_s", [(1000.0, 0.004), (500.0, 0.004), (1000.0, 0.0043),
                                        (10000.0, 0.00433)])
def test_linear_plant_exact_model_sigma_at_round_off(config, fs, delay_s):
    """Friction and yielding off, model exact: the controller, the model's
    discretisation and the delay are consistent, so sigma is round-off.

    Round-off relative to the motion: at 10 kHz the discrete poles sit within
    ~1e-3 of z = 1 and amplify double precision by ~1e6, so the measured peak
    sigma is 1.1e-9 m/s^2 against a 3 m/s^2 table (3.7e-10 relative), 1e-11 at
    1 kHz.  It does not change with the RK4 substep (1e-4 .. 1.25e-5 s at
    10 kHz: 1.06-1.12e-9), so it is round-off, not integration error.  Its last
    digits depend on the library builds (an absolute 1e-9 is met by some builds
    and missed at 1.12e-9 by numpy 2.4.6, scipy 1.17.1, numba 0.68.1), so the
    bound is relative to the table's peak acceleration.
    """
    linear = _linear(config, fs, delay_s)
    record = synthetic_record(seed=3, duration_s=8.0, pga_mps2=3.0)
    reference = prepare_reference(record, fs, 1.0, linear.reference)
    result = simulate(linear, reference, "nsbc", "LM1")
    round_off = 1e-9 * np.max(np.abs(result.table_accel))  # [m/s^2]
    assert np.max(np.abs(result.parts["sigma"])) < round_off
    assert np.max(np.abs(result.parts["u_sigma"])) < 1e-9  # [m]; 1.0e-10 measured at 10 kHz
    assert result.S_f > 99.9


def test_linear_plant_with_kobe(config, kobe):
    linear = _linear(config)
    reference = prepare_reference(kobe, linear.sample_rate_hz, 1.0, linear.reference)
    for controller in ("ibc", "nsbc"):
        result = simulate(linear, reference, controller, "LM1")
        assert np.max(np.abs(result.parts["sigma"])) < 1e-9, controller
        assert result.S_f > 99.9, controller


def test_no_sliding_at_10_percent_sliding_from_20(config, kobe):
    for scale, should_slide in ((0.1, False), (0.2, True)):
        reference = prepare_reference(kobe, config.sample_rate_hz, scale, config.reference)
        result = simulate(config, reference, "nsbc", "LM1")
        assert result.slid is should_slide, scale
        if should_slide:
            assert result.max_sliding_displacement_m > 0.01
            assert np.any(result.plant["slipping"] > 0)
        else:
            assert not np.any(result.plant["slipping"] > 0)
            assert result.max_sliding_displacement_m == 0.0


def test_karnopp_friction_reaches_exactly_mu_max_at_100_percent(config, kobe):
    reference = prepare_reference(kobe, config.sample_rate_hz, 1.0, config.reference)
    result = simulate(config, reference, "nsbc", "LM1")
    mu = np.abs(result.plant["friction_coeff"])
    mu_max = config.plant.friction.mu_max
    stuck = result.plant["slipping"] == 0
    # the stuck-state friction force grows to the static limit and the mass breaks
    # away exactly there: max |mu| == mu_max, never above, and below it while stuck
    assert np.max(mu) == pytest.approx(mu_max, abs=1e-12)
    assert np.all(mu <= mu_max + 1e-12)
    assert np.all(mu[stuck] < mu_max)
    assert np.max(mu[stuck]) > 0.95 * mu_max
    # kinematic friction never drops below mu_min while sliding
    assert np.min(mu[~stuck]) >= config.plant.friction.mu_min - 1e-12
    assert np.all(result.plant["sliding_vel"][stuck] == 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("controller,model,scale", [("ibc", "LM1", 0.2), ("nsbc", "LM1", 0.8),
                                                    ("nsbc", "LM1.5", 1.0)])
def test_halving_the_integration_step_changes_s_f_by_less_than_0_1_point(
        config, kobe, controller, model, scale):
    reference = prepare_reference(kobe, config.sample_rate_hz, scale, config.reference)
    coarse = simulate(config, reference, controller, model)
    fine = simulate(config, reference, controller, model,
                    plant_overrides={"substep_s": config.plant.substep_s / 2})
    assert abs(coarse.S_f - fine.S_f) < 0.1
    assert abs(coarse.S_t - fine.S_t) < 0.1


def test_compiled_and_reference_kernels_agree_in_closed_loop(config):
    record = synthetic_record(seed=5, duration_s=2.0, pga_mps2=8.0)
    reference = prepare_reference(record, config.sample_rate_hz, 1.0,
                                  dataclasses.replace(config.reference, pad_after_s=0.2))
    fast = simulate(config, reference, "nsbc", "LM1", kernel="numba")
    slow = simulate(config, reference, "nsbc", "LM1", kernel="python")
    assert fast.slid  # the comparison covers stick, slip and yielding
    np.testing.assert_allclose(slow.parts["drive"], fast.parts["drive"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(slow.table_accel, fast.table_accel, rtol=0, atol=1e-10)


@pytest.fixture(scope="module")
def tables(config, kobe):
    """All 18 runs of the paper's Tables 1-3 (Kobe, first 30 s)."""
    out = {}
    for scale in (0.1, 0.2, 0.4, 0.6, 0.8, 1.0):
        reference = prepare_reference(kobe, config.sample_rate_hz, scale, config.reference)
        for controller, model in PAPER_TABLES:
            out[(controller, model, scale)] = simulate(config, reference, controller, model)
    return out


@pytest.mark.slow
def test_tables_1_to_3_within_tolerance_of_the_paper(tables):
    """Every S_f cell within 2.5 points and every S_t cell within 3 points."""
    worst = []
    for (controller, model), cells in PAPER_TABLES.items():
        for scale, (paper_sf, paper_st) in cells.items():
            result = tables[(controller, model, scale)]
            worst.append((abs(result.S_f - paper_sf), abs(result.S_t - paper_st),
                          controller, model, scale))
            assert abs(result.S_f - paper_sf) <= 2.5, (controller, model, scale, result.S_f)
            assert abs(result.S_t - paper_st) <= 3.0, (controller, model, scale, result.S_t)


@pytest.mark.slow
def test_tables_show_the_papers_pattern(tables):
    scales = (0.1, 0.2, 0.4, 0.6, 0.8, 1.0)
    ibc = [tables[("ibc", "LM1", s)].S_f for s in scales]
    assert ibc[0] > 99.0  # no sliding: IBC is fine
    assert all(a > b for a, b in zip(ibc, ibc[1:], strict=False))  # collapses as sliding grows
    assert 15.0 < ibc[-1] < 25.0  # ~20 % at 100 %
    for s in scales:
        lm1 = tables[("nsbc", "LM1", s)].S_f
        lm15 = tables[("nsbc", "LM1.5", s)].S_f
        assert lm1 >= 96.0 and lm15 >= 96.0
        assert lm15 <= lm1  # LM1.5 slightly below LM1
        assert lm1 - lm15 < 2.0
    # sliding grows with the excitation (paper: ~30 mm at 20 %, ~300 mm at 100 %)
    slide = [tables[("nsbc", "LM1", s)].max_sliding_displacement_m for s in scales]
    assert slide[0] == 0.0 and 0.01 < slide[1] < 0.06 and 0.2 < slide[-1] < 0.4
