"""The supervisor's fault flags, array layouts and limits in per-sample units.

What :mod:`nsbc_rt.rt.supervisor` checks every sample is described there; this
module holds what it checks against: the ``FAULT_*`` bits and their names, the
layouts of the compiled kernel's limit and state arrays, and
:func:`limits_array`, the ``[safety]`` limits
(:class:`~nsbc_rt.config.safety.SupervisorLimits`) in the kernel's units.
Nothing here runs per sample.
"""

from __future__ import annotations

import math

import numpy as np

from nsbc_rt.config.safety import SupervisorLimits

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
FAULT_STALL = 1 << 9            #: the loop woke more than max_late_periods late (a stall)
FAULT_LOG = 1 << 10             #: the logger cannot write the run's log (disk full, I/O error)
FAULT_DRIVER = 1 << 11          #: the driver reports a hardware fault (gateway, interlock)

#: flag names by bit, lowest first (see :func:`describe_flags`)
FAULT_NAMES = ("DRIVE_STROKE", "DRIVE_VELOCITY", "DRIVE_ACCEL", "SENSOR_TIMEOUT",
               "SENSOR_NAN", "SENSOR_RANGE", "OVERRUN", "DIVERGENCE", "SENSOR_STUCK", "STALL",
               "LOG_FAULT", "DRIVER_FAULT")
#: flags about the command
FAULT_DRIVE_MASK = FAULT_DRIVE_STROKE | FAULT_DRIVE_VELOCITY | FAULT_DRIVE_ACCEL
#: flags that still mean something while ramping down (the ramp is the command
#: and sigma is no longer computed): the sensors and the loop timing
RAMP_FATAL_MASK = FAULT_SENSOR_TIMEOUT | FAULT_SENSOR_NAN | FAULT_SENSOR_RANGE | FAULT_OVERRUN

# --------------------------------------------------------------------------- array layouts
# limits (per-sample units; see limits_array)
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
def limits_array(limits: SupervisorLimits, sample_rate_hz: float) -> np.ndarray:
    """``limits`` in the per-sample units of :func:`~nsbc_rt.rt.supervisor.supervise`.

    Not real-time.

    Parameters
    ----------
    limits
        The validated ``[safety]`` limits.
    sample_rate_hz
        Loop rate fs [Hz]; the sample period is T = 1/fs [s].

    Returns
    -------
    numpy.ndarray
        float64[LIMITS_SIZE], layout ``L_*``: steps per sample [m], squared
        levels, decay factors per sample and counts [samples].

    Raises
    ------
    ValueError
        Unless ``sample_rate_hz`` > 0 and finite.
    """
    if not 0.0 < sample_rate_hz < math.inf:
        raise ValueError(f"sample_rate_hz must be > 0, not {sample_rate_hz!r}")
    period = 1.0 / sample_rate_hz
    lim = np.zeros(LIMITS_SIZE)
    lim[L_STROKE] = limits.drive_stroke_m
    lim[L_VEL_STEP] = limits.drive_velocity_mps * period
    lim[L_ACC_STEP] = limits.drive_accel_mps2 * period * period
    lim[L_TIMEOUT] = limits.sensor_timeout_samples
    lim[L_ACCEL_RANGE] = limits.accel_range_mps2
    lim[L_DISP_RANGE] = limits.disp_range_m
    lim[L_OVERRUNS] = limits.max_consecutive_overruns
    lim[L_DIV_ON] = 1.0 if limits.divergence_enabled else 0.0
    lim[L_EMA] = math.exp(-period / limits.divergence_window_s)
    lim[L_RELEASE] = math.exp(-period / limits.divergence_release_s)
    lim[L_FLOOR2] = limits.divergence_floor_mps2 ** 2
    lim[L_RATIO2] = limits.divergence_ratio ** 2
    lim[L_DRIVE_LEVEL2] = (limits.drive_level_mps2 * period * period) ** 2
    lim[L_WINDOW] = max(1, round(limits.growth_window_s * sample_rate_hz))
    lim[L_GROWTH] = limits.growth_factor
    lim[L_GROWTH_FLOOR2] = limits.growth_floor_mps2 ** 2
    lim[L_GROWTH_WINDOWS] = limits.growth_windows
    lim[L_RAMP_ACC_STEP] = limits.ramp_accel_mps2 * period * period
    lim[L_STUCK] = limits.sensor_stuck_samples
    return lim


def describe_flags(flags: int) -> list[str]:
    """Names of the ``FAULT_*`` bits set in ``flags``, lowest bit first (not real-time)."""
    return [name for bit, name in enumerate(FAULT_NAMES) if int(flags) >> bit & 1]
