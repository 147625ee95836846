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
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numba import njit

from nsbc_rt.errors import ConfigError

# --------------------------------------------------------------------------- fault flags
FAULT_DRIVE_STROKE = 1 << 0     #: the command exceeds the drive stroke (or is not finite)
FAULT_DRIVE_VELOCITY = 1 << 1   #: the command's first difference / T exceeds its limit
FAULT_DRIVE_ACCEL = 1 << 2      #: the command's second difference / T^2 exceeds its limit
FAULT_SENSOR_TIMEOUT = 1 << 3   #: N consecutive samples without a new sensor reading
FAULT_SENSOR_NAN = 1 << 4       #: a sensor value is NaN or infinite
FAULT_SENSOR_RANGE = 1 << 5     #: a sensor value is at or beyond its full-scale range
FAULT_OVERRUN = 1 << 6          #: K consecutive loop overruns
FAULT_DIVERGENCE = 1 << 7       #: the controller is diverging (sigma or the drive)
FAULT_SENSOR_STUCK = 1 << 8     #: the accelerometer repeats one value while the drive moves

#: flag names by bit, lowest first (see :func:`describe_flags`)
FAULT_NAMES = ("DRIVE_STROKE", "DRIVE_VELOCITY", "DRIVE_ACCEL", "SENSOR_TIMEOUT",
               "SENSOR_NAN", "SENSOR_RANGE", "OVERRUN", "DIVERGENCE", "SENSOR_STUCK")
#: flags about the command
FAULT_DRIVE_MASK = FAULT_DRIVE_STROKE | FAULT_DRIVE_VELOCITY | FAULT_DRIVE_ACCEL
#: flags that still mean something while ramping down (the ramp is the command
#: and sigma is no longer computed): the sensors and the loop timing
RAMP_FATAL_MASK = FAULT_SENSOR_TIMEOUT | FAULT_SENSOR_NAN | FAULT_SENSOR_RANGE | FAULT_OVERRUN

# --------------------------------------------------------------------------- array layouts
# limits (per-sample units; see SupervisorLimits.as_array)
(L_STROKE, L_VEL_STEP, L_ACC_STEP, L_TIMEOUT, L_ACCEL_RANGE, L_DISP_RANGE, L_OVERRUNS,
 L_DIV_ON, L_EMA, L_RELEASE, L_FLOOR2, L_RATIO2, L_DRIVE_LEVEL2, L_WINDOW, L_GROWTH,
 L_GROWTH_FLOOR2, L_GROWTH_WINDOWS, L_RAMP_ACC_STEP, L_STUCK) = range(19)
LIMITS_SIZE = 19
# state
(S_PREV1, S_PREV2, S_NO_READING, S_OVERRUNS, S_SIGMA_POWER, S_DRIVE_POWER, S_REF_ENV,
 S_WIN_SUM, S_WIN_COUNT, S_WIN_LAST, S_GROWING, S_SAMPLE, S_LATCHED, S_TRIP_SAMPLE,
 S_TRIP_FLAGS, S_LEVEL_MAX, S_DRIVE_LEVEL_MAX, S_GROWING_MAX, S_STUCK_COUNT,
 S_LAST_ACCEL) = range(20)
#: first of the values stored at the first trip (``TRIP_FIELDS``, as stored)
S_TRIP0 = 20
#: values stored at the first trip, in order (trip_info gives them in these units)
TRIP_FIELDS = ("table_accel_mps2", "table_disp_m", "drive_m", "drive_velocity_mps",
               "drive_accel_mps2", "sigma_mps2", "reference_accel_mps2",
               "samples_without_reading", "consecutive_overruns", "sigma_rms_mps2",
               "sigma_threshold_mps2", "drive_accel_rms_mps2", "growing_windows")
STATE_SIZE = S_TRIP0 + len(TRIP_FIELDS)


