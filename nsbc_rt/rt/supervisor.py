"""The safety supervisor: every sample, before the drive is written.

:func:`supervise` checks one sample of the hard loop and returns a bit field of
``FAULT_*`` flags (0: all well).  The loop calls it after the controller step
and *before* ``driver.write``: a command that fails a check is never written,
the loop writes the ramp-down of :mod:`nsbc_rt.rt.ramp` instead.

==================  ==========================================================
flag                trips when (this sample; names are ``SupervisorLimits`` fields)
==================  ==========================================================
``DRIVE_STROKE``    ``|u| + d_stop > drive_stroke_m``, where ``d_stop`` is the distance the
                    ramp-down needs to stop when the command moves outward,
                    ``du^2 / (2 ramp_accel T^2) + |du|`` with ``du = u[k] - u[k-1]``
                    (so a ramp started by a trip never leaves the stroke)
``DRIVE_VELOCITY``  ``|u[k] - u[k-1]| / T > drive_velocity_mps``
``DRIVE_ACCEL``     ``|u[k] - 2 u[k-1] + u[k-2]| / T^2 > drive_accel_mps2``
``SENSOR_TIMEOUT``  ``sensor_timeout_samples`` samples in a row without a new reading
``SENSOR_NAN``      table acceleration or displacement is NaN or infinite
``SENSOR_RANGE``    ``|a| >= accel_range_mps2`` or ``|d| >= disp_range_m`` (a reading
                    at full scale counts as saturated)
``OVERRUN``         ``max_consecutive_overruns`` overrun cycles in a row
``DIVERGENCE``      one of the three rules below, or sigma not finite while the
                    sensors are
``SENSOR_STUCK``    the accelerometer gives bit-identical new readings
                    ``sensor_stuck_samples`` times in a row while the command
                    moves (a noisy sensor never does; a stuck one that keeps
                    counting is finite and in range, so nothing else sees it)
==================  ==========================================================

A limit equal to the value does not trip (except the sensor ranges).  A
non-finite command fails all three drive checks.  ``u[k-1]`` and ``u[k-2]`` are
the commands of the two previous calls, 0 after :meth:`Supervisor.reset` (the
drive is zero before a run).

Divergence detector
-------------------
NSBC feeds ``sigma = table accel - model accel`` back through ``K_sigma``.  When
the linear model is too far from the table (the paper's Fig. 15: LM1 on the real
table) this loop goes unstable near its phase crossover, 10-17 Hz on the paper's
table for a delay mismatch: sigma and the drive oscillate and grow.  The table's
displacement loop rolls off above ~1.5 Hz, so at those frequencies the table
moves 20-50 times less than the drive: sigma and the drive's acceleration see
the instability long before the table displacement nears its stroke.  A healthy run
with a sliding specimen has a large sigma too (stick-slip jumps of several
m/s^2), but bounded and following the reference.  With ``T`` the sample period,
``EMA_tau(x)`` the exponential mean ``m += (1 - exp(-T/tau)) (x - m)`` and
``tau = divergence_window_s``:

1. *sigma level*: ``P = EMA_tau(sigma^2)`` against the reference's peak envelope
   ``R = max(|r_acc|, R exp(-T / divergence_release_s))`` [m/s^2]; trips when
   ``sqrt(P) > max(divergence_floor_mps2, divergence_ratio * R)``.
2. *drive level*: ``Q = EMA_tau((u[k] - 2 u[k-1] + u[k-2])^2 / T^4)``, the short
   rms of the command's acceleration; trips when ``sqrt(Q) > drive_level_mps2``.
3. *growth*: ``E_j``, the mean of sigma^2 over window j of ``growth_window_s``;
   a window grows if ``E_j > growth_factor E_(j-1)`` and
   ``sqrt(E_j) > growth_floor_mps2``; ``growth_windows`` growing windows in a row
   trip (a sustained exponential growth, whatever the reference does).

On the paper's Kobe runs (NSBC/LM1, NSBC/LM1.5 and IBC/LM1 at 10-100 %, 1 kHz)
the defaults leave these margins: sigma level <= 0.68 of its threshold (IBC,
whose sigma is large because nothing corrects the model error; NSBC <= 0.2),
drive level <= 0.43, growth <= 3 of 6 windows.  Non-finite samples are skipped
by the averages, so they never turn NaN.

Two implementations of the check: :func:`supervise` (numba) and
:func:`supervise_reference` (plain Python, same arithmetic); the tests compare
them.  :class:`Supervisor` wraps the arrays for the loop and for tests.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from nsbc_rt.config.safety import (  # noqa: F401 - re-exported with the supervisor's names
    SupervisorLimits,
    limits_from_mapping,
)
from nsbc_rt.rt.limits import (  # noqa: F401 - re-exported: the supervisor's public names
    FAULT_DIVERGENCE,
    FAULT_DRIVE_ACCEL,
    FAULT_DRIVE_MASK,
    FAULT_DRIVE_STROKE,
    FAULT_DRIVE_VELOCITY,
    FAULT_NAMES,
    FAULT_OVERRUN,
    FAULT_SENSOR_NAN,
    FAULT_SENSOR_RANGE,
    FAULT_SENSOR_STUCK,
    FAULT_SENSOR_TIMEOUT,
    L_ACC_STEP,
    L_ACCEL_RANGE,
    L_DISP_RANGE,
    L_DIV_ON,
    L_DRIVE_LEVEL2,
    L_EMA,
    L_FLOOR2,
    L_GROWTH,
    L_GROWTH_FLOOR2,
    L_GROWTH_WINDOWS,
    L_OVERRUNS,
    L_RAMP_ACC_STEP,
    L_RATIO2,
    L_RELEASE,
    L_STROKE,
    L_STUCK,
    L_TIMEOUT,
    L_VEL_STEP,
    L_WINDOW,
    LIMITS_SIZE,
    RAMP_FATAL_MASK,
    S_DRIVE_LEVEL_MAX,
    S_DRIVE_POWER,
    S_GROWING,
    S_GROWING_MAX,
    S_LAST_ACCEL,
    S_LATCHED,
    S_LEVEL_MAX,
    S_NO_READING,
    S_OVERRUNS,
    S_PREV1,
    S_PREV2,
    S_REF_ENV,
    S_SAMPLE,
    S_SIGMA_POWER,
    S_STUCK_COUNT,
    S_TRIP0,
    S_TRIP_FLAGS,
    S_TRIP_SAMPLE,
    S_WIN_COUNT,
    S_WIN_LAST,
    S_WIN_SUM,
    STATE_SIZE,
    TRIP_FIELDS,
    describe_flags,
    limits_array,
)


# --------------------------------------------------------------------------- the kernel
@njit(cache=True, nogil=True)
def supervise(state: np.ndarray, limits: np.ndarray, table_accel: float, table_disp: float,
              drive: float, sigma: float, reference_accel: float, new_reading: bool,
              overrun: int) -> int:
    """Check one sample; return its ``FAULT_*`` bit field (0: all well).

    Real-time: no allocation, no I/O, no exceptions; updates ``state`` in place.

    Parameters
    ----------
    state
        float64[STATE_SIZE] (layout ``S_*``): zeros after a reset, except
        ``S_TRIP_SAMPLE = -1``.
    limits
        float64[LIMITS_SIZE] from :func:`~nsbc_rt.rt.limits.limits_array`.
    table_accel, table_disp
        Sensor readings of this sample [m/s^2, m].
    drive
        The command about to be written, u[k] [m].
    sigma
        Nonlinear signal of this sample [m/s^2] (0 where it is not computed).
    reference_accel
        Reference acceleration of this sample [m/s^2].
    new_reading
        True if the sensors delivered a new reading for this sample.
    overrun
        0 if the previous cycle ended in time, else >= 1 (the pacer's count of
        consecutive overruns may be passed as it is).

    Returns
    -------
    int
        ``FAULT_*`` bit field of this sample.
    """
    flags = 0
    # ---- the command, before it is written
    dv = drive - state[S_PREV1]
    da = dv - (state[S_PREV1] - state[S_PREV2])
    reach = abs(drive)
    if dv * drive > 0.0:  # moving outward: the ramp-down still travels until it stops
        reach += dv * dv / (2.0 * limits[L_RAMP_ACC_STEP]) + abs(dv)
    if not reach <= limits[L_STROKE]:
        flags |= FAULT_DRIVE_STROKE
    if not abs(dv) <= limits[L_VEL_STEP]:
        flags |= FAULT_DRIVE_VELOCITY
    if not abs(da) <= limits[L_ACC_STEP]:
        flags |= FAULT_DRIVE_ACCEL
    state[S_PREV2] = state[S_PREV1]
    state[S_PREV1] = drive
    # ---- sensors
    if new_reading:
        state[S_NO_READING] = 0.0
    else:
        state[S_NO_READING] += 1.0
    if state[S_NO_READING] >= limits[L_TIMEOUT]:
        flags |= FAULT_SENSOR_TIMEOUT
    sensors_finite = math.isfinite(table_accel) and math.isfinite(table_disp)
    if not sensors_finite:
        flags |= FAULT_SENSOR_NAN
    elif abs(table_accel) >= limits[L_ACCEL_RANGE] or abs(table_disp) >= limits[L_DISP_RANGE]:
        flags |= FAULT_SENSOR_RANGE
    if new_reading and sensors_finite:
        if table_accel != state[S_LAST_ACCEL]:
            state[S_STUCK_COUNT] = 0.0
        elif dv != 0.0:  # a noisy sensor never repeats itself while the table is driven
            state[S_STUCK_COUNT] += 1.0
        state[S_LAST_ACCEL] = table_accel
    if state[S_STUCK_COUNT] >= limits[L_STUCK]:
        flags |= FAULT_SENSOR_STUCK
    # ---- loop timing
    if overrun > 0:
        state[S_OVERRUNS] += 1.0
        if overrun > state[S_OVERRUNS]:
            state[S_OVERRUNS] = overrun
    else:
        state[S_OVERRUNS] = 0.0
    if state[S_OVERRUNS] >= limits[L_OVERRUNS]:
        flags |= FAULT_OVERRUN
    # ---- divergence
    threshold2 = limits[L_FLOOR2]
    if limits[L_DIV_ON] != 0.0:
        a = limits[L_EMA]
        if math.isfinite(reference_accel):
            envelope = state[S_REF_ENV] * limits[L_RELEASE]
            if abs(reference_accel) > envelope:
                envelope = abs(reference_accel)
            state[S_REF_ENV] = envelope
        scaled2 = limits[L_RATIO2] * state[S_REF_ENV] * state[S_REF_ENV]
        if scaled2 > threshold2:
            threshold2 = scaled2
        if math.isfinite(da):
            state[S_DRIVE_POWER] = a * state[S_DRIVE_POWER] + (1.0 - a) * (da * da)
        if math.isfinite(sigma):
            sigma2 = sigma * sigma
            state[S_SIGMA_POWER] = a * state[S_SIGMA_POWER] + (1.0 - a) * sigma2
            state[S_WIN_SUM] += sigma2
            state[S_WIN_COUNT] += 1.0
            if state[S_WIN_COUNT] >= limits[L_WINDOW]:
                energy = state[S_WIN_SUM] / state[S_WIN_COUNT]
                if (energy > limits[L_GROWTH] * state[S_WIN_LAST]
                        and energy > limits[L_GROWTH_FLOOR2]):
                    state[S_GROWING] += 1.0
                else:
                    state[S_GROWING] = 0.0
                state[S_WIN_LAST] = energy
                state[S_WIN_SUM] = 0.0
                state[S_WIN_COUNT] = 0.0
                if state[S_GROWING] > state[S_GROWING_MAX]:
                    state[S_GROWING_MAX] = state[S_GROWING]
        elif sensors_finite:
            flags |= FAULT_DIVERGENCE
        level = state[S_SIGMA_POWER] / threshold2
        if level > state[S_LEVEL_MAX]:
            state[S_LEVEL_MAX] = level
        drive_level = state[S_DRIVE_POWER] / limits[L_DRIVE_LEVEL2]
        if drive_level > state[S_DRIVE_LEVEL_MAX]:
            state[S_DRIVE_LEVEL_MAX] = drive_level
        if level > 1.0 or drive_level > 1.0 or state[S_GROWING] >= limits[L_GROWTH_WINDOWS]:
            flags |= FAULT_DIVERGENCE
    # ---- latch; the first trip's values
    if flags != 0:
        state[S_LATCHED] = float(int(state[S_LATCHED]) | flags)
        if state[S_TRIP_SAMPLE] < 0.0:
            state[S_TRIP_SAMPLE] = state[S_SAMPLE]
            state[S_TRIP_FLAGS] = flags
            state[S_TRIP0] = table_accel
            state[S_TRIP0 + 1] = table_disp
            state[S_TRIP0 + 2] = drive
            state[S_TRIP0 + 3] = dv
            state[S_TRIP0 + 4] = da
            state[S_TRIP0 + 5] = sigma
            state[S_TRIP0 + 6] = reference_accel
            state[S_TRIP0 + 7] = state[S_NO_READING]
            state[S_TRIP0 + 8] = state[S_OVERRUNS]
            state[S_TRIP0 + 9] = state[S_SIGMA_POWER]
            state[S_TRIP0 + 10] = threshold2
            state[S_TRIP0 + 11] = state[S_DRIVE_POWER]
            state[S_TRIP0 + 12] = state[S_GROWING]
    state[S_SAMPLE] += 1.0
    return flags


@njit(cache=True, nogil=True)
def supervise_block(state: np.ndarray, limits: np.ndarray, table_accel: np.ndarray,
                    table_disp: np.ndarray, drive: np.ndarray, sigma: np.ndarray,
                    reference_accel: np.ndarray, new_reading: np.ndarray,
                    overrun: np.ndarray, flags_out: np.ndarray) -> None:
    """Step :func:`supervise` over whole arrays (offline replay of a run).

    ``new_reading`` is bool, ``overrun`` and ``flags_out`` int64, all of one length.
    """
    for k in range(drive.shape[0]):
        flags_out[k] = supervise(state, limits, table_accel[k], table_disp[k], drive[k],
                                 sigma[k], reference_accel[k], new_reading[k], overrun[k])


def supervise_reference(state: np.ndarray, limits: np.ndarray, table_accel: float,
                        table_disp: float, drive: float, sigma: float,
                        reference_accel: float, new_reading: bool, overrun: int) -> int:
    """Plain-Python reference of :func:`supervise` (same arithmetic, same order)."""
    lim = [float(v) for v in limits]
    s = [float(v) for v in state]
    flags = 0
    dv = drive - s[S_PREV1]
    da = dv - (s[S_PREV1] - s[S_PREV2])
    reach = abs(drive)
    if dv * drive > 0.0:
        reach += dv * dv / (2.0 * lim[L_RAMP_ACC_STEP]) + abs(dv)
    for value, limit, flag in ((reach, L_STROKE, FAULT_DRIVE_STROKE),
                               (dv, L_VEL_STEP, FAULT_DRIVE_VELOCITY),
                               (da, L_ACC_STEP, FAULT_DRIVE_ACCEL)):
        if not abs(value) <= lim[limit]:
            flags |= flag
    s[S_PREV2], s[S_PREV1] = s[S_PREV1], drive
    s[S_NO_READING] = 0.0 if new_reading else s[S_NO_READING] + 1.0
    if s[S_NO_READING] >= lim[L_TIMEOUT]:
        flags |= FAULT_SENSOR_TIMEOUT
    sensors_finite = math.isfinite(table_accel) and math.isfinite(table_disp)
    if not sensors_finite:
        flags |= FAULT_SENSOR_NAN
    elif abs(table_accel) >= lim[L_ACCEL_RANGE] or abs(table_disp) >= lim[L_DISP_RANGE]:
        flags |= FAULT_SENSOR_RANGE
    if new_reading and sensors_finite:
        if table_accel != s[S_LAST_ACCEL]:
            s[S_STUCK_COUNT] = 0.0
        elif dv != 0.0:
            s[S_STUCK_COUNT] += 1.0
        s[S_LAST_ACCEL] = table_accel
    if s[S_STUCK_COUNT] >= lim[L_STUCK]:
        flags |= FAULT_SENSOR_STUCK
    s[S_OVERRUNS] = max(s[S_OVERRUNS] + 1.0, float(overrun)) if overrun > 0 else 0.0
    if s[S_OVERRUNS] >= lim[L_OVERRUNS]:
        flags |= FAULT_OVERRUN
    threshold2 = lim[L_FLOOR2]
    if lim[L_DIV_ON] != 0.0:
        a = lim[L_EMA]
        if math.isfinite(reference_accel):
            s[S_REF_ENV] = max(abs(reference_accel), s[S_REF_ENV] * lim[L_RELEASE])
        threshold2 = max(threshold2, lim[L_RATIO2] * s[S_REF_ENV] * s[S_REF_ENV])
        if math.isfinite(da):
            s[S_DRIVE_POWER] = a * s[S_DRIVE_POWER] + (1.0 - a) * (da * da)
        if math.isfinite(sigma):
            sigma2 = sigma * sigma
            s[S_SIGMA_POWER] = a * s[S_SIGMA_POWER] + (1.0 - a) * sigma2
            s[S_WIN_SUM] += sigma2
            s[S_WIN_COUNT] += 1.0
            if s[S_WIN_COUNT] >= lim[L_WINDOW]:
                energy = s[S_WIN_SUM] / s[S_WIN_COUNT]
                growing = (energy > lim[L_GROWTH] * s[S_WIN_LAST]
                           and energy > lim[L_GROWTH_FLOOR2])
                s[S_GROWING] = s[S_GROWING] + 1.0 if growing else 0.0
                s[S_WIN_LAST], s[S_WIN_SUM], s[S_WIN_COUNT] = energy, 0.0, 0.0
                s[S_GROWING_MAX] = max(s[S_GROWING_MAX], s[S_GROWING])
        elif sensors_finite:
            flags |= FAULT_DIVERGENCE
        level = s[S_SIGMA_POWER] / threshold2
        s[S_LEVEL_MAX] = max(s[S_LEVEL_MAX], level)
        drive_level = s[S_DRIVE_POWER] / lim[L_DRIVE_LEVEL2]
        s[S_DRIVE_LEVEL_MAX] = max(s[S_DRIVE_LEVEL_MAX], drive_level)
        if level > 1.0 or drive_level > 1.0 or s[S_GROWING] >= lim[L_GROWTH_WINDOWS]:
            flags |= FAULT_DIVERGENCE
    if flags:
        s[S_LATCHED] = float(int(s[S_LATCHED]) | flags)
        if s[S_TRIP_SAMPLE] < 0.0:
            s[S_TRIP_SAMPLE], s[S_TRIP_FLAGS] = s[S_SAMPLE], float(flags)
            s[S_TRIP0:] = (table_accel, table_disp, drive, dv, da, sigma, reference_accel,
                           s[S_NO_READING], s[S_OVERRUNS], s[S_SIGMA_POWER], threshold2,
                           s[S_DRIVE_POWER], s[S_GROWING])
    s[S_SAMPLE] += 1.0
    state[:] = s
    return flags


# --------------------------------------------------------------------------- the loop's object
class Supervisor:
    """The per-sample safety checks with their state, for the loop and for tests.

    Parameters
    ----------
    limits
        Validated ``[safety]`` limits (see
        :func:`~nsbc_rt.config.safety.limits_from_mapping`); ``None``: the defaults.
    sample_rate_hz
        Loop rate fs [Hz].
    kernel
        ``"numba"`` (compiled, default) or ``"python"`` (reference).
    """

    #: flags that still count while ramping down
    ramp_fatal_mask = RAMP_FATAL_MASK

    def __init__(self, limits: SupervisorLimits | None, sample_rate_hz: float,
                 kernel: str = "numba"):
        if kernel not in ("numba", "python"):
            raise ValueError(f"kernel must be 'numba' or 'python', not {kernel!r}")
        self.limits = limits if limits is not None else SupervisorLimits()
        self.sample_rate_hz = float(sample_rate_hz)
        self.limits_array = limits_array(self.limits, self.sample_rate_hz)
        self.state = np.zeros(STATE_SIZE)
        self.kernel = kernel
        self._check = supervise if kernel == "numba" else supervise_reference
        self.reset()

    def reset(self) -> None:
        """Back to the start of a run: drive at rest, counters and averages zero, no trip."""
        self.state[:] = 0.0
        self.state[S_TRIP_SAMPLE] = -1.0

    def check(self, table_accel: float, table_disp: float, drive: float, sigma: float,
              reference_accel: float, new_reading: bool, overrun: int) -> int:
        """Check one sample before ``drive`` is written; return its ``FAULT_*`` flags.

        Real-time: no allocation beyond the returned int (see :func:`supervise`).
        """
        return self._check(self.state, self.limits_array, table_accel, table_disp, drive,
                           sigma, reference_accel, bool(new_reading), int(overrun))

    def run(self, table_accel: np.ndarray, table_disp: np.ndarray, drive: np.ndarray,
            sigma: np.ndarray, reference_accel: np.ndarray,
            new_reading: np.ndarray | None = None,
            overrun: np.ndarray | None = None) -> np.ndarray:
        """Replay recorded arrays through the checks; return the int64 flags per sample.

        Offline; continues the state.  ``new_reading`` defaults to all True,
        ``overrun`` to all 0.
        """
        arrays = [np.ascontiguousarray(a, dtype=np.float64)
                  for a in (table_accel, table_disp, drive, sigma, reference_accel)]
        n = arrays[0].shape[0]
        reading = np.ones(n, dtype=np.bool_) if new_reading is None else \
            np.ascontiguousarray(new_reading, dtype=np.bool_)
        late = np.zeros(n, dtype=np.int64) if overrun is None else \
            np.ascontiguousarray(overrun, dtype=np.int64)
        if any(a.shape != (n,) for a in (*arrays, reading, late)):
            raise ValueError("all arrays must be 1-D of equal length")
        flags = np.zeros(n, dtype=np.int64)
        if self.kernel == "numba":
            supervise_block(self.state, self.limits_array, *arrays, reading, late, flags)
        else:
            for k in range(n):
                flags[k] = supervise_reference(
                    self.state, self.limits_array, *(float(a[k]) for a in arrays),
                    bool(reading[k]), int(late[k]))
        return flags

    # ------------------------------------------------------------------ not per sample
    @property
    def tripped(self) -> bool:
        """True once any flag has been raised since :meth:`reset`."""
        return bool(self.state[S_TRIP_SAMPLE] >= 0.0)

    @property
    def latched(self) -> int:
        """OR of every flag raised since :meth:`reset`."""
        return int(self.state[S_LATCHED])

    def trip_info(self) -> dict[str, Any]:
        """What tripped first since :meth:`reset`, when, and the values ({} if nothing).

        Keys: ``trip_sample`` (samples checked since the reset), ``trip_time_s``,
        ``trip_flags`` (bit field), ``trip_faults`` (names), then ``TRIP_FIELDS``
        in their units.  Non-finite values are given as ``"nan"``, ``"inf"``,
        ``"-inf"`` (JSON-safe).  Not real-time (allocates).
        """
        if not self.tripped:
            return {}
        s = self.state
        fs = self.sample_rate_hz
        values = [float(v) for v in s[S_TRIP0:S_TRIP0 + len(TRIP_FIELDS)]]
        values[3] *= fs                                  # step -> m/s
        values[4] *= fs * fs                             # second difference -> m/s^2
        values[9] = math.sqrt(values[9])                 # mean squares -> rms
        values[10] = math.sqrt(values[10])
        values[11] = math.sqrt(values[11]) * fs * fs
        info: dict[str, Any] = {"trip_sample": int(s[S_TRIP_SAMPLE]),
                                "trip_time_s": float(s[S_TRIP_SAMPLE]) / fs,
                                "trip_flags": int(s[S_TRIP_FLAGS]),
                                "trip_faults": describe_flags(int(s[S_TRIP_FLAGS]))}
        for name, value in zip(TRIP_FIELDS, values, strict=True):
            counter = name in ("samples_without_reading", "consecutive_overruns",
                               "growing_windows")
            info[name] = int(value) if counter else (
                value if math.isfinite(value) else repr(value))
        return info

    def statistics(self) -> dict[str, float]:
        """Peaks of the divergence statistics since :meth:`reset` (a run's margins).

        ``sigma_level_ratio``: largest sigma rms / its threshold (rule 1 trips
        above 1); ``drive_level_ratio``: largest command-acceleration rms /
        ``drive_level_mps2`` (rule 2); ``growth_ratio``: longest run of growing
        windows / ``growth_windows`` (rule 3 trips at 1); ``growing_windows``.
        """
        growing = float(self.state[S_GROWING_MAX])
        return {"sigma_level_ratio": math.sqrt(float(self.state[S_LEVEL_MAX])),
                "drive_level_ratio": math.sqrt(float(self.state[S_DRIVE_LEVEL_MAX])),
                "growth_ratio": growing / self.limits.growth_windows,
                "growing_windows": growing}
