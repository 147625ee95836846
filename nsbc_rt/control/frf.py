"""A measured frequency response and its ``frf.npz`` file (design time).

:class:`Frf` holds an H1 estimate of table displacement over drive, as
:func:`nsbc_rt.sysid.frf.estimate_frf` makes it (``nsbc-rt identify``), and is
what ``stability --sweep`` and the pre-flight check (:mod:`nsbc_rt.control.sweep`)
take as the plant.  Its relative standard error is
``sqrt((1 - gamma^2) / (2 n_d gamma^2))`` (Bendat & Piersol, Random Data, 4th ed.,
eq 9.90), n_d the number of averaged segments.

``frf.npz`` (written by :func:`save_frf`, read only by :func:`load_frf`; see
docs/IDENTIFICATION.md): arrays ``freq_hz``, ``frf_real``, ``frf_imag``,
``coherence`` (same length, 0 < f < Nyquist, within the excitation band) and
scalars ``amplitude_mm``, ``sample_rate_hz``, ``segments``, ``segment_s``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nsbc_rt.errors import NsbcError

__all__ = ["Frf", "FrfError", "load_frf", "save_frf"]


class FrfError(NsbcError, ValueError):
    """An FRF cannot be estimated, or an ``frf.npz`` file is not valid."""

    exit_code = 2


@dataclass(frozen=True, eq=False)
class Frf:
    """A measured frequency response of table displacement over drive.

    Attributes
    ----------
    freq_hz
        Frequencies [Hz], increasing.
    response
        Complex H1 [m/m].
    coherence
        Ordinary coherence gamma^2 [-], in [0, 1].
    amplitude_mm
        Peak drive of the test [mm].
    sample_rate_hz
        Loop rate of the test [Hz].
    segments
        Number of Welch segments averaged (n_d).
    segment_s
        Length of one segment [s] (resolution 1/segment_s).
    """

    freq_hz: np.ndarray
    response: np.ndarray
    coherence: np.ndarray
    amplitude_mm: float
    sample_rate_hz: float
    segments: int
    segment_s: float

    def relative_std(self) -> np.ndarray:
        """Relative standard error of |H1| at each frequency [-] (module docstring)."""
        gamma2 = np.clip(self.coherence, 1e-12, 1.0 - 1e-12)
        return np.sqrt((1.0 - gamma2) / (2.0 * self.segments * gamma2))

    def band(self, band_hz: tuple[float, float]) -> Frf:
        """The part with ``band_hz[0] <= f <= band_hz[1]``."""
        keep = (self.freq_hz >= band_hz[0]) & (self.freq_hz <= band_hz[1])
        return Frf(self.freq_hz[keep], self.response[keep], self.coherence[keep],
                   self.amplitude_mm, self.sample_rate_hz, self.segments, self.segment_s)


def save_frf(frf: Frf, path: str | Path) -> Path:
    """Write ``frf.npz`` (layout in the module docstring); return its path."""
    path = Path(path)
    np.savez(path, freq_hz=frf.freq_hz, frf_real=frf.response.real,
             frf_imag=frf.response.imag, coherence=frf.coherence,
             amplitude_mm=np.float64(frf.amplitude_mm),
             sample_rate_hz=np.float64(frf.sample_rate_hz),
             segments=np.int64(frf.segments), segment_s=np.float64(frf.segment_s))
    return path


def load_frf(path: str | Path) -> Frf:
    """Read an ``frf.npz`` file.

    Raises
    ------
    FrfError
        If the file is missing, lacks an array or the arrays are inconsistent.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            freq = np.asarray(data["freq_hz"], dtype=float)
            response = np.asarray(data["frf_real"], dtype=float) \
                + 1j * np.asarray(data["frf_imag"], dtype=float)
            coherence = np.asarray(data["coherence"], dtype=float)
            amplitude = float(data["amplitude_mm"])
            rate = float(data["sample_rate_hz"])
            segments = int(data["segments"]) if "segments" in data else 1
            segment_s = float(data["segment_s"]) if "segment_s" in data else float("nan")
    except (OSError, KeyError, ValueError) as exc:
        raise FrfError(f"{path}: not a valid frf.npz: {exc}") from exc
    if not (freq.ndim == 1 and freq.shape == response.shape == coherence.shape):
        raise FrfError(f"{path}: freq_hz, frf_real, frf_imag and coherence must be 1-D arrays "
                       "of one length")
    if freq.size and (np.any(np.diff(freq) <= 0) or freq[0] <= 0):
        raise FrfError(f"{path}: freq_hz must be positive and increasing")
    return Frf(freq, response, coherence, amplitude, rate, segments, segment_s)