# --------------------------------------------------------------------------- limits
@dataclass(frozen=True)
class SupervisorLimits:
    """Safety limits of the hard loop (the ``[safety]`` table of a config).

    Attributes
    ----------
    drive_stroke_m
        Largest |command| [m], inside the table's stroke (0.5 m for the sim plant).
    drive_velocity_mps, drive_accel_mps2
        Largest |command velocity| [m/s] (first difference / T) and |command
        acceleration| [m/s^2] (second difference / T^2).  Healthy NSBC on the
        paper's plant reaches 2.2 m/s and 390 m/s^2 at 100 % Kobe (stick-slip
        spikes pass through K_sigma).
    sensor_timeout_samples
        N: this many samples in a row without a new reading are a fault [-].
    accel_range_mps2, disp_range_m
        Full-scale ranges of the table accelerometer [m/s^2] and displacement
        sensor [m]; a reading at or beyond full scale is a fault.
    max_consecutive_overruns
        K: this many overrun cycles in a row are a fault [-] (the development VM
        stalls for up to ~25 ms about once a second).
    ramp_velocity_mps, ramp_accel_mps2
        Bounds of the ramp-down to zero [m/s, m/s^2], at most the drive limits (so
        the ramp never trips the drive checks).  Started at the drive velocity
        limit, a ramp runs on up to ``drive_velocity_mps^2 / (2 ramp_accel_mps2)``
        (0.09 m by default) before it turns back.
    divergence_enabled
        Run the divergence detector (rules 1-3 of the module docstring).
    divergence_window_s
        tau of the short exponential mean squares P (sigma) and Q (drive) [s].
    divergence_release_s
        Release time constant of the reference's peak envelope R [s].
    divergence_floor_mps2, divergence_ratio
        Rule 1: sigma rms trips above both this floor [m/s^2] and ratio x R [-].
    drive_level_mps2
        Rule 2: the command acceleration's short rms trips above this [m/s^2]
        (healthy NSBC: <= 86 m/s^2 at 100 % Kobe, IBC <= 23).
    growth_window_s, growth_factor, growth_floor_mps2, growth_windows
        Rule 3: window [s] (whole samples); energy ratio between consecutive
        windows that counts as growing [-] (> 1; 1.4 per 50 ms is an amplitude
        growth rate of ln(1.4) / 0.1 s = 3.4 /s); sigma rms below which a window
        never grows [m/s^2]; growing windows in a row that trip [-].
    actuator_force_N
        Force rating of the table's actuator [N]; checked before a run, against
        (table + specimen mass) x peak reference acceleration
        (nsbc_rt/records/capability.py), never per sample.  Unset: not checked.
    """

    drive_stroke_m: float = 0.45
    drive_velocity_mps: float = 3.0
    drive_accel_mps2: float = 1000.0
    sensor_timeout_samples: int = 10
    accel_range_mps2: float = 50.0
    disp_range_m: float = 0.5
    max_consecutive_overruns: int = 20
    ramp_velocity_mps: float = 0.25
    ramp_accel_mps2: float = 50.0
    divergence_enabled: bool = True
    divergence_window_s: float = 0.1
    divergence_release_s: float = 2.0
    divergence_floor_mps2: float = 1.0
    divergence_ratio: float = 6.0
    drive_level_mps2: float = 200.0
    growth_window_s: float = 0.05
    growth_factor: float = 1.4
    growth_floor_mps2: float = 0.3
    growth_windows: int = 6
    sensor_stuck_samples: int = 50
    actuator_force_N: float | None = None

    def as_array(self, sample_rate_hz: float) -> np.ndarray:
        """The limits in the per-sample units of :func:`supervise` (layout ``L_*``).

        Not real-time.  Raises ValueError unless ``sample_rate_hz`` > 0 and finite.
        """
        if not 0.0 < sample_rate_hz < math.inf:
            raise ValueError(f"sample_rate_hz must be > 0, not {sample_rate_hz!r}")
        period = 1.0 / sample_rate_hz
        lim = np.zeros(LIMITS_SIZE)
        lim[L_STROKE] = self.drive_stroke_m
        lim[L_VEL_STEP] = self.drive_velocity_mps * period
        lim[L_ACC_STEP] = self.drive_accel_mps2 * period * period
        lim[L_TIMEOUT] = self.sensor_timeout_samples
        lim[L_ACCEL_RANGE] = self.accel_range_mps2
        lim[L_DISP_RANGE] = self.disp_range_m
        lim[L_OVERRUNS] = self.max_consecutive_overruns
        lim[L_DIV_ON] = 1.0 if self.divergence_enabled else 0.0
        lim[L_EMA] = math.exp(-period / self.divergence_window_s)
        lim[L_RELEASE] = math.exp(-period / self.divergence_release_s)
        lim[L_FLOOR2] = self.divergence_floor_mps2 ** 2
        lim[L_RATIO2] = self.divergence_ratio ** 2
        lim[L_DRIVE_LEVEL2] = (self.drive_level_mps2 * period * period) ** 2
        lim[L_WINDOW] = max(1, round(self.growth_window_s * sample_rate_hz))
        lim[L_GROWTH] = self.growth_factor
        lim[L_GROWTH_FLOOR2] = self.growth_floor_mps2 ** 2
        lim[L_GROWTH_WINDOWS] = self.growth_windows
        lim[L_RAMP_ACC_STEP] = self.ramp_accel_mps2 * period * period
        lim[L_STUCK] = self.sensor_stuck_samples
        return lim


