"""frf.png: the phase is unwrapped over the coherent bins, and its axis spans only them."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from nsbc_rt.control.frf import Frf
from nsbc_rt.sysid.plot import coherent_phase_deg, frf_figure, phase_limits_deg, plot_frf


def noisy_frf(seed: int = 0) -> tuple[Frf, np.ndarray]:
    """A 30 Hz mode with 4 ms delay, coherent up to 35 Hz, noise with random phase above."""
    f = np.linspace(0.1, 50.0, 1000)
    s = 2j * np.pi * f
    wn = 2 * np.pi * 30.0
    true = wn**2 / (s**2 + 2 * 0.1 * wn * s + wn**2) * np.exp(-s * 0.004)
    rng = np.random.default_rng(seed)
    coherence = np.where(f < 35.0, 0.99, rng.uniform(0.0, 0.5, f.size))
    noisy = f >= 35.0
    response = true.copy()
    response[noisy] = np.abs(true[noisy]) * np.exp(1j * rng.uniform(-np.pi, np.pi, noisy.sum()))
    frf = Frf(f, response, coherence, amplitude_mm=10.0, sample_rate_hz=1000.0, segments=10,
              segment_s=20.0)
    return frf, true


def test_phase_is_unwrapped_over_coherent_bins_only() -> None:
    frf, true = noisy_frf()
    true_deg = np.degrees(np.unwrap(np.angle(true)))
    phase, coherent = coherent_phase_deg(frf, 0.9, true_deg)
    assert coherent.sum() == np.count_nonzero(frf.freq_hz < 35.0)
    np.testing.assert_allclose(phase[coherent], true_deg[coherent], atol=1e-9)
    # incoherent bins sit on the branch nearest the coherent curve's end
    assert np.all(np.abs(phase[~coherent] - phase[coherent][-1]) <= 180.0 + 1e-9)
    # what the old plot did: unwrap through the noise, which walks off by whole turns
    naive = np.degrees(np.unwrap(np.angle(frf.response)))
    low, high = phase_limits_deg(phase, coherent, frf.freq_hz, [true_deg])
    assert naive.min() < low - 360.0
    band = frf.freq_hz < 35.0
    assert low <= true_deg[band].min() and high >= true_deg[band].max()
    assert high - low < 1.3 * (true_deg[band].max() - true_deg[band].min()) + 20.0


def test_first_coherent_bin_takes_the_fit_branch() -> None:
    frf, true = noisy_frf()
    true_deg = np.degrees(np.unwrap(np.angle(true)))
    phase, _ = coherent_phase_deg(frf, 0.9, true_deg - 720.0)
    np.testing.assert_allclose(phase[:10], true_deg[:10] - 720.0, atol=1e-9)
    no_fit, _ = coherent_phase_deg(frf, 0.9)
    assert -180.0 <= no_fit[0] <= 180.0


def test_no_coherent_bin_keeps_principal_values() -> None:
    frf, _ = noisy_frf()
    phase, coherent = coherent_phase_deg(frf, 1.5)
    assert not coherent.any() and np.all(np.abs(phase) <= 180.0)
    assert phase_limits_deg(phase, coherent, frf.freq_hz, []) is None


def test_figure_axis_and_legend(tmp_path) -> None:
    frf, true = noisy_frf()
    fig = frf_figure(frf, {"model": true})
    try:
        ax_mag, ax_phase, ax_coh = fig.axes
        true_deg = np.degrees(np.unwrap(np.angle(true)))
        band = frf.freq_hz < 35.0
        low, high = ax_phase.get_ylim()
        assert low > true_deg[band].min() - 100.0 and high < 100.0
        labels = " | ".join(t.get_text() for t in ax_phase.get_legend().get_texts())
        assert "gamma^2 < 0.9" in labels and "gamma^2 >= 0.9" in labels
        assert [t.get_text() for t in ax_coh.get_legend().get_texts()] == ["gamma^2 = 0.9"]
    finally:
        plt.close(fig)
    path = plot_frf(frf, {"model": true}, tmp_path / "frf.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
