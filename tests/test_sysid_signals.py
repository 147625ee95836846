"""Identification excitation and FRF estimation (nsbc_rt.sysid.excitation, .frf)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from nsbc_rt.control.frf import Frf, FrfError, load_frf, save_frf
from nsbc_rt.sysid.excitation import ExcitationError, band_limited_random
from nsbc_rt.sysid.frf import estimate_frf

FS = 1000.0


def test_excitation_peak_rest_and_band():
    ex = band_limited_random(0.010, 120.0, FS, band_hz=(0.1, 50.0), seed=3, taper_s=2.0,
                             pad_s=1.0)
    assert ex.n_samples == round(122.0 * FS)
    # the amplitude is the peak |drive|, exactly
    assert np.max(np.abs(ex.disp_m)) == pytest.approx(0.010, rel=1e-12)
    # a Gaussian band-limited signal: crest factor between 3 and 5.5
    assert 3.0 < 0.010 / ex.rms_m < 5.5
    # zero padding and at rest at both ends
    n_pad = round(1.0 * FS)
    for part in (ex.disp_m[:n_pad + 1], ex.disp_m[-n_pad - 1:]):
        assert np.all(part == 0.0)
    assert ex.vel_mps[0] == 0.0 and ex.vel_mps[-1] == 0.0
    # band-limited (Butterworth band-pass of order 4, run twice: |H|^2 falls as f^-16):
    # above 100 Hz < 1e-4 of the power, below 0.05 Hz < 1 % (the Welch estimate's own
    # leakage at 0.015 Hz resolution)
    freq, power = scipy.signal.welch(ex.disp_m, fs=FS, nperseg=2**16)
    assert power[freq > 100.0].sum() < 1e-4 * power.sum()
    assert power[freq < 0.05].sum() < 1e-2 * power.sum()
    # flat in band: the Welch spectrum over 1-40 Hz varies by < 2x between octaves
    octaves = [power[(freq >= f) & (freq < 2 * f)].mean() for f in (1.25, 2.5, 5, 10, 20)]
    assert max(octaves) / min(octaves) < 2.0
    # velocity and acceleration are the central differences of the displacement
    np.testing.assert_allclose(ex.vel_mps, np.gradient(ex.disp_m, 1 / FS))
    assert ex.metadata["amplitude_is"] == "peak"


def test_excitation_is_reproducible_by_seed():
    a = band_limited_random(0.002, 60.0, FS, band_hz=(0.5, 50.0), seed=7)
    b = band_limited_random(0.002, 60.0, FS, band_hz=(0.5, 50.0), seed=7)
    c = band_limited_random(0.002, 60.0, FS, band_hz=(0.5, 50.0), seed=8)
    np.testing.assert_array_equal(a.disp_m, b.disp_m)
    assert not np.array_equal(a.disp_m, c.disp_m)


@pytest.mark.parametrize("kwargs, match", [
    (dict(band_hz=(0.1, 600.0)), "Nyquist"),
    (dict(band_hz=(5.0, 1.0)), "f1 < f2"),
    (dict(amplitude_m=0.0), "amplitude"),
    (dict(duration_s=50.0), "too short"),
])
def test_excitation_refuses_impossible_parameters(kwargs, match):
    args = dict(amplitude_m=0.01, duration_s=200.0, sample_rate_hz=FS)
    args.update(kwargs)
    with pytest.raises(ExcitationError, match=match):
        band_limited_random(**args)


def _known_filter():
    # reference: a well-damped discrete low-pass (scipy.signal.freqz gives its exact FRF)
    b, a = scipy.signal.butter(2, 30.0, fs=FS)
    return b, a


def test_h1_matches_freqz_and_ignores_output_noise():
    b, a = _known_filter()
    rng = np.random.default_rng(0)
    x = rng.standard_normal(400_000)
    y = scipy.signal.lfilter(b, a, x)
    noise = 0.2 * np.std(y) * rng.standard_normal(y.size)
    frf = estimate_frf(x, y + noise, FS, segment_s=20.0, band_hz=(1.0, 100.0))
    _, exact = scipy.signal.freqz(b, a, worN=frf.freq_hz, fs=FS)
    assert frf.segments == 1 + (x.size - 20_000) // 10_000
    # H1 is unbiased by output noise; error within 5 standard errors (frf.py docstring)
    rel = np.abs(frf.response - exact) / np.abs(exact)
    assert np.all(rel < 5 * frf.relative_std() + 2e-3)
    # coherence = S/(S+N) where the filter passes power, ~0 where it does not
    signal_power = np.abs(exact) ** 2
    expected = signal_power / (signal_power + (0.2 * np.std(y)) ** 2)
    # (the coherence estimate of 39 segments scatters by ~0.05 at gamma^2 = 0.7)
    assert np.mean(np.abs(frf.coherence - expected)) < 0.02
    assert np.max(np.abs(frf.coherence - expected)) < 0.25


def test_h1_without_noise_is_exact_with_unit_coherence():
    b, a = _known_filter()
    x = np.random.default_rng(1).standard_normal(200_000)
    frf = estimate_frf(x, scipy.signal.lfilter(b, a, x), FS, segment_s=20.0,
                       band_hz=(1.0, 100.0))
    _, exact = scipy.signal.freqz(b, a, worN=frf.freq_hz, fs=FS)
    np.testing.assert_allclose(frf.response, exact, rtol=2e-3)
    assert np.min(frf.coherence) > 0.999


def test_frf_npz_round_trip_and_layout(tmp_path):
    frf = Frf(np.array([0.5, 1.0, 2.0]), np.array([1 + 1j, 0.5 - 0.2j, 0.1j]),
              np.array([0.99, 0.9, 0.5]), 10.0, 1000.0, 7, 40.0)
    path = save_frf(frf, tmp_path / "frf.npz")
    with np.load(path) as data:  # the documented layout (docs/IDENTIFICATION.md)
        assert {"freq_hz", "frf_real", "frf_imag", "coherence", "amplitude_mm",
                "sample_rate_hz"} <= set(data.files)
        assert data["amplitude_mm"].shape == () and float(data["sample_rate_hz"]) == 1000.0
    back = load_frf(path)
    np.testing.assert_array_equal(back.response, frf.response)
    np.testing.assert_array_equal(back.coherence, frf.coherence)
    assert (back.amplitude_mm, back.segments, back.segment_s) == (10.0, 7, 40.0)


def test_frf_errors(tmp_path):
    with pytest.raises(FrfError, match="two"):
        estimate_frf(np.ones(1000), np.ones(1000), FS, segment_s=1.0)
    with pytest.raises(FrfError, match="one length"):
        estimate_frf(np.ones(1000), np.ones(999), FS)
    bad = tmp_path / "bad.npz"
    np.savez(bad, freq_hz=np.ones(3))
    with pytest.raises(FrfError, match="not a valid"):
        load_frf(bad)