_INTEGER_KEYS = ("sensor_timeout_samples", "max_consecutive_overruns", "growth_windows",
                 "sensor_stuck_samples")


def limits_from_mapping(data: Mapping, file: str, key: str = "safety") -> SupervisorLimits:
    """Validate a ``[safety]`` TOML table into :class:`SupervisorLimits`.

    Every key is optional (the defaults of :class:`SupervisorLimits`).  Not real-time.

    Parameters
    ----------
    data
        The parsed table (``{}`` when the file has none).
    file, key
        Config file and table name, for the error messages.

    Raises
    ------
    ConfigError
        Naming ``key.NAME`` and the file: an unknown key, a value of the wrong
        type, a limit that is not positive and finite, an integer below 1, a
        growth factor <= 1, or a ramp bound above its drive limit.
    """
    if not isinstance(data, Mapping):
        raise ConfigError("must be a table", file=file, key=key)

    def error(name: str, message: str) -> ConfigError:
        return ConfigError(message, file=file, key=f"{key}.{name}")

    defaults = SupervisorLimits()
    names = [f.name for f in fields(SupervisorLimits)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise error(unknown[0], "is not a known key" + (
            f" (unknown keys: {', '.join(unknown)})" if len(unknown) > 1 else ""))
    values: dict[str, Any] = {}
    for name in names:
        default = getattr(defaults, name)
        value = data.get(name, default)
        if default is None and value is None:  # optional and not given
            values[name] = None
            continue
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise error(name, f"must be true or false, not {value!r}")
        elif name in _INTEGER_KEYS:
            if isinstance(value, bool) or not isinstance(value, int):
                raise error(name, f"must be an integer, not {value!r}")
            if value < 1:
                raise error(name, f"must be >= 1, not {value!r}")
        else:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise error(name, f"must be a number, not {value!r}")
            value = float(value)
            if not 0.0 < value < math.inf:
                raise error(name, f"must be > 0 and finite, not {value!r}")
        values[name] = value
    if values["growth_factor"] <= 1.0:
        raise error("growth_factor", f"must be > 1, not {values['growth_factor']!r}")
    for ramp, drive in (("ramp_velocity_mps", "drive_velocity_mps"),
                        ("ramp_accel_mps2", "drive_accel_mps2")):
        if values[ramp] > values[drive]:
            raise error(ramp, f"must be <= {drive} ({values[drive]}), not {values[ramp]!r}")
    return SupervisorLimits(**values)


def describe_flags(flags: int) -> list[str]:
    """Names of the ``FAULT_*`` bits set in ``flags``, lowest bit first (not real-time)."""
    return [name for bit, name in enumerate(FAULT_NAMES) if int(flags) >> bit & 1]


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
        float64[LIMITS_SIZE] from :meth:`SupervisorLimits.as_array`.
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
        Validated limits (see :func:`limits_from_mapping`); ``None``: the defaults.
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
        self.limits_array = self.limits.as_array(self.sample_rate_hz)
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
