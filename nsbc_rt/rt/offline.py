"""Offline runs: the executor unpaced, from LOAD to the run's end, rows and events kept.

``simulate`` and ``identify`` run the daemon's own executor
(:class:`~nsbc_rt.rt.executor.Executor`) through :func:`run_offline`: the same
transitions (LOAD, ARM activates the driver, START), the same cycle with the
supervisor, the same ramp-down after a fault or at the reference's end, and the
same rows (:data:`~nsbc_rt.rt.ring.SAMPLE_FIELDS`) and events as the daemon
logs.  Only the clock differs: none (:attr:`~nsbc_rt.rt.executor.Pacing.NONE`).
Not real-time: this module sets up, runs and collects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nsbc_rt.hardware.registry import open_driver
from nsbc_rt.rt.control_block import scratch_words
from nsbc_rt.rt.controller import NsbcController
from nsbc_rt.rt.executor import Executor, Pacing
from nsbc_rt.rt.ramp import RampDown
from nsbc_rt.rt.ring import SAMPLE_FIELDS, SampleRing
from nsbc_rt.rt.settle import SettleWatch
from nsbc_rt.rt.states import State

#: an offline run keeps at most this much ramp-down after its reference [s]
MAX_RAMP_S = 600.0


def end_samples_bound(safety: Any, sample_rate_hz: float) -> int:
    """Most samples the end of a run can take: the ramp-down, then the settle watch.

    The ramp from the stroke limit at the drive velocity limit, in either
    direction, with the ramp's bounds (the discrete ramp lands within a few
    samples of the continuous time-optimal one, tests/test_ramp.py), at most
    :data:`MAX_RAMP_S`; then the table's settling, at most ``[safety]
    settle_timeout_s`` (:class:`~nsbc_rt.rt.settle.SettleWatch`).  Sizes an
    offline run's ring.
    """
    ramp = RampDown(safety, sample_rate_hz)
    stroke, velocity = float(safety.drive_stroke_m), float(safety.drive_velocity_mps)
    longest = min(MAX_RAMP_S, max(ramp.duration_s(stroke, v) for v in (velocity, -velocity)))
    settle = SettleWatch(safety, sample_rate_hz).timeout
    return int(math.ceil(longest * sample_rate_hz * 1.05)) + 16 + settle


def play(executor: Executor, controller: NsbcController, reference: np.ndarray,
         run_info: dict | None = None) -> None:
    """LOAD, ARM, START, then cycle until the run has ended (IDLE or FAULT).

    The executor must be unpaced; its ring receives every row and its ``emit``
    every event, as in the daemon.

    Raises
    ------
    DriverError
        If the driver refuses to activate (the ARM is refused).
    """
    if executor.pacing is not Pacing.NONE:
        raise ValueError("play() runs an unpaced executor")
    executor.load(controller, reference)
    executor.arm()
    executor.start(run_info or {"run_id": 1})
    while executor.running:
        executor.run_once()


@dataclass
class OfflineRun:
    """What an offline run produced.

    Attributes
    ----------
    rows
        Every row of the run by field name (:data:`~nsbc_rt.rt.ring.SAMPLE_FIELDS`):
        the RUNNING samples, then the ramp-down's.
    events
        The run's events, as the daemon logs them (``run_start``, ``state``,
        ``fault``, ``run_end``...).
    plant
        The driver's own recording (``recording()``; the sim plant's true
        states), trimmed to the run's rows; {} if the driver keeps none.
    """

    rows: dict[str, np.ndarray]
    events: list[dict]
    plant: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def running(self) -> np.ndarray:
        """Boolean mask of the RUNNING rows."""
        return self.rows["state"] == int(State.RUNNING)

    @property
    def run_end(self) -> dict:
        """The ``run_end`` event."""
        return next(e for e in self.events if e["type"] == "run_end")

    @property
    def faults(self) -> list[str]:
        """Names of every fault flag the run latched (empty if none)."""
        return list(self.run_end["faults"])

    @property
    def completed(self) -> bool:
        """True if the whole reference was played."""
        return bool(self.run_end["completed"])


def run_offline(config: Any, controller: NsbcController, reference: np.ndarray, *,
                backend: str = "sim", driver_options: dict | None = None,
                kernel: str = "numba", compiled: bool = True) -> OfflineRun:
    """Play ``reference`` with ``controller`` on ``backend`` through the unpaced executor.

    Parameters
    ----------
    config
        The loaded config (loop rate, ``[safety]``, the backend's settings).
    controller
        A fresh controller (its design decides the mode: NSBC, IBC, open loop).
    reference
        float64[3, n]: reference acceleration [m/s^2], velocity [m/s], displacement [m].
    backend, driver_options
        The driver backend and its keyword options (``open_driver``); a
        recording long enough for the run and its ramp is asked for when the
        backend takes ``record_samples``.
    kernel
        ``"numba"`` or ``"python"`` (the reference kernels, executor and driver).
    compiled
        Run RUNNING samples in compiled stretches if the driver offers them
        (:mod:`nsbc_rt.rt.compiled_cycle`; the same rows, bit for bit).

    Raises
    ------
    DriverError
        If the driver cannot be opened or refuses to activate.
    """
    fs = float(config.sample_rate_hz)
    n = int(reference.shape[1])
    capacity = n + end_samples_bound(config.safety, fs) + 2
    options = dict(driver_options or {})
    if backend == "sim":
        options.setdefault("record_samples", capacity)
        options.setdefault("kernel", kernel)
    events: list[dict] = []
    with SampleRing(None, capacity, create=True) as ring, \
            open_driver(backend, config, **options) as driver:
        executor = Executor(driver, config.safety, fs, ring, scratch_words(),
                            emit=events.append, pacing=Pacing.NONE, compiled=compiled,
                            kernel=kernel)
        executor.warm_up(controller)  # the kernels, loaded from numba's cache once per process
        play(executor, controller, reference)
        count = ring.write_count
        if count > capacity:
            raise RuntimeError(f"the run's end took longer than the ramp ({MAX_RAMP_S:g} s at "
                               f"most) and the settle timeout an offline run keeps "
                               f"({count} rows)")
        table = ring.rows[:count]
        rows = {name: table[:, i].copy() for i, name in enumerate(SAMPLE_FIELDS)}
        recording = getattr(driver, "recording", None)
        plant = {}
        if recording is not None:
            plant = {name: values[:count] for name, values in recording().items()}
    return OfflineRun(rows, events, plant)
