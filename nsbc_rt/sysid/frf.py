"""Frequency response estimates and the ``frf.npz`` file (design time).

The H1 estimator ``H1(f) = S_xy(f) / S_xx(f)`` with Welch averaging
(``scipy.signal.csd`` and ``scipy.signal.welch``: Hann window, 50 % overlap,
constant detrend), x = drive u [m], y = measured table displacement y0 [m]:
``H1 = G0d`` sampled as the loop samples it (drive held between samples,
displacement read at t = kT, delay included).  The ordinary coherence
``gamma^2 = |S_xy|^2 / (S_xx S_yy)`` (``scipy.signal.coherence``).  H1 is
unbiased by noise on y; its relative standard error is
``sqrt((1 - gamma^2) / (2 n_d gamma^2))`` (Bendat & Piersol, Random Data,
4th ed., eq 9.90), n_d the number of averaged segments.

The estimate is a :class:`~nsbc_rt.control.frf.Frf`, the container that
``stability --sweep`` takes as its plant; its file, ``frf.npz``, is written and read by
:func:`~nsbc_rt.control.frf.save_frf` and :func:`~nsbc_rt.control.frf.load_frf`
(re-exported here).
"""

from __future__ import annotations

import numpy as np
import scipy.signal

from nsbc_rt.control.frf import Frf, FrfError


def estimate_frf(drive_m: np.ndarray, table_disp_m: np.ndarray, sample_rate_hz: float, *,
                 segment_s: float = 20.0, band_hz: tuple[float, float] | None = None,
                 amplitude_mm: float | None = None) -> Frf:
    """H1 and coherence of table displacement over drive (module docstring).

    Parameters
    ----------
    drive_m, table_disp_m
        Drive u[k] and measured table displacement y0[k] [m], equal length.
    sample_rate_hz
        Their sample rate [Hz].
    segment_s
        Welch segment length [s]; rounded to whole samples.
    band_hz
        Keep only these frequencies [Hz] (default: all but f = 0).
    amplitude_mm
        Peak drive [mm] stored with the result (default: max |drive_m|).

    Raises
    ------
    FrfError
        If the arrays differ in length, hold non-finite values or are shorter
        than two segments.
    """
    x = np.asarray(drive_m, dtype=float)
    y = np.asarray(table_disp_m, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise FrfError("drive and table displacement must be 1-D arrays of one length")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise FrfError("drive or table displacement holds NaN or infinite values")
    fs = float(sample_rate_hz)
    nperseg = round(segment_s * fs)
    if x.size < 2 * nperseg:
        raise FrfError(f"{x.size / fs:g} s of data hold fewer than two {segment_s:g} s "
                       "segments: record longer or use shorter segments")
    welch = dict(fs=fs, window="hann", nperseg=nperseg, noverlap=nperseg // 2,
                 detrend="constant")
    freq, s_xy = scipy.signal.csd(x, y, **welch)
    _, s_xx = scipy.signal.welch(x, **welch)
    _, gamma2 = scipy.signal.coherence(x, y, **welch)
    segments = 1 + (x.size - nperseg) // (nperseg - nperseg // 2)
    keep = freq > 0
    if band_hz is not None:
        keep &= (freq >= band_hz[0]) & (freq <= band_hz[1])
    keep &= s_xx > 0
    amplitude = float(np.max(np.abs(x))) * 1e3 if amplitude_mm is None else amplitude_mm
    return Frf(freq[keep], s_xy[keep] / s_xx[keep], np.clip(gamma2[keep], 0.0, 1.0),
               float(amplitude), fs, int(segments), nperseg / fs)
