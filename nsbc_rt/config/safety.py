"""``[safety]``: the hard loop's safety limits, validated into :class:`SupervisorLimits`.

The per-sample checks against these limits are :mod:`nsbc_rt.rt.supervisor`'s; their
per-sample units are :func:`nsbc_rt.rt.limits.limits_array`'s.  Not real-time:
validated once into a frozen dataclass.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from nsbc_rt.errors import ConfigError

__all__ = ["SupervisorLimits", "limits_from_mapping"]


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
    abort_velocity_mps, abort_accel_mps2
        Bounds of the ramp an ``abort`` takes [m/s, m/s^2]: the fastest safe
        stop, at least the stop ramp's bounds and at most the drive limits.
    max_late_periods
        A wake-up more than this many periods late is a ``STALL`` fault at once
        [-]; the missed samples are skipped, never run back to back.
    settle_velocity_mps, settle_hold_s, settle_timeout_s
        The end of a run: after the ramp rests the drive at zero the run goes on
        (still RAMP_DOWN, drive 0) until the table's speed, from its measured
        displacement over 50 ms (:mod:`nsbc_rt.rt.settle`), has stayed at or below
        ``settle_velocity_mps`` [m/s] for ``settle_hold_s`` [s], or for at most
        ``settle_timeout_s`` [s] (then the run ends with ``settled`` false in its
        ``run_end`` event and a ``not_settled`` event).
    on_log_fault
        What a run does when its log cannot be written (disk full, I/O error):
        ``"stop"`` ramps down at once (``LOG_FAULT``), ``"continue"`` plays on
        and ends in FAULT.
    divergence_enabled
        Run the divergence detector (rules 1-3 of :mod:`nsbc_rt.rt.supervisor`).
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
    sensor_stuck_samples
        This many bit-identical new accelerometer readings in a row while the
        command moves are a stuck sensor [-].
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
    abort_velocity_mps: float = 1.0
    abort_accel_mps2: float = 200.0
    max_late_periods: int = 5
    settle_velocity_mps: float = 0.005
    settle_hold_s: float = 0.2
    settle_timeout_s: float = 10.0
    on_log_fault: str = "stop"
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


#: the fields validated as integers >= 1 (the others: numbers > 0, or booleans)
_INTEGER_KEYS = ("sensor_timeout_samples", "max_consecutive_overruns", "growth_windows",
                 "sensor_stuck_samples", "max_late_periods")
#: the fields that take one of a few words
_CHOICES = {"on_log_fault": ("stop", "continue")}
#: plausibility bounds: the largest value of each number [its unit]; beyond one is a
#: typo or a unit slip (1e308 m of stroke), refused with the key
UPPER_BOUNDS: dict[str, tuple[float, str]] = {
    "drive_stroke_m": (2.0, "m"),
    "drive_velocity_mps": (10.0, "m/s"),
    "drive_accel_mps2": (10_000.0, "m/s^2"),
    "sensor_timeout_samples": (50_000, "samples"),
    "accel_range_mps2": (10_000.0, "m/s^2"),
    "disp_range_m": (5.0, "m"),
    "max_consecutive_overruns": (50_000, "cycles"),
    "ramp_velocity_mps": (10.0, "m/s"),
    "ramp_accel_mps2": (10_000.0, "m/s^2"),
    "abort_velocity_mps": (10.0, "m/s"),
    "abort_accel_mps2": (10_000.0, "m/s^2"),
    "max_late_periods": (50_000, "periods"),
    "settle_velocity_mps": (1.0, "m/s"),
    "settle_hold_s": (10.0, "s"),
    "settle_timeout_s": (600.0, "s"),
    "divergence_window_s": (10.0, "s"),
    "divergence_release_s": (600.0, "s"),
    "divergence_floor_mps2": (10_000.0, "m/s^2"),
    "divergence_ratio": (1000.0, ""),
    "drive_level_mps2": (10_000.0, "m/s^2"),
    "growth_window_s": (10.0, "s"),
    "growth_factor": (100.0, ""),
    "growth_floor_mps2": (10_000.0, "m/s^2"),
    "growth_windows": (1000, "windows"),
    "sensor_stuck_samples": (500_000, "samples"),
    "actuator_force_N": (1e8, "N"),
}
#: the counts of samples or periods that must also fit in this long at the loop rate [s]
#: (a sensor silent for more than a second is not a timeout worth waiting for)
SECONDS_BOUNDS: dict[str, float] = {
    "sensor_timeout_samples": 1.0,
    "max_consecutive_overruns": 1.0,
    "max_late_periods": 1.0,
    "sensor_stuck_samples": 10.0,
}


def limits_from_mapping(data: Mapping, file: str, key: str = "safety", *,
                        sample_rate_hz: float | None = None) -> SupervisorLimits:
    """Validate a ``[safety]`` TOML table into :class:`SupervisorLimits`.

    Every key is optional (the defaults of :class:`SupervisorLimits`).  Not real-time.

    Parameters
    ----------
    data
        The parsed table (``{}`` when the file has none).
    file, key
        Config file and table name, for the error messages.
    sample_rate_hz
        The loop rate fs [Hz]; with it, the counts of :data:`SECONDS_BOUNDS` must
        also fit in their time at fs.

    Raises
    ------
    ConfigError
        Naming ``key.NAME`` and the file: an unknown key, a value of the wrong
        type, a limit that is not positive and finite, a value beyond its
        plausibility bound (:data:`UPPER_BOUNDS`, :data:`SECONDS_BOUNDS`), an
        integer below 1, a growth factor <= 1, a ramp bound above its drive
        limit, or a settle hold not shorter than the settle timeout.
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
        if name in _CHOICES:
            if value not in _CHOICES[name]:
                raise error(name, f"must be one of {', '.join(map(repr, _CHOICES[name]))}, "
                                  f"not {value!r}")
        elif isinstance(default, bool):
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
        if name in UPPER_BOUNDS and value > UPPER_BOUNDS[name][0]:
            bound, unit = UPPER_BOUNDS[name]
            raise error(name, f"must be <= {bound:g}{' ' + unit if unit else ''} (a plausible "
                              f"limit), not {value!r}")
        if name in SECONDS_BOUNDS and sample_rate_hz is not None:
            most = int(SECONDS_BOUNDS[name] * sample_rate_hz)
            if value > most:
                raise error(name, f"must be <= {most} ({SECONDS_BOUNDS[name]:g} s at "
                                  f"{sample_rate_hz:g} Hz), not {value!r}")
        values[name] = value
    if values["growth_factor"] <= 1.0:
        raise error("growth_factor", f"must be > 1, not {values['growth_factor']!r}")
    for ramp, drive in (("ramp_velocity_mps", "drive_velocity_mps"),
                        ("ramp_accel_mps2", "drive_accel_mps2"),
                        ("abort_velocity_mps", "drive_velocity_mps"),
                        ("abort_accel_mps2", "drive_accel_mps2")):
        if values[ramp] > values[drive]:
            raise error(ramp, f"must be <= {drive} ({values[drive]}), not {values[ramp]!r}")
    for abort, ramp in (("abort_velocity_mps", "ramp_velocity_mps"),
                        ("abort_accel_mps2", "ramp_accel_mps2")):
        if values[abort] < values[ramp]:
            raise error(abort, f"must be >= {ramp} ({values[ramp]}): an abort stops at least "
                               f"as fast as a stop, not {values[abort]!r}")
    if values["settle_hold_s"] >= values["settle_timeout_s"]:
        raise error("settle_hold_s", f"must be < settle_timeout_s "
                                     f"({values['settle_timeout_s']!r}), not "
                                     f"{values['settle_hold_s']!r}")
    return SupervisorLimits(**values)
