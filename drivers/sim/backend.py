"""The ``sim`` driver backend: the nonlinear plant simulator behind the Driver API.

Cycle semantics, for sample k at t = kT::

    measurement = driver.read()   # the plant at kT (k = 0: at rest, plus noise)
    driver.write(u)               # u[k]; the plant advances to (k + 1) T

The driver is not hardware paced: ``read`` never blocks, the loop sets the pace
(or runs as fast as it can in an offline simulation).  With ``record_samples``
> 0 every sample's states go into preallocated arrays (:meth:`recording`).

Sensor faults (``[plant.faults]``, see :mod:`nsbc_rt.drivers.sim.faults`) act on the
reading ``read`` returns, never on the simulated table; the hard loop calls
:meth:`SimPlantDriver.mark_run_start` at each run start, from which the faults
are timed by default.  Without faults the reading is the plant's own array and
nothing is added per sample.

The sensor noise restarts at each run start too (:meth:`Plant.restart_noise
<nsbc_rt.drivers.sim.plant.Plant.restart_noise>`): from the run's sample 1 on, a run
sees the same noise sample by sample however long the plant idled (zero drive, at
rest) before it.  The reading of the run's sample 0, delivered before the start,
keeps the idle noise.

Lifecycle (:mod:`nsbc_rt.hardware.driver`): the plant is built at construction,
so ``configure`` acquires nothing, and ``activate`` and ``deactivate`` keep the
hooks' defaults (the ABC counts them in ``statistics()``): the simulated table
has no amplifier to enable, and an armed table moves exactly as a disarmed one
under the same drive.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from nsbc_rt.config import SystemParams
from nsbc_rt.drivers.sim.compiled_io import advance_io
from nsbc_rt.drivers.sim.faults import FaultInjector
from nsbc_rt.drivers.sim.layout import (
    R_ACTUATOR_FORCE,
    R_DELAYED_DRIVE,
    R_EFFECTIVE_DRIVE,
    R_FRICTION_COEFF,
    R_SLIDING_DISP,
    R_SLIDING_VEL,
    R_SLIPPING,
    R_STOREY0,
    R_STROKE_HITS,
    R_TABLE_ACCEL_TRUE,
    R_TABLE_DISP_TRUE,
    R_TABLE_VEL,
    RS_DRIFT,
    RS_SHEAR,
    RS_Z1,
    RS_Z2,
    STOREY_REPORTS,
)
from nsbc_rt.drivers.sim.plant import Plant
from nsbc_rt.drivers.sim.settings import PlantConfig
from nsbc_rt.errors import ConfigError
from nsbc_rt.hardware.driver import (
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    MEASUREMENT_SIZE,
    CompiledIo,
    Driver,
)

if TYPE_CHECKING:
    from nsbc_rt.config import Config

# column 0 of the recording buffer is the drive u[k]; columns 1.. are the report
_REC_DRIVE = 0
_REC_REPORT = 1


class SimPlantDriver(Driver):
    """Driver backend that runs the nonlinear plant of :mod:`nsbc_rt.drivers.sim.plant`.

    Parameters
    ----------
    system
        Table and specimen (m0, c0, k0, delay tau, m1, storeys).
    plant
        Friction, springs, stroke, sensor noise, RK4 substep, sensor faults.
    sample_rate_hz
        fs [Hz].
    record_samples
        Number of samples to record (0: no recording).  Samples beyond it
        are not recorded.
    kernel
        ``"numba"`` (compiled, default) or ``"python"`` (plain-Python reference).

    Raises
    ------
    ConfigError
        On inconsistent parameters or an unknown kernel.
    """

    hardware_paced = False

    def __init__(self, *, system: SystemParams, plant: PlantConfig, sample_rate_hz: float,
                 record_samples: int = 0, kernel: str = "numba") -> None:
        super().__init__(sample_rate_hz)
        if record_samples < 0:
            raise ConfigError(f"record_samples must be >= 0, not {record_samples!r}")
        self.plant = Plant(system, plant, sample_rate_hz, kernel=kernel)
        self.n_storeys = self.plant.n_storeys
        self.record_capacity = int(record_samples)
        self._record = np.zeros((self.record_capacity, _REC_REPORT + self.plant.report.size))
        self._recorded = 0
        self._last_drive = 0.0
        self._report = self.plant.report
        #: the sensor faults, or None (then ``read`` returns the plant's own reading)
        self.faults: FaultInjector | None = None
        if plant.faults.enabled:
            self.faults = FaultInjector(plant.faults, sample_rate_hz, kernel=kernel)
            self.faults.reset(self.plant.measurement)
            self._measurement = self.faults.out
        else:
            self._measurement = self.plant.measurement

    @classmethod
    def from_config(cls, config: Config, *, plant: PlantConfig | None = None,
                    record_samples: int = 0, kernel: str = "numba") -> SimPlantDriver:
        """The simulated plant of a loaded :class:`~nsbc_rt.config.Config` (``[system]``,
        ``[plant]``, ``[loop]``); ``plant`` replaces ``[plant]`` (what-if runs)."""
        return cls(system=config.system, plant=config.plant if plant is None else plant,
                   sample_rate_hz=config.sample_rate_hz, record_samples=record_samples,
                   kernel=kernel)

    # ------------------------------------------------------------------ per sample
    def read(self) -> np.ndarray:
        """The measurement at the current sample time kT (layout ``MEAS_*``).

        Real-time: returns the preallocated array without computing anything
        (the plant, and the faults if any, filled it when it reached kT); never
        blocks.  Repeated reads before the next write return the same values.
        """
        return self._measurement

    def write(self, drive_m: float) -> None:
        """Hold u[k] = ``drive_m`` [m] and advance the plant to (k + 1) T.

        Real-time: no allocation in steady state (the recording goes into
        preallocated arrays; the noise block is refilled in place; the faults
        are one compiled call on preallocated arrays).
        """
        plant = self.plant
        row = plant.sample_index
        if row < self.record_capacity:
            record = self._record[row]
            record[_REC_DRIVE] = drive_m
            record[_REC_REPORT:] = self._report
            if self.faults is not None:  # the measured columns hold what read() gave
                record[_REC_REPORT:_REC_REPORT + MEASUREMENT_SIZE] = self._measurement
            self._recorded = row + 1
        plant.advance(drive_m)
        self._last_drive = drive_m
        if self.faults is not None:
            self.faults.apply(plant.measurement, plant.sample_index)

    def prewarm(self) -> None:
        """Run the plant's step on a scratch copy, holding the last drive.

        Real-time: see :meth:`nsbc_rt.drivers.sim.plant.Plant.advance_shadow`; the plant,
        its recording and its faults are untouched.
        """
        self.plant.advance_shadow(self._last_drive)

    def compiled_io(self) -> CompiledIo | None:
        """The plant's compiled step as the loop's I/O, when ``write`` is nothing more.

        The kernel records into the driver's recording as :meth:`write` does.
        None with injected faults or with the Python kernel: their per-sample
        work is Python.  Not per sample.
        """
        plant = self.plant
        if self.faults is not None or plant.kernel != "numba":
            return None
        return CompiledIo(advance=advance_io, buffer=plant.buffer,
                          record=self._record, measurement=self._measurement,
                          sample=lambda: plant.sample_index, budget=plant.compiled_budget,
                          commit=self._commit_compiled)

    def _commit_compiled(self, samples: int, last_drive_m: float) -> None:
        """``samples`` were advanced by the compiled kernel (not per sample)."""
        self.plant.sample_index += int(samples)
        self._recorded = max(self._recorded, min(self.record_capacity, self.plant.sample_index))
        self._last_drive = float(last_drive_m)

    def mark_run_start(self) -> None:
        """A run starts at the current sample: restart the noise, time the faults from here.

        The plant's noise origin becomes this sample (:meth:`Plant.restart_noise
        <nsbc_rt.drivers.sim.plant.Plant.restart_noise>`): the run's samples 0, 1, ...
        carry the noise of a freshly reset plant's samples 0, 1, ..., whatever sample
        the run starts at; the reading of sample 0 is delivered again with it (read
        it after this call).  With ``[plant.faults] time_base = "run"`` every fault is
        (re-)armed relative to this sample (none is active at it, so the new reading
        passes through); see :mod:`nsbc_rt.drivers.sim.faults`.  Not per sample: a few
        microseconds, no allocation beyond Python objects.
        """
        self.plant.restart_noise()
        if self.faults is not None:
            self.faults.mark_run_start(self.plant.sample_index)
            if self.faults.faults.time_base == "run":
                self.faults.out[:] = self.plant.measurement

    # ------------------------------------------------------------------ not per sample
    @property
    def sample_index(self) -> int:
        """k of the measurement that :meth:`read` returns."""
        return self.plant.sample_index

    def reset(self) -> None:
        """Back to rest at sample 0 with the noise reseeded; clears the recording.

        The faults are re-armed as at construction (``time_base = "run"``:
        disarmed until the next :meth:`mark_run_start`).
        """
        self.plant.reset()
        if self.faults is not None:
            self.faults.reset(self.plant.measurement)
        self._recorded = 0
        self._last_drive = 0.0

    def recording(self) -> dict[str, np.ndarray]:
        """The recorded samples 0..n-1 as arrays (copies).

        Keys: ``time_s`` [s]; ``table_accel_true``, ``table_accel`` (measured:
        what ``read`` returned, faults included) [m/s^2]; ``table_disp_true``,
        ``table_disp`` (measured), ``table_vel``
        [m, m/s]; ``drive`` u[k] and ``delayed_drive`` (what the table sees
        just after kT) [m]; ``sliding_disp``, ``sliding_vel`` [m, m/s];
        ``friction_coeff`` F1/(M g) [-]; ``slipping`` (bool); ``storey_drift``
        [m], ``storey_shear`` [N], ``storey_z1``, ``storey_z2`` [m], each of
        shape (n, N); ``stroke_hits`` (cumulative count, int); ``actuator_force``
        [N] and ``effective_drive`` q [m] (u without the actuator mode of
        ``[plant.table]``).
        """
        n = self._recorded
        rec = self._record[:n]

        def column(index: int) -> np.ndarray:
            return rec[:, _REC_REPORT + index].copy()

        def storey_columns(field: int) -> np.ndarray:
            first = _REC_REPORT + R_STOREY0 + field
            stop = first + STOREY_REPORTS * self.n_storeys
            return rec[:, first:stop:STOREY_REPORTS].copy()

        return {
            "time_s": np.arange(n) / self.sample_rate_hz,
            "table_accel_true": column(R_TABLE_ACCEL_TRUE),
            "table_accel": column(MEAS_TABLE_ACCEL),
            "table_disp_true": column(R_TABLE_DISP_TRUE),
            "table_disp": column(MEAS_TABLE_DISP),
            "table_vel": column(R_TABLE_VEL),
            "drive": rec[:, _REC_DRIVE].copy(),
            "delayed_drive": column(R_DELAYED_DRIVE),
            "sliding_disp": column(R_SLIDING_DISP),
            "sliding_vel": column(R_SLIDING_VEL),
            "friction_coeff": column(R_FRICTION_COEFF),
            "slipping": column(R_SLIPPING) != 0.0,
            "storey_drift": storey_columns(RS_DRIFT),
            "storey_shear": storey_columns(RS_SHEAR),
            "storey_z1": storey_columns(RS_Z1),
            "storey_z2": storey_columns(RS_Z2),
            "stroke_hits": column(R_STROKE_HITS).astype(np.int64),
            "actuator_force": column(R_ACTUATOR_FORCE),
            "effective_drive": column(R_EFFECTIVE_DRIVE),
        }
