"""Band-limited random excitation for identification (design time).

The drive is Gaussian white noise, band-passed with a Butterworth filter run
forward and backward (``scipy.signal.sosfiltfilt``: zero phase, flat pass
band), tapered at both ends with half-cosine ramps, padded with zeros, and
scaled so that its **peak** magnitude equals the requested amplitude.  (A
Gaussian band-limited signal has a crest factor of about 4, so its rms is
about a quarter of the amplitude; :attr:`Excitation.rms_m` gives it.)

The drive is a displacement: in open-loop mode (see
:func:`nsbc_rt.control.design.design_controller`, mode ``"open_loop"``) the
controller writes the reference displacement as the drive.  Velocity and
acceleration of the reference are its central differences
(``numpy.gradient``), so that the reference is complete for the daemon and
the logs.  The signal is exactly zero over the padding and starts and ends at
rest (displacement and velocity zero).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.signal

from nsbc_rt.errors import NsbcError


class ExcitationError(NsbcError, ValueError):
    """Excitation parameters that cannot produce a valid test signal."""

    exit_code = 2


@dataclass(frozen=True, eq=False)
class Excitation:
    """An identification drive at the loop rate.

    Attributes
    ----------
    disp_m, vel_mps, accel_mps2
        Drive displacement [m] and its velocity [m/s] and acceleration
        [m/s^2] (central differences).
    sample_rate_hz
        Loop rate [Hz].
    band_hz
        Pass band of the band-limiting filter [Hz].
    amplitude_m
        Peak |drive| [m].
    seed
        Seed of the white noise.
    metadata
        The parameters, for logs and files.
    """

    disp_m: np.ndarray
    vel_mps: np.ndarray
    accel_mps2: np.ndarray
    sample_rate_hz: float
    band_hz: tuple[float, float]
    amplitude_m: float
    seed: int
    metadata: dict = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        """Number of samples."""
        return int(self.disp_m.size)

    @property
    def rms_m(self) -> float:
        """Rms of the drive over its non-zero part [m]."""
        active = self.disp_m[self.disp_m != 0.0]
        return float(np.sqrt(np.mean(active**2))) if active.size else 0.0

    @property
    def peak_velocity_mps(self) -> float:
        """Peak |drive velocity| [m/s]."""
        return float(np.max(np.abs(self.vel_mps)))

    @property
    def peak_accel_mps2(self) -> float:
        """Peak |drive acceleration| [m/s^2]."""
        return float(np.max(np.abs(self.accel_mps2)))


def band_limited_random(amplitude_m: float, duration_s: float, sample_rate_hz: float, *,
                        band_hz: tuple[float, float] = (0.1, 50.0), seed: int = 0,
                        taper_s: float = 2.0, pad_s: float = 1.0,
                        filter_order: int = 4) -> Excitation:
    """A band-limited random drive with peak ``amplitude_m``.

    Parameters
    ----------
    amplitude_m
        Peak |drive| [m] (e.g. 0.010 for the paper's "10 mm").
    duration_s
        Length of the random part, tapers included [s].
    sample_rate_hz
        Loop rate [Hz].
    band_hz
        Pass band (f1, f2) [Hz], 0 < f1 < f2 < Nyquist.
    seed
        Seed of ``numpy.random.default_rng``.
    taper_s
        Length of each half-cosine ramp [s].
    pad_s
        Zeros before and after [s].
    filter_order
        Order N of ``scipy.signal.butter`` (band-pass of 2N poles; applied
        twice by ``sosfiltfilt``).

    Raises
    ------
    ExcitationError
        For an impossible band, amplitude, duration or taper.
    """
    fs = float(sample_rate_hz)
    f1, f2 = (float(v) for v in band_hz)
    if not 0 < f1 < f2 < fs / 2:
        raise ExcitationError(f"excitation band {band_hz} Hz must satisfy 0 < f1 < f2 < "
                              f"Nyquist ({fs / 2:g} Hz)")
    if not (math.isfinite(amplitude_m) and amplitude_m > 0):
        raise ExcitationError(f"excitation amplitude must be > 0, not {amplitude_m!r} m")
    if taper_s < 0 or pad_s < 0:
        raise ExcitationError("taper and padding must be >= 0 s")
    if not duration_s > max(2 * taper_s, 10.0 / f1):
        raise ExcitationError(
            f"duration {duration_s:g} s is too short: it must exceed both tapers "
            f"({2 * taper_s:g} s) and 10 periods of the lowest frequency ({10 / f1:g} s)")
    n = round(duration_s * fs)
    rng = np.random.default_rng(seed)
    white = rng.standard_normal(n)
    sos = scipy.signal.butter(filter_order, [f1, f2], btype="bandpass", fs=fs, output="sos")
    disp = scipy.signal.sosfiltfilt(sos, white)
    n_taper = round(taper_s * fs)
    if n_taper > 0:
        ramp = 0.5 * (1.0 - np.cos(np.pi * np.arange(n_taper) / n_taper))
        disp[:n_taper] *= ramp
        disp[-n_taper:] *= ramp[::-1]
    disp[0] = disp[-1] = 0.0
    disp *= amplitude_m / np.max(np.abs(disp))
    n_pad = round(pad_s * fs)
    disp = np.concatenate([np.zeros(n_pad), disp, np.zeros(n_pad)])
    vel = np.gradient(disp, 1.0 / fs)
    accel = np.gradient(vel, 1.0 / fs)
    metadata = {
        "kind": "band_limited_random", "amplitude_m": float(amplitude_m),
        "amplitude_is": "peak", "duration_s": n / fs, "band_hz": [f1, f2], "seed": int(seed),
        "taper_s": n_taper / fs, "pad_s": n_pad / fs, "filter": "butter", "filter_order":
        int(filter_order), "filtering": "scipy.signal.sosfiltfilt", "sample_rate_hz": fs,
    }
    return Excitation(disp, vel, accel, fs, (f1, f2), float(amplitude_m), int(seed), metadata)
