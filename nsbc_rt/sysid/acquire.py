"""Play an identification drive open loop and record drive and table displacement.

Outside the real-time world: this module prepares, runs and collects.  The
controller is the design of mode ``"open_loop"``
(:func:`nsbc_rt.control.design.design_controller`: drive = reference
displacement) stepped by :class:`~nsbc_rt.rt.controller.NsbcController`.
:func:`acquire_in_process` plays it through the daemon's executor, unpaced, on
the simulated plant (:func:`nsbc_rt.rt.offline.run_offline`: the same
supervisor, so a drive the daemon would refuse trips here too); the daemon's
own run of it is :func:`nsbc_rt.service.identification.acquire_through_daemon`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nsbc_rt.config import Config
from nsbc_rt.control.design import design_from_config
from nsbc_rt.errors import NsbcError
from nsbc_rt.rt.controller import NsbcController
from nsbc_rt.rt.offline import run_offline
from nsbc_rt.sysid.excitation import Excitation


class AcquisitionError(NsbcError, RuntimeError):
    """The identification run did not complete (fault, refusal, missing log)."""

    exit_code = 1


@dataclass
class Acquisition:
    """What an identification run recorded, sample by sample.

    Attributes
    ----------
    drive_m
        Drive u[k] written to the driver [m].
    table_disp_m, table_accel_mps2
        Measured table displacement [m] and acceleration [m/s^2] read at kT.
    sample_rate_hz
        Loop rate [Hz].
    source
        ``"in_process"`` or ``"daemon"``.
    plant
        The simulated plant's recording (in process on ``sim`` only), else {}.
    info
        Run id, log paths, state, faults (daemon) or the driver name.
    """

    drive_m: np.ndarray
    table_disp_m: np.ndarray
    table_accel_mps2: np.ndarray
    sample_rate_hz: float
    source: str
    plant: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def default_model(config: Config) -> str:
    """The model whose acceleration an open-loop run logs: the config's first."""
    if not config.models:
        raise AcquisitionError(f"{config.path}: open-loop runs need one [models.NAME] for the "
                               "logged model acceleration")
    return next(iter(config.models))


def acquire_in_process(config: Config, excitation: Excitation, *, model: str | None = None,
                       kernel: str = "numba") -> Acquisition:
    """Play ``excitation`` open loop on the simulated plant, in this process.

    Raises
    ------
    AcquisitionError
        If the supervisor stops the run (the faults are named).
    """
    design = design_from_config(config, "open_loop", model or default_model(config))
    reference = np.vstack([excitation.accel_mps2, excitation.vel_mps, excitation.disp_m])
    run = run_offline(config, NsbcController(design, kernel=kernel), reference,
                      backend="sim", kernel=kernel)
    if not run.completed:
        raise AcquisitionError(f"the identification drive was stopped by the supervisor: "
                               f"{', '.join(run.faults) or 'no fault'}")
    n = excitation.n_samples
    rows = run.rows
    recording = {name: values[:n] for name, values in run.plant.items()}
    return Acquisition(rows["drive"][:n].copy(), rows["table_disp"][:n].copy(),
                       rows["table_accel"][:n].copy(), config.sample_rate_hz, "in_process",
                       recording, {"driver": "sim", "model": design.model.name})
