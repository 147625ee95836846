"""S_t and S_f (paper eq 25) and the Fourier amplitude.

References: closed forms of eq 25 (y = 0 -> 50 %, y = (1 + a) r -> 100/(1 + a^2));
the DFT of an on-bin cosine, A cos(2 pi k0 n / N) -> |X[k0]| = A N / 2; an
explicit O(N^2) DFT sum; and an independent S_f written with ``scipy.fft``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft
from hypothesis import given, settings
from hypothesis import strategies as st

from nsbc_rt.metrics import band_mask, fourier_amplitude, fourier_similarity, time_similarity

FS = 1000.0
N = 4000  # 4 s at 1 kHz: bins every 0.25 Hz
BAND = (0.1, 20.0)  # the paper's S_f band (Sec. 3.1.2), an input like any other here


def tone(freq_hz: float, amplitude: float = 1.0, n: int = N, fs: float = FS,
         phase: float = 0.0) -> np.ndarray:
    return amplitude * np.cos(2.0 * np.pi * freq_hz * np.arange(n) / fs + phase)


@pytest.fixture(scope="module")
def noise() -> np.ndarray:
    return np.random.default_rng(42).standard_normal(N)


def test_identical_is_100(noise: np.ndarray) -> None:
    assert time_similarity(noise, noise) == 100.0
    assert fourier_similarity(noise, noise, FS, BAND) == 100.0


def test_zero_measured_is_50(noise: np.ndarray) -> None:
    zero = np.zeros_like(noise)
    assert time_similarity(noise, zero) == pytest.approx(50.0, rel=1e-15)
    assert fourier_similarity(noise, zero, FS, BAND) == pytest.approx(50.0, rel=1e-15)


@pytest.mark.parametrize("a", [-2.0, -0.5, -0.1, 0.01, 0.3, 1.0, 3.0])
def test_scaled_measured_closed_form(noise: np.ndarray, a: float) -> None:
    expected = 100.0 / (1.0 + a * a)
    assert time_similarity(noise, (1 + a) * noise) == pytest.approx(expected, rel=1e-12)
    # |(1 + a) X| = |1 + a| |X|: S_f = 100 / (1 + (|1 + a| - 1)^2), = the above for a >= -1
    s_f = 100.0 / (1.0 + (abs(1 + a) - 1.0) ** 2)
    assert fourier_similarity(noise, (1 + a) * noise, FS, BAND) == pytest.approx(s_f,
                                                                                rel=1e-12)


def test_on_bin_cosine_reference() -> None:
    k0 = 20  # 20 * 0.25 Hz = 5 Hz
    freqs, amplitude = fourier_amplitude(tone(5.0, 3.0), FS)
    assert freqs[k0] == pytest.approx(5.0, rel=1e-15)
    # |X[k0]| = A N / 2 and fourier_amplitude returns |X| / fs
    assert amplitude[k0] == pytest.approx(3.0 * N / 2 / FS, rel=1e-12)
    off = np.delete(amplitude, k0)
    assert np.max(off) < 1e-12 * amplitude[k0]
    # S_f of two on-bin cosines: 100 / (1 + (A - B)^2 / A^2), whatever the phase
    s_f = fourier_similarity(tone(5.0, 3.0), tone(5.0, 2.0, phase=1.0), FS, BAND)
    assert s_f == pytest.approx(100.0 / (1.0 + 1.0 / 9.0), rel=1e-12)


def test_fourier_amplitude_against_explicit_dft() -> None:
    n, fs = 64, 50.0
    x = np.random.default_rng(3).standard_normal(n)
    k = np.arange(n // 2 + 1)[:, None]
    dft = np.sum(x * np.exp(-2j * np.pi * k * np.arange(n) / n), axis=1)
    freqs, amplitude = fourier_amplitude(x, fs)
    np.testing.assert_allclose(freqs, k[:, 0] * fs / n, rtol=1e-15)
    np.testing.assert_allclose(amplitude, np.abs(dft) / fs, rtol=1e-10, atol=1e-13)


def test_fourier_similarity_against_scipy_fft(noise: np.ndarray) -> None:
    measured = 0.9 * noise + 0.2 * np.random.default_rng(7).standard_normal(N)
    freqs = scipy.fft.rfftfreq(N, 1 / FS)
    band = (freqs >= BAND[0]) & (freqs <= BAND[1])
    a_r = np.abs(scipy.fft.rfft(noise))[band]
    a_y = np.abs(scipy.fft.rfft(measured))[band]
    expected = 100.0 / (1.0 + np.sum((a_r - a_y) ** 2) / np.sum(a_r**2))
    assert fourier_similarity(noise, measured, FS, BAND) == pytest.approx(expected, rel=1e-12)
    expected_t = 100.0 / (1.0 + np.sum((noise - measured) ** 2) / np.sum(noise**2))
    assert time_similarity(noise, measured) == pytest.approx(expected_t, rel=1e-12)


def test_band_selection_ignores_energy_outside() -> None:
    reference = tone(5.0)
    outside = reference + tone(50.0) + tone(0.0)  # 50 Hz and DC are outside 0.1-20 Hz
    assert fourier_similarity(reference, outside, FS, BAND) == pytest.approx(100.0, rel=1e-12)
    assert time_similarity(reference, outside) < 40.0  # the time domain does see them
    # a circular shift changes the phases only
    shifted = np.roll(reference, 37)
    assert fourier_similarity(reference, shifted, FS, BAND) == pytest.approx(100.0, rel=1e-12)
    assert time_similarity(reference, shifted) < 99.0
    # narrowing the band to exclude 5 Hz leaves no energy: undefined
    with pytest.raises(ValueError, match="no energy"):
        fourier_similarity(reference, outside, FS, (10.0, 20.0))


@pytest.mark.parametrize(("edge_hz", "band_hz"), [(20.0, BAND), (0.25, (0.25, 20.0))])
def test_band_edges_are_inclusive(edge_hz: float, band_hz: tuple[float, float]) -> None:
    # a tone on the edge bin, missing from y: A_r has two equal peaks, A_y one -> 100/1.5
    reference = tone(edge_hz) + tone(10.0)
    assert fourier_similarity(reference, tone(10.0), FS, band_hz) == pytest.approx(
        100.0 / 1.5, rel=1e-9)


def test_bin_just_outside_band_is_ignored() -> None:
    # 20.25 Hz is bin 81, outside 0.1-20 Hz (bins 1..80)
    s_f = fourier_similarity(tone(10.0) + tone(20.25), tone(10.0), FS, BAND)
    assert s_f == pytest.approx(100.0, rel=1e-12)
    freqs = np.fft.rfftfreq(N, 1 / FS)
    assert np.flatnonzero(band_mask(freqs, BAND)).tolist() == list(range(1, 81))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 10.0))
def test_metrics_bounded(seed: int, noise_level: float) -> None:
    rng = np.random.default_rng(seed)
    reference = rng.standard_normal(256)
    measured = reference + noise_level * rng.standard_normal(256)
    for value in (time_similarity(reference, measured),
                  fourier_similarity(reference, measured, 100.0, (1.0, 40.0))):
        assert 0.0 < value <= 100.0


@pytest.mark.parametrize(("reference", "measured", "text"), [
    (np.ones(4), np.ones(5), "differ in length"),
    (np.array([]), np.array([]), "non-empty"),
    (np.ones((2, 2)), np.ones((2, 2)), "1-D"),
    (np.array([1.0, math.nan]), np.ones(2), "non-finite"),
    (np.ones(2), np.array([1.0, math.inf]), "non-finite"),
    (np.zeros(8), np.ones(8), "all zero"),
])
def test_time_similarity_rejects(reference, measured, text: str) -> None:
    with pytest.raises(ValueError, match=text):
        time_similarity(reference, measured)


@pytest.mark.parametrize(("kwargs", "text"), [
    (dict(sample_rate_hz=0.0), "sample_rate_hz"),
    (dict(sample_rate_hz=math.nan), "sample_rate_hz"),
    (dict(band_hz=(20.0, 0.1)), "low <= high"),
    (dict(band_hz=(600.0, 700.0)), "no Fourier bin"),
    (dict(band_hz=(0.1, 0.2)), "no Fourier bin"),  # bins are 0.25 Hz apart
])
def test_fourier_similarity_rejects(noise: np.ndarray, kwargs: dict, text: str) -> None:
    kwargs = {"sample_rate_hz": FS, "band_hz": BAND, **kwargs}
    with pytest.raises(ValueError, match=text):
        fourier_similarity(noise, noise, **kwargs)
    with pytest.raises(ValueError):
        fourier_amplitude(np.array([]), FS)
