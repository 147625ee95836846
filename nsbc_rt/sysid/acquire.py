"""Play an identification drive open loop and record drive and table displacement.

Outside the real-time world: this module prepares, runs and collects.  Two
ways, one controller: the design of mode ``"open_loop"``
(:func:`nsbc_rt.control.design.design_controller`: drive = reference
displacement) stepped by :class:`~nsbc_rt.rt.controller.NsbcController`.

* :func:`acquire_in_process`: the read -> step -> write cycle of
  :mod:`nsbc_rt.simulate` on the configured driver, unpaced (fast on the
  simulated plant);
* :func:`acquire_through_daemon`: the excitation is loaded into a running
  daemon as a prepared reference with controller ``"open_loop"``, armed,
  started and waited for; the samples come from the run's MCAP log
  (:func:`nsbc_rt.service.mcap_read.read_run`).
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass, field

import numpy as np

from nsbc_rt.config import Config
from nsbc_rt.control.design import design_from_config
from nsbc_rt.errors import NsbcError
from nsbc_rt.hardware.driver import MEAS_TABLE_ACCEL, MEAS_TABLE_DISP
from nsbc_rt.hardware.registry import open_driver
from nsbc_rt.rt.controller import NsbcController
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
    """Play ``excitation`` open loop on the configured driver, in this process."""
    design = design_from_config(config, "open_loop", model or default_model(config))
    controller = NsbcController(design, kernel=kernel)
    n = excitation.n_samples
    drive = np.zeros(n)
    disp = np.zeros(n)
    accel = np.zeros(n)
    r_acc, r_vel, r_disp = excitation.accel_mps2, excitation.vel_mps, excitation.disp_m
    backend = config.plant.backend
    with open_driver(backend, config, record_samples=n, kernel=kernel) as driver:
        read, write, step = driver.read, driver.write, controller.step
        for k in range(n):
            measurement = read()
            accel[k] = measurement[MEAS_TABLE_ACCEL]
            disp[k] = measurement[MEAS_TABLE_DISP]
            drive[k] = step(r_acc[k], r_vel[k], r_disp[k], accel[k])
            write(drive[k])
        recording = driver.recording() if hasattr(driver, "recording") else {}
    return Acquisition(drive, disp, accel, config.sample_rate_hz, "in_process", recording,
                       {"driver": backend, "model": design.model.name})


def load_payload(excitation: Excitation, model: str) -> bytes:
    """The daemon's ``load`` payload for ``excitation`` in open-loop mode.

    The layout of :func:`nsbc_rt.service.daemon.decode_load_payload`.
    """
    metadata = {"controller": "open_loop", "model": model, "scale": 1.0,
                "sample_rate_hz": excitation.sample_rate_hz,
                "record": {"format": "identification excitation", **excitation.metadata},
                "preparation": []}
    buffer = io.BytesIO()
    np.savez(buffer, reference_accel=excitation.accel_mps2, reference_vel=excitation.vel_mps,
             reference_disp=excitation.disp_m,
             metadata=np.array(json.dumps(metadata, default=str)))
    return buffer.getvalue()


def acquire_through_daemon(config: Config, excitation: Excitation, *,
                           model: str | None = None, wait_s: float = 0.0,
                           log_timeout_s: float = 60.0, progress=None) -> Acquisition:
    """Play ``excitation`` open loop through the running daemon of ``config``.

    Parameters
    ----------
    progress
        Optional callable ``progress(done, total)`` called while waiting.

    Raises
    ------
    AcquisitionError
        If the run ends in FAULT or its log lacks samples.
    """
    from nsbc_rt.rt.states import State
    from nsbc_rt.service.client import DaemonClient
    from nsbc_rt.service.mcap_read import read_run
    from nsbc_rt.service.report import wait_for_log

    model = model or default_model(config)
    with DaemonClient(config.daemon, wait_s=wait_s) as client:
        loaded = client.request("load", load_payload(excitation, model))
        client.request("arm")
        client.request("start")
        total = int(loaded["samples"])
        while True:
            status = client.request("status")
            if progress is not None:
                progress(min(int(status["sample"]), total), total)
            if status["state"] in ("IDLE", "FAULT") and status["run_id"] == loaded["run_id"]:
                break
            time.sleep(0.2)
    if status["state"] == "FAULT":
        raise AcquisitionError(f"identification run {loaded['run_id']} ended in FAULT: "
                               f"{', '.join(status['faults']) or 'unknown'}")
    parts = wait_for_log(status["run_dir"], loaded["run_id"], timeout_s=log_timeout_s)
    run = read_run(parts, siblings=False)
    running = np.asarray(run["state"]) == State.RUNNING
    if int(np.count_nonzero(running)) < total or run["dropped"]:
        raise AcquisitionError(f"the log of run {loaded['run_id']} holds "
                               f"{int(np.count_nonzero(running))} of {total} running samples "
                               f"({run['dropped']} dropped)")
    pick = {name: np.asarray(run[name])[running][:total]
            for name in ("drive", "table_disp", "table_accel")}
    return Acquisition(pick["drive"], pick["table_disp"], pick["table_accel"],
                       float(run["sample_rate_hz"]), "daemon",
                       info={"run_id": loaded["run_id"], "log": [str(p) for p in parts],
                             "state": status["state"], "model": model})
