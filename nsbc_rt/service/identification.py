"""Identification through the running daemon: the excitation as an open-loop run.

The excitation is loaded into the daemon as a prepared reference with controller
``"open_loop"``, armed, started and waited for; the samples come from the
run's MCAP log (:func:`nsbc_rt.service.mcap_read.read_run`).  The in-process
alternative is :func:`nsbc_rt.sysid.acquire.acquire_in_process`.  Not
real-time.
"""

from __future__ import annotations

import io
import json
import time

import numpy as np

from nsbc_rt.config import Config
from nsbc_rt.rt.states import State
from nsbc_rt.sysid.acquire import Acquisition, AcquisitionError, default_model
from nsbc_rt.sysid.excitation import Excitation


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
