"""Offline closed-loop simulation: a prepared reference, a controller, the sim plant.

The run goes through the daemon's own executor (:mod:`nsbc_rt.rt.executor`)
on the simulated-plant driver found through the registry, unpaced: the same
cycle, the same supervisor and the same ramp-down as the hard loop, so a case
the daemon would trip on (drive stroke or velocity, divergence) trips here
too, and the run reports its ``faults`` and whether it ``completed``.
Outside the real-time world: this module prepares, runs and summarises.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from nsbc_rt.config import Config
from nsbc_rt.control.design import ControllerDesign, design_from_config
from nsbc_rt.metrics import fourier_similarity, running_prefix, time_similarity
from nsbc_rt.records.prepare import PreparedReference
from nsbc_rt.rt.controller import OUTPUT_NAMES, NsbcController
from nsbc_rt.rt.offline import OfflineRun, run_offline
from nsbc_rt.rt.states import State

#: a structure counts as having slid when its sliding displacement exceeds this [m]
SLID_THRESHOLD_M = 1e-4


@dataclass
class RunResult:
    """Everything one closed-loop run produced.

    The time series cover every sample the run recorded: the RUNNING samples,
    then the ramp-down to zero (after a fault, a few samples at the end of a
    completed reference).

    Attributes
    ----------
    controller, model, scale
        Controller mode (``"ibc"``/``"nsbc"``), model name, record scale.
    sample_rate_hz
        Loop rate [Hz].
    time_s
        Sample times [s].
    reference_accel
        Reference acceleration r_acc [m/s^2] (the prepared, corrected record; 0
        while ramping down).
    table_accel
        Measured table acceleration [m/s^2] (with sensor noise).
    parts
        Controller outputs per sample: ``drive`` (written) , ``u_r``,
        ``u_sigma``, ``u_e`` [m], ``model_accel``, ``sigma`` [m/s^2].
    plant
        The simulated plant's recording (see ``SimPlantDriver.recording``):
        ``table_accel_true``, ``table_disp``, ``sliding_disp``, ``sliding_vel``,
        ``friction_coeff``, ``slipping``, ``storey_drift`` (n, N),
        ``storey_shear`` (n, N), ...
    state
        The executor's state code per sample (``State``).
    faults
        Names of the supervisor's flags the run latched (empty: none tripped).
    completed
        True if the whole reference was played.
    S_t, S_f
        Similarities of eq 25 [%] over the RUNNING samples (as ``report``
        computes them from a daemon's log).
    """

    controller: str
    model: str
    scale: float
    sample_rate_hz: float
    time_s: np.ndarray
    reference_accel: np.ndarray
    table_accel: np.ndarray
    parts: dict[str, np.ndarray]
    plant: dict[str, np.ndarray]
    S_t: float
    S_f: float
    state: np.ndarray = field(default_factory=lambda: np.zeros(0))
    faults: list[str] = field(default_factory=list)
    completed: bool = True
    extra: dict = field(default_factory=dict)

    @property
    def max_sliding_displacement_m(self) -> float:
        """Largest |sliding displacement| [m]."""
        return float(np.max(np.abs(self.plant["sliding_disp"]), initial=0.0))

    @property
    def max_drift_m(self) -> float:
        """Largest |storey drift| over all storeys [m]."""
        drift = self.plant.get("storey_drift")
        return float(np.max(np.abs(drift), initial=0.0)) if drift is not None else 0.0

    @property
    def slid(self) -> bool:
        """True if the structure slid (sliding displacement above 0.1 mm)."""
        return self.max_sliding_displacement_m > SLID_THRESHOLD_M

    @property
    def running_samples(self) -> int:
        """Samples spent RUNNING [-] (the reference's length if completed)."""
        return int(np.count_nonzero(self.state == int(State.RUNNING)))

    def summary(self) -> dict:
        """The JSON summary ``nsbc-rt simulate --json`` prints for this run."""
        summary = {
            "controller": self.controller,
            "model": self.model,
            "scale": self.scale,
            "S_t": round(self.S_t, 4),
            "S_f": round(self.S_f, 4),
            "completed": self.completed,
            "faults": list(self.faults),
            "max_sliding_displacement_m": self.max_sliding_displacement_m,
            "max_drift_m": self.max_drift_m,
            "slid": self.slid,
            "max_abs_friction_coeff": float(np.max(np.abs(self.plant["friction_coeff"]),
                                                   initial=0.0)),
            "max_table_disp_m": float(np.max(np.abs(self.plant["table_disp_true"]),
                                             initial=0.0)),
            "max_drive_m": float(np.max(np.abs(self.parts["drive"]), initial=0.0)),
            "samples": self.running_samples,
            "ramp_samples": int(self.time_s.size) - self.running_samples,
        }
        summary.update(self.extra)
        return summary


def reference_array(reference: PreparedReference) -> np.ndarray:
    """The executor's reference, float64[3, n]: acceleration, velocity, displacement."""
    return np.ascontiguousarray(np.vstack([reference.accel_mps2, reference.vel_mps,
                                           reference.disp_m]), dtype=np.float64)


def closed_loop(design: ControllerDesign, reference: PreparedReference, config: Config,
                kernel: str = "numba", plant_overrides: dict | None = None) -> OfflineRun:
    """Run ``design`` over a whole reference on the simulated plant, through the executor.

    ``plant_overrides`` replaces fields of ``config.plant`` for this run.
    """
    plant_config = config.plant
    if plant_overrides:
        plant_config = replace(plant_config, **plant_overrides)
    return run_offline(config, NsbcController(design, kernel=kernel),
                       reference_array(reference), backend="sim",
                       driver_options={"plant": plant_config}, kernel=kernel)


def simulate(config: Config, reference: PreparedReference, controller: str, model: str,
             kernel: str = "numba", plant_overrides: dict | None = None) -> RunResult:
    """Closed-loop simulation of one controller/model pair on the sim plant.

    Parameters
    ----------
    config
        Validated configuration (plant, system, models, controller settings, safety).
    reference
        Prepared reference at the loop rate (already scaled).
    controller
        ``"ibc"`` or ``"nsbc"``.
    model
        Name of a model in ``config.models``.
    kernel
        ``"numba"`` or ``"python"`` (reference implementations).
    plant_overrides
        Fields of the simulated plant's settings (``config.plant``) to replace
        for this run.
    """
    design = design_from_config(config, controller, model)
    run = closed_loop(design, reference, config, kernel, plant_overrides)
    rows = run.rows
    fs = config.sample_rate_hz
    r_acc, table = running_prefix(rows["reference_accel"], rows["table_accel"], run.running)
    return RunResult(
        controller=controller,
        model=model,
        scale=reference.scale,
        sample_rate_hz=fs,
        time_s=np.arange(rows["sample"].size) / fs,
        reference_accel=rows["reference_accel"],
        table_accel=rows["table_accel"],
        parts={name: rows[name] for name in OUTPUT_NAMES},
        plant=run.plant,
        S_t=time_similarity(r_acc, table) if table.size else 0.0,
        S_f=fourier_similarity(r_acc, table, fs, config.metrics.band_hz) if table.size
        else 0.0,
        state=rows["state"],
        faults=run.faults,
        completed=run.completed,
    )
