"""Offline closed-loop simulation: a prepared reference, a controller, the sim plant.

The loop is the daemon's cycle, read -> step -> write, on the simulated-plant
driver found through the driver registry; only the pacing differs (none here).
Outside the real-time world: this module prepares, runs and summarises.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from nsbc_rt.config import Config
from nsbc_rt.control.design import ControllerDesign, design_from_config
from nsbc_rt.hardware.driver import MEAS_TABLE_ACCEL
from nsbc_rt.hardware.registry import open_driver
from nsbc_rt.metrics import fourier_similarity, time_similarity
from nsbc_rt.records.prepare import PreparedReference
from nsbc_rt.rt.controller import OUT_SIZE, OUTPUT_NAMES, NsbcController

#: a structure counts as having slid when its sliding displacement exceeds this [m]
SLID_THRESHOLD_M = 1e-4


@dataclass
class RunResult:
    """Everything one closed-loop run produced.

    Attributes
    ----------
    controller, model, scale
        Controller mode (``"ibc"``/``"nsbc"``), model name, record scale.
    sample_rate_hz
        Loop rate [Hz].
    time_s
        Sample times [s].
    reference_accel
        Reference acceleration r_acc [m/s^2] (the prepared, corrected record).
    table_accel
        Measured table acceleration [m/s^2] (with sensor noise).
    parts
        Controller outputs per sample: ``drive``, ``u_r``, ``u_sigma``, ``u_e``
        [m], ``model_accel``, ``sigma`` [m/s^2].
    plant
        The simulated plant's recording (see ``SimPlantDriver.recording``):
        ``table_accel_true``, ``table_disp``, ``sliding_disp``, ``sliding_vel``,
        ``friction_coeff``, ``slipping``, ``storey_drift`` (n, N),
        ``storey_shear`` (n, N), ...
    S_t, S_f
        Similarities of eq 25 [%].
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

    def summary(self) -> dict:
        """The JSON summary ``nsbc-rt simulate --json`` prints for this run."""
        summary = {
            "controller": self.controller,
            "model": self.model,
            "scale": self.scale,
            "S_t": round(self.S_t, 4),
            "S_f": round(self.S_f, 4),
            "max_sliding_displacement_m": self.max_sliding_displacement_m,
            "max_drift_m": self.max_drift_m,
            "slid": self.slid,
            "max_abs_friction_coeff": float(np.max(np.abs(self.plant["friction_coeff"]),
                                                   initial=0.0)),
            "max_table_disp_m": float(np.max(np.abs(self.plant["table_disp_true"]),
                                             initial=0.0)),
            "max_drive_m": float(np.max(np.abs(self.parts["drive"]), initial=0.0)),
            "samples": int(self.time_s.size),
        }
        summary.update(self.extra)
        return summary


def closed_loop(design: ControllerDesign, reference: PreparedReference, config: Config,
                kernel: str = "numba", plant_overrides: dict | None = None
                ) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Run the read -> step -> write cycle over a whole reference.

    Returns
    -------
    table_accel, parts, plant
        Measured table acceleration, controller outputs, plant recording.
    """
    n = reference.accel_mps2.size
    plant_config = config.plant
    if plant_overrides:
        plant_config = replace(plant_config, **plant_overrides)
    controller = NsbcController(design, kernel=kernel)
    outputs = np.zeros((n, OUT_SIZE))
    table_accel = np.zeros(n)
    r_acc, r_vel, r_disp = reference.accel_mps2, reference.vel_mps, reference.disp_m
    with open_driver("sim", config, plant=plant_config, record_samples=n,
                     kernel=kernel) as driver:
        step = controller.step
        out = controller.out
        read = driver.read
        write = driver.write
        for k in range(n):
            measured = read()[MEAS_TABLE_ACCEL]
            write(step(r_acc[k], r_vel[k], r_disp[k], measured))
            table_accel[k] = measured
            outputs[k] = out
        plant = driver.recording()
    parts = {name: outputs[:, i] for i, name in enumerate(OUTPUT_NAMES)}
    return table_accel, parts, plant


def simulate(config: Config, reference: PreparedReference, controller: str, model: str,
             kernel: str = "numba", plant_overrides: dict | None = None) -> RunResult:
    """Closed-loop simulation of one controller/model pair on the sim plant.

    Parameters
    ----------
    config
        Validated configuration (plant, system, models, controller settings).
    reference
        Prepared reference at the loop rate (already scaled).
    controller
        ``"ibc"`` or ``"nsbc"``.
    model
        Name of a model in ``config.models``.
    kernel
        ``"numba"`` or ``"python"`` (reference implementations).
    plant_overrides
        Fields of :class:`~nsbc_rt.config.PlantConfig` to replace for this run.
    """
    design = design_from_config(config, controller, model)
    table_accel, parts, plant = closed_loop(design, reference, config, kernel,
                                            plant_overrides)
    r_acc = reference.accel_mps2
    return RunResult(
        controller=controller,
        model=model,
        scale=reference.scale,
        sample_rate_hz=config.sample_rate_hz,
        time_s=np.arange(r_acc.size) / config.sample_rate_hz,
        reference_accel=r_acc,
        table_accel=table_accel,
        parts=parts,
        plant=plant,
        S_t=time_similarity(r_acc, table_accel),
        S_f=fourier_similarity(r_acc, table_accel, config.sample_rate_hz,
                               config.metrics.band_hz),
    )
