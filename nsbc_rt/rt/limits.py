"""The supervisor's fault flags, array layouts and limits (``[safety]``).

What :mod:`nsbc_rt.rt.supervisor` checks every sample is described there; this
module holds what it checks against: the ``FAULT_*`` bits and their names, the
layouts of the compiled kernel's limit and state arrays, the frozen
:class:`SupervisorLimits` and their validation from a config table.  Nothing
here runs per sample.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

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
