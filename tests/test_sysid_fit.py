"""Model fits of a measured FRF (nsbc_rt.sysid.fit) against exact references."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from nsbc_rt.config import load_config
from nsbc_rt.control.frf import Frf
from nsbc_rt.control.models import stick_state_g0d
from nsbc_rt.sysid.fit import (
    FitError,
    fit_physical,
    fit_rational,
    hold_and_delay,
    initial_from_rational,
    sampled_frf,
    sanathanan_koerner,
    with_values,
)

REPO = Path(__file__).resolve().parents[1]
FS = 1000.0
# eq 28 of the paper: the identified G0d at 10 mm
EQ28_NUM = np.array([131.6, 78.96, 2.829e4])
EQ28_DEN = np.array([1.0, 9.665, 431.5, 1980.0, 2.829e4])
FREQ = np.arange(0.1, 50.0 + 1e-9, 0.025)


@pytest.fixture(scope="module")
def system():
    return load_config(REPO / "configs" / "paper-sim.toml").system


def _steady_state_frf(num, den, delay_s, freq_hz, fine=20):
    """Reference: simulate a held sine on a grid `fine` times finer, where the delay is a
    whole number of steps, exactly: each mode of G (partial fractions,
    scipy.signal.residue) is a first-order filter whose ZOH step is closed form; read
    every `fine`-th sample and fit amplitude and phase."""
    residues, poles, _ = scipy.signal.residue(num, den)
    h = 1 / (FS * fine)
    delay_fine = round(delay_s * FS * fine)
    out = []
    for f in freq_hz:
        k = np.arange(int(30 * FS))              # 30 s: the slowest pole decays by e^-70
        u = np.cos(2 * np.pi * f * k / FS)
        u_fine = np.concatenate([np.zeros(delay_fine), np.repeat(u, fine)])[:k.size * fine]
        y = np.zeros(u_fine.size)
        for r, p in zip(residues, poles, strict=True):
            # x' = p x + r v, held v: x[n+1] = e^{ph} x[n] + r (e^{ph} - 1)/p v[n], y = x
            step = np.exp(p * h)
            y += scipy.signal.lfilter([0.0, r * (step - 1) / p], [1.0, -step], u_fine).real
        y = y[::fine]
        tail = slice(k.size // 2, None)
        basis = np.column_stack([np.cos(2 * np.pi * f * k / FS), -np.sin(2 * np.pi * f * k / FS)])
        re, im = np.linalg.lstsq(basis[tail], y[tail], rcond=None)[0]
        out.append(re + 1j * im)
    return np.array(out)


@pytest.mark.parametrize("delay_s", [0.004, 0.0043])
def test_sampled_frf_matches_a_held_sine_simulation(delay_s):
    freq = np.array([0.7, 2.33, 9.0, 31.0, 49.0])
    exact = sampled_frf(EQ28_NUM, EQ28_DEN, delay_s, FS, freq)
    reference = _steady_state_frf(EQ28_NUM, EQ28_DEN, delay_s, freq)
    np.testing.assert_allclose(exact, reference, rtol=1e-6)


def test_sampled_frf_matches_cont2discrete_with_integer_delay():
    b, a, _ = scipy.signal.cont2discrete((EQ28_NUM, EQ28_DEN), 1 / FS, method="zoh")
    z = np.exp(2j * np.pi * FREQ / FS)
    reference = np.polyval(np.squeeze(b), z) / np.polyval(a, z) * z ** -4
    np.testing.assert_allclose(sampled_frf(EQ28_NUM, EQ28_DEN, 0.004, FS, FREQ), reference,
                               rtol=1e-5)


def test_hold_and_delay_approximation_is_within_1e_3():
    exact = sampled_frf(EQ28_NUM, EQ28_DEN, 0.004, FS, FREQ)
    w = 2j * np.pi * FREQ
    approx = np.polyval(EQ28_NUM, w) / np.polyval(EQ28_DEN, w) * hold_and_delay(FREQ, 0.004, FS)
    assert np.max(np.abs(approx / exact - 1)) < 1e-3


def test_sanathanan_koerner_recovers_an_exact_rational_function():
    h = np.polyval(EQ28_NUM, 2j * np.pi * FREQ) / np.polyval(EQ28_DEN, 2j * np.pi * FREQ)
    num, den, iterations, converged = sanathanan_koerner(FREQ, h, np.ones(FREQ.size), 2, 4)
    assert converged and iterations < 20
    np.testing.assert_allclose(num, EQ28_NUM, rtol=1e-8)
    np.testing.assert_allclose(den, EQ28_DEN, rtol=1e-8)


def test_sanathanan_koerner_other_orders():
    # a 1/3 system with a real pole and a light resonance at 12 Hz
    num = np.array([40.0, 900.0])
    den = np.polymul([1.0, 5.0], [1.0, 2 * 0.05 * 75.0, 75.0**2])
    h = np.polyval(num, 2j * np.pi * FREQ) / np.polyval(den, 2j * np.pi * FREQ)
    fitted_num, fitted_den, _, converged = sanathanan_koerner(FREQ, h, np.ones(FREQ.size), 1, 3)
    assert converged
    np.testing.assert_allclose(fitted_num, num, rtol=1e-8)
    np.testing.assert_allclose(fitted_den, den, rtol=1e-8)


def test_fit_rational_on_sampled_eq28_recovers_it():
    # the data as the loop measures it: exactly sampled, with the delay and the hold
    h = sampled_frf(EQ28_NUM, EQ28_DEN, 0.004, FS, FREQ)
    frf = Frf(FREQ, h, np.full(FREQ.size, 0.99), 10.0, FS, 10, 40.0)
    fit = fit_rational(frf, 2, 4, delay_s=0.004)
    # the neglected aliasing (< 1e-3, test above) moves the coefficients by < 1e-4
    np.testing.assert_allclose(fit.num, EQ28_NUM, rtol=1e-4)
    np.testing.assert_allclose(fit.den, EQ28_DEN, rtol=1e-4)
    assert fit.fit_error < 1e-4 and fit.converged


def _noisy_frf(system, relative_noise=0.01, seed=0):
    """The analytic G0d of `system` (eq 20-21), sampled, with complex Gaussian noise of
    the given relative rms and the coherence that noise implies for 10 segments."""
    num, den = stick_state_g0d(system)
    h = sampled_frf(num, den, system.delay_s, FS, FREQ)
    rng = np.random.default_rng(seed)
    noise = relative_noise / np.sqrt(2) * (rng.standard_normal(FREQ.size)
                                           + 1j * rng.standard_normal(FREQ.size))
    segments = 10
    gamma2 = 1 / (1 + 2 * segments * relative_noise**2)   # frf.py: rel std of H1
    return Frf(FREQ, h * (1 + noise), np.full(FREQ.size, gamma2), 10.0, FS, segments, 40.0)


def test_physical_fit_recovers_the_paper_parameters_from_noisy_data(system):
    frf = _noisy_frf(system)
    rational = fit_rational(frf, 2, 4, delay_s=system.delay_s)
    start = initial_from_rational(system, rational.num, rational.den)
    fit = fit_physical(frf, system, initial=start)
    truth = {"c0": 4780.0, "k0": 71060.0, "c2": 120.0, "k2": 43000.0}  # paper Sec. 3.1.1
    for name, value in truth.items():
        assert fit.parameters[name] == pytest.approx(value, rel=0.01), name
        # the reported standard error is consistent with the actual error
        assert abs(fit.parameters[name] - value) < 4 * fit.std_errors[name] + 1e-9, name
    assert fit.fit_error == pytest.approx(0.01, rel=0.1)   # the noise level itself


def test_physical_fit_from_a_poor_start_and_with_the_delay(system):
    frf = _noisy_frf(system, relative_noise=0.005, seed=1)
    start = [4780.0 * 1.3, 71060.0 * 0.75, 120.0 * 1.3, 43000.0 * 0.8]
    fit = fit_physical(frf, system, initial=start, fit_delay=True)
    assert fit.parameters["delay_s"] == pytest.approx(0.004, rel=0.01)
    for name, value in {"c0": 4780.0, "k0": 71060.0, "c2": 120.0, "k2": 43000.0}.items():
        assert fit.parameters[name] == pytest.approx(value, rel=0.01), name


def test_initial_values_are_exact_for_the_exact_model(system):
    num, den = stick_state_g0d(system)
    start = initial_from_rational(system, num, den)
    np.testing.assert_allclose(start, [4780.0, 71060.0, 120.0, 43000.0], rtol=1e-10)
    assert initial_from_rational(system, num[1:], den) is None


def test_with_values_keeps_the_masses(system):
    changed = with_values(system, [1.0, 2.0, 3.0, 4.0], delay_s=0.005)
    assert changed.table_mass_kg == system.table_mass_kg
    assert changed.storeys[0].mass_kg == system.storeys[0].mass_kg
    assert (changed.table_damping_Ns_per_m, changed.storeys[0].stiffness_N_per_m,
            changed.delay_s) == (1.0, 4.0, 0.005)
    assert replace(system) == system


def test_fit_errors_are_refused():
    frf = Frf(FREQ[:2], np.ones(2, complex), np.ones(2), 1.0, FS, 1, 1.0)
    with pytest.raises(FitError, match="too few"):
        fit_rational(frf, 2, 4, delay_s=0.004)
    with pytest.raises(FitError, match="orders"):
        sanathanan_koerner(FREQ, np.ones(FREQ.size), np.ones(FREQ.size), 2, 0)
