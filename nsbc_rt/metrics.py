"""Similarity metrics of the paper (eq 25) and the Fourier amplitude for plots.

* :func:`time_similarity` S_t = 100 / (1 + sum (r - y)^2 / sum r^2) [%];
* :func:`fourier_similarity` S_f = 100 / (1 + sum (A_r - A_y)^2 / sum A_r^2) [%],
  with A = |rfft| of the whole signal (no window, no detrending), summed over
  the bins with band[0] <= f <= band[1];
* :func:`fourier_amplitude` dt * |rfft| for plots;
* :func:`format_similarity` either metric as text.

Both metrics are 100 % for identical signals and tend to 0 as the error grows;
y = 0 gives exactly 50 %.  They run after a test, on whole arrays, never in the
real-time loop.

Errors: wrong inputs (different lengths, empty, non-finite, an all-zero
reference or one without energy in the band, a band with no bins) are
programming errors of the caller and raise a plain :class:`ValueError`; no
project error class fits them.
"""

from __future__ import annotations

import numpy as np

#: a reference whose in-band energy is at most this fraction of its total energy
#: (amplitudes ~1e-12 of the signal: FFT round-off) has "no energy in the band"
NEGLIGIBLE_BAND_ENERGY = 1e-24

#: relative slack on the band edges, so a bin at exactly 20.0 Hz computed as
#: 19.999999999999996 Hz still counts as inside the band
BAND_EDGE_RTOL = 1e-9


def time_similarity(reference: np.ndarray, measured: np.ndarray) -> float:
    """S_t of eq 25 [%]: time-domain similarity of ``measured`` to ``reference``.

    Parameters
    ----------
    reference, measured
        Signals of the same length and units (e.g. acceleration [m/s^2]).

    Returns
    -------
    float
        ``100 / (1 + sum((r - y)^2) / sum(r^2))`` [%], in (0, 100].

    Raises
    ------
    ValueError
        If the inputs are not 1-D, differ in length, are empty or not finite, or
        the reference is all zero.
    """
    r, y = _pair(reference, measured)
    energy = float(np.sum(r * r))
    if energy == 0.0:
        raise ValueError("the reference is all zero: S_t is undefined")
    return 100.0 / (1.0 + float(np.sum((r - y) ** 2)) / energy)


def fourier_similarity(reference: np.ndarray, measured: np.ndarray, sample_rate_hz: float,
                       band_hz: tuple[float, float]) -> float:
    """S_f of eq 25 [%]: similarity of the Fourier amplitude spectra in a band.

    Parameters
    ----------
    reference, measured
        Signals of the same length, sampled at ``sample_rate_hz``.
    sample_rate_hz
        Sample rate [Hz].
    band_hz
        (low, high) [Hz]; bins with ``low <= f <= high`` count (edges inclusive
        up to :data:`BAND_EDGE_RTOL`).  Callers pass the config's
        ``[metrics] band_hz`` (:class:`nsbc_rt.config.MetricsConfig`; the
        paper's 0.1-20 Hz by default).

    Returns
    -------
    float
        ``100 / (1 + sum((A_r - A_y)^2) / sum(A_r^2))`` [%] over the band, with
        ``A = |rfft(x)|`` (any common factor such as dt cancels).

    Raises
    ------
    ValueError
        As :func:`time_similarity`, and for a non-positive rate, a band that is
        not ``0 <= low <= high``, a band without bins, or a reference without
        energy in the band (at most :data:`NEGLIGIBLE_BAND_ENERGY` of its total).
    """
    r, y = _pair(reference, measured)
    freqs = np.fft.rfftfreq(r.size, 1.0 / _rate(sample_rate_hz))
    in_band = band_mask(freqs, band_hz)
    spectrum_r = np.abs(np.fft.rfft(r))
    amp_r = spectrum_r[in_band]
    amp_y = np.abs(np.fft.rfft(y))[in_band]
    energy = float(np.sum(amp_r * amp_r))
    if energy <= NEGLIGIBLE_BAND_ENERGY * float(np.sum(spectrum_r * spectrum_r)):
        raise ValueError(f"the reference has no energy in the band {band_hz} Hz: S_f is "
                         "undefined")
    return 100.0 / (1.0 + float(np.sum((amp_r - amp_y) ** 2)) / energy)


