"""Ground-motion intensity measures of a record (design time).

* peak values (PGA, PGV, PGD) and when they occur;
* Arias intensity ``I_a = pi / (2 g) * integral a(t)^2 dt`` [m/s]
  (Arias 1970; g = 9.80665 m/s^2);
* significant duration D5-95: the time between 5 % and 95 % of the cumulative
  Arias intensity (Trifunac & Brady 1975) [s];
* Fourier amplitude spectrum (``nsbc_rt.metrics.fourier_amplitude``);
* linear elastic pseudo-acceleration response spectrum PSA(T, zeta) [m/s^2]:
  for each period the relative displacement u of
  ``u'' + 2 zeta w u' + w^2 u = -a_g(t)`` is computed with the input taken as
  piecewise linear between samples (the exact discretisation of
  Nigam & Jennings 1969, here ``scipy.signal.cont2discrete(method="foh")``)
  and ``PSA = w^2 max |u|``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import integrate, signal

from nsbc_rt.config import GRAVITY_MPS2

#: default periods of the response spectrum [s]
DEFAULT_PERIODS_S = np.geomspace(0.02, 5.0, 60)
#: default damping ratio of the response spectrum [-]
DEFAULT_DAMPING = 0.05


@dataclass(frozen=True)
class Peak:
    """A peak: signed value (largest |x|) and its time [s]."""

    value: float
    time_s: float


def peak(values: np.ndarray, dt_s: float) -> Peak:
    """Signed value with the largest magnitude (first one of ties) and its time ``i * dt``."""
    values = np.asarray(values, dtype=np.float64)
    index = int(np.argmax(np.abs(values)))
    return Peak(float(values[index]), index * float(dt_s))


def arias_cumulative(accel_mps2: np.ndarray, dt_s: float) -> np.ndarray:
    """Cumulative Arias intensity [m/s] (trapezoid rule), 0 at the first sample."""
    a = np.asarray(accel_mps2, dtype=np.float64)
    return math.pi / (2.0 * GRAVITY_MPS2) * integrate.cumulative_trapezoid(
        a * a, dx=float(dt_s), initial=0.0)


def arias_intensity(accel_mps2: np.ndarray, dt_s: float) -> float:
    """Arias intensity ``pi / (2 g) * integral a^2 dt`` [m/s]."""
    return float(arias_cumulative(accel_mps2, dt_s)[-1])


def significant_duration(accel_mps2: np.ndarray, dt_s: float, low: float = 0.05,
                         high: float = 0.95) -> tuple[float, float, float]:
    """D_low-high [s] and its start and end times [s] (linear interpolation in time).

    Returns ``(nan, nan, nan)`` for a record without energy.
    """
    cumulative = arias_cumulative(accel_mps2, dt_s)
    total = cumulative[-1]
    if not total > 0:
        return math.nan, math.nan, math.nan
    time = np.arange(cumulative.size) * float(dt_s)
    # cumulative is non-decreasing: interpolate time at the fractions
    start, end = np.interp([low * total, high * total], cumulative, time)
    return float(end - start), float(start), float(end)


def response_spectrum(accel_mps2: np.ndarray, dt_s: float,
                      periods_s: np.ndarray = DEFAULT_PERIODS_S,
                      damping: float = DEFAULT_DAMPING) -> np.ndarray:
    """Pseudo-acceleration response spectrum PSA(T) [m/s^2] (see the module docstring).

    Parameters
    ----------
    accel_mps2
        Ground acceleration [m/s^2].
    dt_s
        Its step [s].
    periods_s
        Natural periods [s], > 0.
    damping
        Damping ratio zeta [-], in [0, 1).
    """
    a = np.asarray(accel_mps2, dtype=np.float64)
    out = np.empty(len(periods_s))
    for k, period in enumerate(np.asarray(periods_s, dtype=np.float64)):
        omega = 2.0 * math.pi / period
        system = ([-1.0], [1.0, 2.0 * damping * omega, omega * omega])
        num, den, _ = signal.cont2discrete(system, float(dt_s), method="foh")
        u = signal.lfilter(np.ravel(num), den, a)
        out[k] = omega * omega * float(np.max(np.abs(u)))
    return out
