"""Sensor faults injected by the simulated plant (``[plant.faults]`` of a config).

The faults act on the reading the ``sim`` driver delivers, never on the
simulated table: the plant integrates on, the drive the loop writes still moves
it.  After each ``advance`` the driver passes the plant's true-plus-noise
measurement through :func:`apply_faults` into its own output array, which is what
``read()`` returns.  What each fault looks like to the hard loop, and what of it
is physically detectable by the supervisor (:mod:`nsbc_rt.rt.supervisor`):

==========  ==================================================  ========================
fault       the reading                                          detected as
==========  ==================================================  ========================
stuck       accel and/or disp frozen at their values of the     ``DIVERGENCE`` (NSBC):
            first stuck sample; ``MEAS_SAMPLE`` advances, so     sigma and the drive
            each sample is a *new*, constant reading             grow (see below)
nan         accel and/or disp NaN                                ``SENSOR_NAN``, at once
timeout     the whole measurement repeats unchanged, including  ``SENSOR_TIMEOUT`` after
            ``MEAS_SAMPLE`` (no new reading)                     ``sensor_timeout_samples``
spike       accel/disp offset by a fixed amount for a few       ``SENSOR_RANGE`` if the
            samples                                              sum is at full scale
==========  ==================================================  ========================

A stuck sensor that keeps reporting fresh samples cannot be told from a table at
rest by any per-sample check: its value is finite and in range.  What gives it
away is the closed loop: NSBC feeds ``sigma = a_meas - Gbar u`` back through
``K_sigma = -F_sigma / Gbar``; with ``a_meas`` constant the band-pass removes it and
the loop reduces to ``(1 - F_sigma) u = K_r r``, which has no gain limit where
``F_sigma ~ 1``: the drive and sigma grow until the divergence detector trips.
Under IBC (``K_sigma = 0``) a stuck accelerometer is invisible to the loop
(nothing measured is used); a stuck displacement sensor is invisible to both.
A frozen sample counter is a timeout whatever the values.

Times
-----
All times are seconds since the run start (``time_base = "run"``: the sample at
which the hard loop calls :meth:`nsbc_rt.hardware.driver.Driver.mark_run_start`, re-armed at
every run start, nothing before the first) or since the driver's sample 0
(``time_base = "driver"``).  A fault starting at ``at_s`` first affects the
reading of (run or driver) sample ``n0 = round(at_s fs)`` and lasts
``max(1, round(duration_s fs))`` samples (``spike_samples`` for a spike).  With
``time_base = "run"`` the reading of run sample 0 was produced before the start
command, so ``n0`` is at least 1.  When faults overlap, a timeout wins (nothing
new is delivered), then stuck values, then NaN, then the spike offset.

Real-time: :func:`apply_faults` is pure arithmetic on preallocated arrays (numba;
:func:`apply_faults_python` is the same function uncompiled).  A driver without
faults does not call it at all.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from nsbc_rt.drivers.sim.settings import FaultInjection
from nsbc_rt.hardware.driver import MEAS_TABLE_ACCEL, MEAS_TABLE_DISP, MEASUREMENT_SIZE

# --------------------------------------------------------------------------- buffer layout
# windows [start, end) in driver samples (float; inf: never)
F_STUCK_START, F_STUCK_END, F_NAN_START, F_NAN_END = 0, 1, 2, 3
F_TIMEOUT_START, F_TIMEOUT_END, F_SPIKE_START, F_SPIKE_END = 4, 5, 6, 7
# channel masks (1.0: the fault acts on that channel) and spike offsets
F_STUCK_ACCEL, F_STUCK_DISP, F_NAN_ACCEL, F_NAN_DISP = 8, 9, 10, 11
F_SPIKE_ACCEL, F_SPIKE_DISP = 12, 13          # [m/s^2], [m]
# state: the frozen values of a stuck sensor and whether they are captured
F_HELD_ACCEL, F_HELD_DISP, F_HELD = 14, 15, 16
#: first of the MEASUREMENT_SIZE values of the delivered measurement
F_OUT = 17
#: length of the fault buffer
FAULT_BUFFER_SIZE = F_OUT + MEASUREMENT_SIZE

#: fault names, in the order of their windows in the buffer
FAULTS = ("stuck", "nan", "timeout", "spike")
_WINDOWS = {"stuck": (F_STUCK_START, F_STUCK_END), "nan": (F_NAN_START, F_NAN_END),
            "timeout": (F_TIMEOUT_START, F_TIMEOUT_END),
            "spike": (F_SPIKE_START, F_SPIKE_END)}
_NEVER = math.inf


def _apply_faults_impl(buf, measurement, sample):
    """Deliver reading ``sample`` (driver samples) into ``buf[F_OUT:]``.

    ``measurement`` is the plant's reading (layout ``MEAS_*``); it is not changed.
    Real-time: pure arithmetic, no allocation.
    """
    k = float(sample)
    if buf[F_TIMEOUT_START] <= k < buf[F_TIMEOUT_END]:
        return  # no new reading: the last delivered measurement stands
    for i in range(MEASUREMENT_SIZE):
        buf[F_OUT + i] = measurement[i]
    if buf[F_STUCK_START] <= k < buf[F_STUCK_END]:
        if buf[F_HELD] == 0.0:
            buf[F_HELD_ACCEL] = measurement[MEAS_TABLE_ACCEL]
            buf[F_HELD_DISP] = measurement[MEAS_TABLE_DISP]
            buf[F_HELD] = 1.0
        if buf[F_STUCK_ACCEL] != 0.0:
            buf[F_OUT + MEAS_TABLE_ACCEL] = buf[F_HELD_ACCEL]
        if buf[F_STUCK_DISP] != 0.0:
            buf[F_OUT + MEAS_TABLE_DISP] = buf[F_HELD_DISP]
    else:
        buf[F_HELD] = 0.0
    if buf[F_NAN_START] <= k < buf[F_NAN_END]:
        if buf[F_NAN_ACCEL] != 0.0:
            buf[F_OUT + MEAS_TABLE_ACCEL] = math.nan
        if buf[F_NAN_DISP] != 0.0:
            buf[F_OUT + MEAS_TABLE_DISP] = math.nan
    if buf[F_SPIKE_START] <= k < buf[F_SPIKE_END]:
        buf[F_OUT + MEAS_TABLE_ACCEL] += buf[F_SPIKE_ACCEL]
        buf[F_OUT + MEAS_TABLE_DISP] += buf[F_SPIKE_DISP]


#: compiled ``apply_faults(buf, measurement, sample)``
apply_faults = njit(cache=True, nogil=True)(_apply_faults_impl)
#: the same function, uncompiled (the reference)
apply_faults_python = _apply_faults_impl


def _samples(seconds: float, sample_rate_hz: float) -> float:
    """``round(seconds fs)`` as a float; inf stays inf."""
    return float(round(seconds * sample_rate_hz)) if math.isfinite(seconds) else _NEVER


class FaultInjector:
    """The faults of one driver: schedule, state and the delivered measurement.

    Parameters
    ----------
    faults
        The validated ``[plant.faults]`` table.
    sample_rate_hz
        fs [Hz] (times are rounded to whole samples of 1/fs).
    kernel
        ``"numba"`` (compiled, default) or ``"python"`` (the same code uncompiled).

    Attributes
    ----------
    out
        The delivered measurement (layout ``MEAS_*``), a view into the buffer,
        updated in place by :meth:`apply`.
    """

    def __init__(self, faults: FaultInjection, sample_rate_hz: float,
                 kernel: str = "numba") -> None:
        self.faults = faults
        self.sample_rate_hz = float(sample_rate_hz)
        self.buf = np.zeros(FAULT_BUFFER_SIZE)
        self.out = self.buf[F_OUT:F_OUT + MEASUREMENT_SIZE]
        self._apply = apply_faults if kernel == "numba" else apply_faults_python
        # per fault: (first sample, number of samples) relative to the time base
        fs = self.sample_rate_hz
        timing = {"stuck": (faults.stuck_at_s, faults.stuck_duration_s),
                  "nan": (faults.nan_at_s, faults.nan_duration_s),
                  "timeout": (faults.timeout_at_s, faults.timeout_duration_s),
                  "spike": (faults.spike_at_s, faults.spike_samples / fs)}
        self._relative = {name: (_samples(at, fs), max(1.0, _samples(duration, fs)))
                          for name, (at, duration) in timing.items()}
        self.buf[F_STUCK_ACCEL] = 1.0 if faults.stuck_channel in ("accel", "both") else 0.0
        self.buf[F_STUCK_DISP] = 1.0 if faults.stuck_channel in ("disp", "both") else 0.0
        self.buf[F_NAN_ACCEL] = 1.0 if faults.nan_channel in ("accel", "both") else 0.0
        self.buf[F_NAN_DISP] = 1.0 if faults.nan_channel in ("disp", "both") else 0.0
        self.buf[F_SPIKE_ACCEL] = faults.spike_accel_mps2
        self.buf[F_SPIKE_DISP] = faults.spike_disp_m
        self.run_start_sample: int | None = None
        if kernel == "numba":  # compile (or load from cache) before the first sample
            apply_faults(self.buf.copy(), np.zeros(MEASUREMENT_SIZE), 0)
        self.disarm()

    # ------------------------------------------------------------------ not per sample
    def _arm(self, origin: int, earliest: int) -> None:
        for name, (first, count) in self._relative.items():
            start_index, end_index = _WINDOWS[name]
            if math.isfinite(first):
                start = max(float(origin) + first, float(earliest))
                self.buf[start_index] = start
                self.buf[end_index] = start + count
            else:
                self.buf[start_index] = self.buf[end_index] = _NEVER
        self.buf[F_HELD] = 0.0

    def disarm(self) -> None:
        """No fault until the next :meth:`reset` or :meth:`mark_run_start`."""
        for start_index, end_index in _WINDOWS.values():
            self.buf[start_index] = self.buf[end_index] = _NEVER
        self.buf[F_HELD] = 0.0

    def reset(self, measurement: np.ndarray) -> None:
        """The driver is back at its sample 0 with ``measurement``.

        With ``time_base = "driver"`` the faults are armed from sample 0; with
        ``"run"`` they wait for :meth:`mark_run_start`.
        """
        self.run_start_sample = None
        if self.faults.time_base == "driver":
            self._arm(0, 0)
        else:
            self.disarm()
        self.out[:] = measurement   # what a timeout from sample 0 keeps repeating
        self.apply(measurement, 0)

    def mark_run_start(self, sample: int) -> None:
        """A run starts at driver sample ``sample`` (its reading already delivered).

        With ``time_base = "run"`` this (re-)arms every fault relative to
        ``sample``; the earliest affected reading is ``sample + 1``.  Not per
        sample, but cheap: no allocation beyond Python floats.
        """
        self.run_start_sample = int(sample)
        if self.faults.time_base == "run":
            self._arm(sample, sample + 1)

    def schedule(self) -> dict[str, tuple[float, float]]:
        """Each fault's window ``(first, end)`` in driver samples (``inf``: never)."""
        return {name: (float(self.buf[s]), float(self.buf[e]))
                for name, (s, e) in _WINDOWS.items()}

    # ------------------------------------------------------------------ per sample
    def apply(self, measurement: np.ndarray, sample: int) -> None:
        """Deliver reading ``sample`` from the plant's ``measurement`` into :attr:`out`.

        Real-time: one compiled call, no allocation.
        """
        self._apply(self.buf, measurement, sample)