def running_prefix(reference: np.ndarray, measured: np.ndarray,
                   running: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The samples a run's S_t and S_f cover: RUNNING, up to the first non-finite one.

    A run stopped by a non-finite reading (SENSOR_NAN) ends on it, so the metrics
    cover the RUNNING samples before it.  ``running`` is the boolean mask of the
    RUNNING samples; the two returned arrays may be empty.  The daemon's
    ``report`` and ``simulate`` both use it.
    """
    reference = np.asarray(reference)[running]
    measured = np.asarray(measured)[running]
    finite = np.isfinite(reference) & np.isfinite(measured)
    if not np.all(finite):
        first = int(np.argmin(finite))
        reference, measured = reference[:first], measured[:first]
    return reference, measured


def format_similarity(value: float | None) -> str:
    """S_t or S_f [%] as text with the digits it needs: ``96.38 %``, ``0.0043 %``.

    Two decimals from 0.1 % up, two significant digits below (a diverging run's
    similarity is never a bare ``0.00 %``); ``undefined`` for None or a
    non-finite value.
    """
    if value is None or not np.isfinite(value):
        return "undefined"
    return f"{value:.2f} %" if value >= 0.1 else f"{value:.2g} %"


def fourier_amplitude(signal: np.ndarray, sample_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided Fourier amplitude spectrum for plots.

    Parameters
    ----------
    signal
        1-D signal, e.g. acceleration [m/s^2].
    sample_rate_hz
        Sample rate [Hz].

    Returns
    -------
    freqs, amplitude
        Bin frequencies ``k * fs / n`` [Hz] and ``dt * |rfft(signal)|``, the
        discrete approximation of the continuous Fourier amplitude (for
        acceleration in [m/s^2] it is in [m/s]).  S_f on these equals S_f on
        plain ``|rfft|``.

    Raises
    ------
    ValueError
        If ``signal`` is not a non-empty finite 1-D array or the rate is not > 0.
    """
    x = _signal(signal, "signal")
    fs = _rate(sample_rate_hz)
    return np.fft.rfftfreq(x.size, 1.0 / fs), np.abs(np.fft.rfft(x)) / fs


def band_mask(freqs_hz: np.ndarray, band_hz: tuple[float, float]) -> np.ndarray:
    """Boolean mask of ``low <= f <= high`` (edges inclusive to BAND_EDGE_RTOL).

    Raises
    ------
    ValueError
        If the band is not ``0 <= low <= high`` or no frequency falls inside.
    """
    low, high = (float(b) for b in band_hz)
    if not (np.isfinite(low) and np.isfinite(high) and 0.0 <= low <= high):
        raise ValueError(f"band must be 0 <= low <= high [Hz], not {band_hz}")
    freqs = np.asarray(freqs_hz, dtype=np.float64)
    mask = (freqs >= low * (1.0 - BAND_EDGE_RTOL)) & (freqs <= high * (1.0 + BAND_EDGE_RTOL))
    if not np.any(mask):
        raise ValueError(f"no Fourier bin lies in the band {band_hz} Hz (bins are "
                         f"{freqs[1] if freqs.size > 1 else 0.0:g} Hz apart up to "
                         f"{freqs[-1] if freqs.size else 0.0:g} Hz)")
    return mask


def _pair(reference: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = _signal(reference, "reference")
    y = _signal(measured, "measured")
    if r.size != y.size:
        raise ValueError(f"reference and measured differ in length ({r.size} vs {y.size})")
    return r, y


def _signal(values: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} holds non-finite values (first at index "
                         f"{int(np.flatnonzero(~np.isfinite(x))[0])})")
    return x


def _rate(sample_rate_hz: float) -> float:
    fs = float(sample_rate_hz)
    if not (np.isfinite(fs) and fs > 0.0):
        raise ValueError(f"sample_rate_hz must be a finite positive number, not {fs!r}")
    return fs
