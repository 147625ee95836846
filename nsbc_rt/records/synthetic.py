"""A SYNTHETIC ground motion, so the project runs without the shared records.

THIS IS NOT A REAL EARTHQUAKE.  It is seeded Gaussian white noise passed
through a Kanai-Tajimi ground filter and a Clough-Penzien high-pass, shaped by
a Jennings-type envelope, high-passed once more with a zero-phase Butterworth
(as real records are processed) and scaled to a given PGA.  The high-passes
keep velocity and displacement table-sized: with the defaults, prepared by
``prepare_reference`` with the default ``ReferenceConfig``, PGV is 0.7-1.3 m/s
and PGD 0.1-0.35 m over seeds 1-10 (JMA Kobe NS, first 30 s: 0.92 m/s, 0.22 m).
Its spectrum is smooth and broad; the paper's IBC results depend on the real
Kobe spectrum (docs/REPRODUCTION.md, "Where we differ, and why we think so"),
so compare with the paper only on the real record.

Filters (continuous time, discretised with the bilinear transform at the
record's step)::

    H_KT(s) = (2 zeta_g w_g s + w_g^2) / (s^2 + 2 zeta_g w_g s + w_g^2)
    H_CP(s) = s^2 / (s^2 + 2 zeta_f w_f s + w_f^2)

then, after the envelope, ``scipy.signal.sosfiltfilt`` of a 4th-order
Butterworth high-pass at 0.2 Hz.

Envelope (after Jennings, Housner & Tsai 1968)::

    e(t) = (t / t1)^2        for t < t1
           1                 for t1 <= t <= t2
           exp(-c (t - t2))  for t > t2
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from nsbc_rt.errors import RecordError
from nsbc_rt.records import Record

#: Kanai-Tajimi ground frequency [rad/s] and damping (firm soil, Kobe-like ~1.4 Hz peak)
GROUND_OMEGA_RADPS = 2.0 * math.pi * 1.4
GROUND_ZETA = 0.5
#: Clough-Penzien high-pass frequency [rad/s] and damping
HIGHPASS_OMEGA_RADPS = 2.0 * math.pi * 0.8
HIGHPASS_ZETA = 0.7
#: zero-phase Butterworth high-pass after the envelope: corner [Hz] and order
BASELINE_HIGHPASS_HZ = 0.2
BASELINE_HIGHPASS_ORDER = 4
#: envelope rise end and strong-phase end as fractions of the duration, and decay
#: so that the envelope is 1 % at the end
ENVELOPE_RISE_FRACTION = 0.1
ENVELOPE_STRONG_FRACTION = 0.35
ENVELOPE_END_LEVEL = 0.01


def synthetic_record(seed: int = 1, duration_s: float = 20.0, pga_mps2: float = 8.0,
                     dt_s: float = 0.01) -> Record:
    """A SYNTHETIC (not recorded) ground acceleration, deterministic for a seed.

    Parameters
    ----------
    seed
        Seed of :func:`numpy.random.default_rng`; the same seed gives the same
        record (with the same numpy version).
    duration_s
        Length [s].
    pga_mps2
        Peak absolute acceleration [m/s^2]; the default 8 m/s^2 is close to JMA
        Kobe NS (8.18 m/s^2), enough to make the paper's structure slide.
    dt_s
        Step [s].

    Returns
    -------
    Record
        ``metadata["format"] == "synthetic"``, ``metadata["synthetic"] is True``;
        ``event``/``station`` say SYNTHETIC, ``generator`` holds all parameters.

    Raises
    ------
    RecordError
        For a non-positive duration, step or PGA, or fewer than 16 samples.
    """
    for name, value in (("duration_s", duration_s), ("pga_mps2", pga_mps2), ("dt_s", dt_s)):
        if not (math.isfinite(value) and value > 0):
            raise RecordError(f"synthetic record: {name} must be > 0, not {value!r}")
    n = round(duration_s / dt_s)
    if n < 16:
        raise RecordError(f"synthetic record: {duration_s} s at dt {dt_s} s is fewer than "
                          "16 samples")
    fs = 1.0 / dt_s
    noise = np.random.default_rng(seed).standard_normal(n)
    kanai_tajimi = signal.bilinear(
        [2 * GROUND_ZETA * GROUND_OMEGA_RADPS, GROUND_OMEGA_RADPS**2],
        [1.0, 2 * GROUND_ZETA * GROUND_OMEGA_RADPS, GROUND_OMEGA_RADPS**2], fs)
    highpass = signal.bilinear(
        [1.0, 0.0, 0.0], [1.0, 2 * HIGHPASS_ZETA * HIGHPASS_OMEGA_RADPS,
                          HIGHPASS_OMEGA_RADPS**2], fs)
    filtered = signal.lfilter(*highpass, signal.lfilter(*kanai_tajimi, noise))
    accel = filtered * jennings_envelope(np.arange(n) * dt_s, duration_s)
    baseline = signal.butter(BASELINE_HIGHPASS_ORDER, BASELINE_HIGHPASS_HZ, "highpass", fs=fs,
                             output="sos")
    accel = signal.sosfiltfilt(baseline, accel)
    accel *= pga_mps2 / np.max(np.abs(accel))
    t1 = ENVELOPE_RISE_FRACTION * duration_s
    t2 = ENVELOPE_STRONG_FRACTION * duration_s
    metadata = dict(
        format="synthetic",
        synthetic=True,
        path=None,
        event="SYNTHETIC ground motion (Kanai-Tajimi filtered white noise; NOT a real "
              "earthquake)",
        station="SYNTHETIC",
        component="SYNTHETIC",
        units_in_file="m/s^2",
        npts=n,
        dt_s=dt_s,
        header_lines=[
            "SYNTHETIC ground motion - not a recorded earthquake",
            f"Kanai-Tajimi w_g={GROUND_OMEGA_RADPS:.4f} rad/s zeta_g={GROUND_ZETA}, "
            f"Clough-Penzien w_f={HIGHPASS_OMEGA_RADPS:.4f} rad/s zeta_f={HIGHPASS_ZETA}, "
            f"zero-phase Butterworth high-pass {BASELINE_HIGHPASS_HZ} Hz "
            f"order {BASELINE_HIGHPASS_ORDER}",
            f"Jennings envelope t1={t1:g} s t2={t2:g} s, seed={seed}, PGA={pga_mps2} m/s^2",
        ],
        generator=dict(
            method="Kanai-Tajimi + Clough-Penzien filtered white noise, Jennings envelope, "
                   "zero-phase Butterworth high-pass",
            seed=seed, duration_s=duration_s, pga_mps2=pga_mps2, dt_s=dt_s,
            ground_omega_radps=GROUND_OMEGA_RADPS, ground_zeta=GROUND_ZETA,
            highpass_omega_radps=HIGHPASS_OMEGA_RADPS, highpass_zeta=HIGHPASS_ZETA,
            baseline_highpass_hz=BASELINE_HIGHPASS_HZ,
            baseline_highpass_order=BASELINE_HIGHPASS_ORDER,
            envelope_t1_s=t1, envelope_t2_s=t2, rng="numpy.random.default_rng (PCG64)",
        ),
    )
    return Record(accel_mps2=accel, dt_s=dt_s, metadata=metadata)


def jennings_envelope(time_s: np.ndarray, duration_s: float) -> np.ndarray:
    """Jennings-type envelope (module docstring) for a record of ``duration_s`` [s].

    Rises as (t/t1)^2 to ``t1 = 0.1 T``, stays 1 to ``t2 = 0.35 T``, then decays
    exponentially to :data:`ENVELOPE_END_LEVEL` at ``T``.  Dimensionless.
    """
    t = np.asarray(time_s, dtype=np.float64)
    t1 = ENVELOPE_RISE_FRACTION * duration_s
    t2 = ENVELOPE_STRONG_FRACTION * duration_s
    decay = -math.log(ENVELOPE_END_LEVEL) / (duration_s - t2)
    return np.where(t < t1, (t / t1) ** 2,
                    np.where(t <= t2, 1.0, np.exp(-decay * (t - t2))))
