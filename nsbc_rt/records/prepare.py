"""Turn a record into the reference the loop runs on (design time).

The steps, in this order, each logged with its parameters in
``PreparedReference.metadata["steps"]``:

1. ``window``: keep ``config.window_s = (start, end)`` [s], half-open
   ``start <= t < end`` (``end=None``: to the end of the record);
2. ``remove_mean`` (``config.baseline = "mean"``, zeroth-order baseline) or
   ``remove_linear`` (``"linear"``: the least-squares line,
   :func:`scipy.signal.detrend`);
3. ``taper``: half-cosine ramps of ``config.taper_s`` [s] at both ends, from an
   exact zero at the first and last sample;
4. ``pad``: ``config.pad_before_s`` / ``config.pad_after_s`` [s] of zeros;
5. ``bandpass`` (only if ``config.bandpass_hz``): zero-phase Butterworth of
   order ``config.bandpass_order`` (:func:`scipy.signal.sosfiltfilt` without
   extension padding, so its amplitude response is squared and its phase
   zero), corners in Hz, a 0 corner leaves that side open (pure low- or
   high-pass).  It runs on the tapered, zero-padded record, as usual for
   acausal filters (Boore 2005): filtering the window itself (which may start
   or end in strong motion) would put the filter's end transients into the
   velocity and displacement;
6. ``resample``: :func:`scipy.signal.resample_poly` by the rational factor
   ``up/down = dt * sample_rate_hz`` (its Kaiser-windowed FIR is the
   anti-aliasing / anti-imaging filter); skipped if the factor is 1;
7. ``scale``: multiply by ``scale`` (with ``config.target_pga_mps2``, first by
   ``target / PGA`` so that scale 1.0 means that PGA);
8. ``rest_correction``: integrate to velocity and displacement (trapezoid) and
   subtract the quintic baseline correction of :func:`integrate_to_rest`, so
   that velocity and displacement start and end at rest exactly.

The returned acceleration is the corrected one; it, the velocity and the
displacement are mutually consistent (velocity is the trapezoid integral of the
acceleration, displacement that of the velocity, both from 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, NamedTuple

import numpy as np
from scipy import integrate, signal

from nsbc_rt.config import ReferenceConfig
from nsbc_rt.errors import RecordError
from nsbc_rt.records import Record

#: largest numerator/denominator accepted for the resampling ratio dt * fs
MAX_RESAMPLE_TERM = 1000

#: relative tolerance on dt * fs being that rational number
RESAMPLE_RATIO_RTOL = 1e-9

#: the FIR window resample_poly designs its anti-aliasing filter with
RESAMPLE_WINDOW = ("kaiser", 5.0)


@dataclass(frozen=True, eq=False)
class PreparedReference:
    """A reference at the loop rate, at rest at both ends.

    Attributes
    ----------
    accel_mps2, vel_mps, disp_m
        Corrected acceleration [m/s^2], velocity [m/s] and displacement [m]
        at ``sample_rate_hz``; read-only float64 arrays of equal length.
        ``vel_mps`` and ``disp_m`` are 0 at the first and last sample.
    sample_rate_hz
        Loop rate [Hz]; sample ``k`` is at ``t = k / sample_rate_hz`` [s].
    scale
        Factor applied to the record (1.0 = 100 %).
    correction_mps2
        The baseline correction that was subtracted from the acceleration
        [m/s^2] (uncorrected = ``accel_mps2 + correction_mps2``).
    metadata
        ``record`` (the record's metadata), ``steps`` (list of dicts, one per
        processing step with its parameters), ``sample_rate_hz``, ``scale``,
        ``record_time_at_start_s`` (record time [s] of sample 0; negative when
        padded before), ``synthetic`` (True if the record is synthetic).
    """

    accel_mps2: np.ndarray
    vel_mps: np.ndarray
    disp_m: np.ndarray
    sample_rate_hz: float
    scale: float
    correction_mps2: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("accel_mps2", "vel_mps", "disp_m", "correction_mps2"):
            array = np.array(getattr(self, name), dtype=np.float64, copy=True)
            array.flags.writeable = False
            object.__setattr__(self, name, array)

    @property
    def n_samples(self) -> int:
        """Number of samples."""
        return int(self.accel_mps2.size)

    @property
    def duration_s(self) -> float:
        """Length ``n_samples / sample_rate_hz`` [s]."""
        return self.n_samples / self.sample_rate_hz

    def time_s(self) -> np.ndarray:
        """Sample times [s] from 0."""
        return np.arange(self.n_samples) / self.sample_rate_hz


class RestIntegration(NamedTuple):
    """Result of :func:`integrate_to_rest` (all arrays of the input's length)."""

    accel_mps2: np.ndarray
    vel_mps: np.ndarray
    disp_m: np.ndarray
    correction_mps2: np.ndarray
    vel_end_before_mps: float
    disp_end_before_m: float


def prepare_reference(record: Record, sample_rate_hz: float, scale: float = 1.0,
                      config: ReferenceConfig | None = None) -> PreparedReference:
    """Prepare ``record`` as the loop's reference (steps in the module docstring).

    Parameters
    ----------
    record
        The record as read.
    sample_rate_hz
        Loop rate [Hz].
    scale
        Amplitude factor (e.g. 0.8 for "80 %").
    config
        Window, taper and padding; ``ReferenceConfig()`` if ``None``.

    Returns
    -------
    PreparedReference

    Raises
    ------
    RecordError
        If the window lies outside the record, the tapers do not fit in it, or
        ``dt * sample_rate_hz`` is not a ratio of integers <= 1000.
    """
    return reference_from_arrays(record.accel_mps2, sample_rate_hz, dt_s=record.dt_s,
                                 scale=scale, config=config, metadata=record.metadata)


def reference_from_arrays(accel_mps2: np.ndarray, sample_rate_hz: float, *,
                          dt_s: float | None = None, scale: float = 1.0,
                          config: ReferenceConfig | None = None,
                          metadata: dict[str, Any] | None = None) -> PreparedReference:
    """Prepare a raw acceleration array as the loop's reference.

    Parameters
    ----------
    accel_mps2
        Acceleration [m/s^2], 1-D.
    sample_rate_hz
        Loop rate [Hz].
    dt_s
        Step of ``accel_mps2`` [s]; ``None``: already at the loop rate.
    scale
        Amplitude factor.
    config
        Window, taper and padding; ``ReferenceConfig()`` if ``None``.
    metadata
        The record's metadata, kept as ``metadata["record"]`` (and ``path``
        names the source in messages).

    Returns
    -------
    PreparedReference

    Raises
    ------
    RecordError
        As :func:`prepare_reference`, and for a non-finite or empty input or
        non-positive rates.
    """
    config = ReferenceConfig() if config is None else config
    record_meta = dict(metadata or {})
    source = record_meta.get("path")
    source = None if source is None else str(source)
    fs = _positive(sample_rate_hz, "sample_rate_hz", source)
    dt = 1.0 / fs if dt_s is None else _positive(dt_s, "dt_s", source)
    scale = float(scale)
    if not math.isfinite(scale):
        raise RecordError(f"scale must be finite, not {scale!r}", file=source)
    accel = np.asarray(accel_mps2, dtype=np.float64)
    if accel.ndim != 1 or accel.size == 0 or not np.all(np.isfinite(accel)):
        raise RecordError("acceleration must be a non-empty 1-D array of finite numbers",
                          file=source)
    steps: list[dict[str, Any]] = []

    # 1. window
    start_s, end_s = config.window_s
    duration = accel.size * dt
    first = math.ceil(start_s / dt - 1e-9)
    last = accel.size if end_s is None else math.ceil(end_s / dt - 1e-9)
    if start_s < 0 or first >= accel.size:
        raise RecordError(f"window start {start_s} s is not inside the record "
                          f"(0 to {duration:g} s)", file=source)
    clipped = last > accel.size
    last = min(last, accel.size)  # "the first 30 s" of a shorter record is all of it
    if last - first < 2:
        raise RecordError(f"window {config.window_s} s holds fewer than 2 samples",
                          file=source)
    accel = accel[first:last].copy()
    steps.append(dict(step="window", start_s=start_s, end_s=end_s,
                      first_sample=first, n_samples=int(accel.size),
                      clipped_to_record_end=clipped))

    # 2. baseline
    if config.baseline == "linear":
        trend = accel - signal.detrend(accel, type="linear")
        accel = accel - trend
        steps.append(dict(step="remove_linear", start_mps2=float(trend[0]),
                          end_mps2=float(trend[-1])))
    else:
        mean = float(np.mean(accel))
        accel -= mean
        steps.append(dict(step="remove_mean", mean_mps2=mean))

    # 3. cosine tapers
    n_taper = round(config.taper_s / dt)
    if 2 * n_taper > accel.size:
        raise RecordError(f"tapers of {config.taper_s} s at both ends do not fit in the "
                          f"{accel.size * dt:g} s window", file=source)
    if n_taper > 0:
        ramp = 0.5 * (1.0 - np.cos(np.pi * np.arange(n_taper) / n_taper))
        accel[:n_taper] *= ramp
        accel[-n_taper:] *= ramp[::-1]
    steps.append(dict(step="taper", shape="half-cosine", taper_s=config.taper_s,
                      n_samples=n_taper))

    # 4. zero padding
    n_before = round(config.pad_before_s / dt)
    n_after = round(config.pad_after_s / dt)
    accel = np.concatenate([np.zeros(n_before), accel, np.zeros(n_after)])
    steps.append(dict(step="pad", pad_before_s=n_before * dt, pad_after_s=n_after * dt))

    # 5. optional zero-phase band-pass
    if config.bandpass_hz is not None:
        accel = _bandpass(accel, dt, config.bandpass_hz, config.bandpass_order, source)
        steps.append(dict(step="bandpass", method="scipy.signal.sosfiltfilt (Butterworth)",
                          corners_hz=list(config.bandpass_hz), order=config.bandpass_order))

    # 6. resample
    up, down = resample_ratio(dt, fs, source)
    if up != down:
        accel = signal.resample_poly(accel, up, down, window=RESAMPLE_WINDOW)
    steps.append(dict(step="resample", method="scipy.signal.resample_poly", up=up, down=down,
                      window=RESAMPLE_WINDOW, from_dt_s=dt, to_sample_rate_hz=fs,
                      applied=up != down))

    # 7. scale
    factor = scale
    pga_before = float(np.max(np.abs(accel)))
    if config.target_pga_mps2 is not None:
        if pga_before == 0.0:
            raise RecordError("cannot scale to a target PGA: the record is all zeros",
                              file=source)
        factor = scale * config.target_pga_mps2 / pga_before
    accel *= factor
    steps.append(dict(step="scale", scale=scale, target_pga_mps2=config.target_pga_mps2,
                      pga_before_mps2=pga_before, factor=factor))

    # 8. at rest at both ends
    rest = integrate_to_rest(accel, fs)
    steps.append(dict(
        step="rest_correction", method="quintic displacement polynomial (integrate_to_rest)",
        vel_end_before_mps=rest.vel_end_before_mps, disp_end_before_m=rest.disp_end_before_m,
        peak_correction_mps2=float(np.max(np.abs(rest.correction_mps2))),
    ))

    meta = dict(
        record=record_meta,
        steps=steps,
        sample_rate_hz=fs,
        scale=scale,
        record_time_at_start_s=first * dt - n_before * dt,
        synthetic=bool(record_meta.get("synthetic", False)),
    )
    return PreparedReference(accel_mps2=rest.accel_mps2, vel_mps=rest.vel_mps,
                             disp_m=rest.disp_m, sample_rate_hz=fs, scale=scale,
                             correction_mps2=rest.correction_mps2, metadata=meta)


def integrate_to_rest(accel_mps2: np.ndarray, sample_rate_hz: float) -> RestIntegration:
    """Integrate acceleration so velocity and displacement start and end at rest.

    ``v`` and ``d`` are the trapezoid integrals of ``a`` from 0.  The correction
    is the quintic ``p(t)`` with ``p(0) = p'(0) = p''(0) = 0``, ``p(T) = d(T)``,
    ``p'(T) = v(T)``, ``p''(T) = 0`` (``T`` = time of the last sample):
    its acceleration ``p''(t) = alpha*tau*(1-tau) + beta*tau^2*(1-tau)``,
    ``tau = t/T``, is a cubic arc that vanishes at both ends.  ``alpha`` and
    ``beta`` are solved from the *trapezoid* integrals of the two shapes, so that
    ``a_c = a - p''``, ``v_c = trapz(a_c)``, ``d_c = trapz(v_c)`` hold exactly and
    ``v_c``, ``d_c`` are zero at both ends to round-off (the discrete correction
    equals the continuous quintic to O((1/(fs*T))^2) relative).

    Spectrum: the correction is one smooth arc over the whole duration, so its
    Fourier amplitude sits below ~2/T (0.06 Hz for T = 33.5 s, a 30 s window
    with the default 3.5 s of padding) and falls off as f^-2 above (its slope
    jumps at the ends, its value does not).  For the Kobe record's first 30 s
    its energy above 0.1 Hz is below 1e-6 of the record's 0.1-20 Hz energy
    (tested), i.e. it does not change S_f measurably.

    Parameters
    ----------
    accel_mps2
        Acceleration [m/s^2], at least 3 samples.
    sample_rate_hz
        Its sample rate [Hz].

    Returns
    -------
    RestIntegration
        Corrected acceleration [m/s^2], velocity [m/s], displacement [m], the
        subtracted correction [m/s^2], and v(T) [m/s], d(T) [m] before correction.
    """
    accel = np.asarray(accel_mps2, dtype=np.float64)
    if accel.ndim != 1 or accel.size < 3:
        raise RecordError(f"need at least 3 samples to bring to rest, got {accel.size}")
    h = 1.0 / float(sample_rate_hz)
    tau = np.linspace(0.0, 1.0, accel.size)
    shapes = (tau * (1.0 - tau), tau**2 * (1.0 - tau))

    def integrals(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vel = integrate.cumulative_trapezoid(a, dx=h, initial=0.0)
        return vel, integrate.cumulative_trapezoid(vel, dx=h, initial=0.0)

    vel, disp = integrals(accel)
    shape_ends = [integrals(shape) for shape in shapes]
    matrix = np.array([[v[-1] for v, _ in shape_ends], [d[-1] for _, d in shape_ends]])
    alpha, beta = np.linalg.solve(matrix, np.array([vel[-1], disp[-1]]))
    correction = alpha * shapes[0] + beta * shapes[1]
    accel_c = accel - correction
    vel_c, disp_c = integrals(accel_c)
    return RestIntegration(accel_c, vel_c, disp_c, correction, float(vel[-1]), float(disp[-1]))


def _bandpass(accel: np.ndarray, dt: float, corners_hz: tuple[float, float], order: int,
              source: str | None) -> np.ndarray:
    """Zero-phase Butterworth band-, high- or low-pass (a 0 corner is open)."""
    nyquist = 0.5 / dt
    low, high = corners_hz
    if high >= nyquist:
        raise RecordError(f"band-pass upper corner {high} Hz is not below the record's "
                          f"Nyquist frequency {nyquist:g} Hz", file=source)
    if low > 0 and high > 0:
        sos = signal.butter(order, [low, high], btype="bandpass", fs=1.0 / dt, output="sos")
    elif low > 0:
        sos = signal.butter(order, low, btype="highpass", fs=1.0 / dt, output="sos")
    else:
        sos = signal.butter(order, high, btype="lowpass", fs=1.0 / dt, output="sos")
    return signal.sosfiltfilt(sos, accel, padtype=None)


def resample_ratio(dt_s: float, sample_rate_hz: float,
                   source: str | None) -> tuple[int, int]:
    """(up, down) with up/down == dt * fs, both <= MAX_RESAMPLE_TERM."""
    ratio = dt_s * sample_rate_hz
    fraction = Fraction(ratio).limit_denominator(MAX_RESAMPLE_TERM)
    up, down = fraction.numerator, fraction.denominator
    if up == 0 or up > MAX_RESAMPLE_TERM or abs(up / down - ratio) > RESAMPLE_RATIO_RTOL * ratio:
        raise RecordError(
            f"cannot resample from dt = {dt_s} s to {sample_rate_hz} Hz: dt * fs = {ratio!r} is "
            f"not a ratio of integers <= {MAX_RESAMPLE_TERM}", file=source)
    return up, down


def _positive(value: float, name: str, source: str | None) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise RecordError(f"{name} must be a finite positive number, not {value!r}", file=source)
    return value
