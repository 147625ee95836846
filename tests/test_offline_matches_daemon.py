"""The daemon and the offline runs are one executor: the same trips, the same ramp.

Through the real daemon (its processes, Zenoh on loopback, the CLI): a case the
supervisor stops (LM1 on the experiment table, which diverges; a drive velocity
limit that the record check does not cover) ends in FAULT with the same flag as
``simulate`` reports offline.  Then the daemon's own log is replayed through
the offline executor on a driver that plays back the logged measurements: the
drive it writes, the trip included and every sample of the ramp-down after it,
is the daemon's, sample by sample and bit for bit.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import cli, paper_daemon

from nsbc_rt.config import load_config
from nsbc_rt.hardware import registry
from nsbc_rt.hardware.driver import (
    MEAS_SAMPLE,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    MEASUREMENT_SIZE,
    Driver,
)
from nsbc_rt.records import read_record
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.rt.controller import NsbcController
from nsbc_rt.rt.offline import run_offline
from nsbc_rt.rt.states import State
from nsbc_rt.service.mcap_read import read_run
from nsbc_rt.simulate import simulate

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
KOBE = "kobe1995_jma_ns.AT2"


class ReplayDriver(Driver):
    """A logged run's measurements, played back one per sample; the drives are kept."""

    def __init__(self, sample_rate_hz: float, table_accel: np.ndarray,
                 table_disp: np.ndarray) -> None:
        super().__init__(sample_rate_hz)
        self.table_accel = np.asarray(table_accel, dtype=float)
        self.table_disp = np.asarray(table_disp, dtype=float)
        self.drives = np.zeros(self.table_accel.size)
        self.k = 0
        self.measurement = np.zeros(MEASUREMENT_SIZE)
        self._load(0)

    @classmethod
    def from_config(cls, config, **overrides) -> ReplayDriver:
        return cls(config.sample_rate_hz, **overrides)

    def _load(self, k: int) -> None:
        last = self.table_accel.size - 1
        self.measurement[MEAS_TABLE_ACCEL] = self.table_accel[min(k, last)]
        self.measurement[MEAS_TABLE_DISP] = self.table_disp[min(k, last)]
        self.measurement[MEAS_SAMPLE] = k

    def read(self) -> np.ndarray:
        return self.measurement

    def write(self, drive_m: float) -> None:
        if self.k < self.drives.size:
            self.drives[self.k] = drive_m
        self.k += 1
        self._load(self.k)


@pytest.fixture()
def replay_backend(monkeypatch):
    monkeypatch.setattr(registry, "_registered", {})
    registry.register_backend("replay", ReplayDriver)


def _run(config: Path, *args: str) -> dict:
    proc = subprocess.run([*cli(), "run", *args, "--config", str(config), "--json",
                           "--quiet"], capture_output=True, text=True, timeout=300)
    assert proc.stdout, proc.stderr
    return json.loads(proc.stdout)


def _replay(config, log: dict):
    """The daemon's logged run through the offline executor on its logged measurements."""
    manifest = log["manifest"]
    packed = {name: np.asarray(value) for name, value in manifest["design"].items()}
    packed["sections"] = packed["sections"].astype(np.int64)
    packed["delay_samples"] = packed["delay_samples"].astype(np.int64)
    reference = np.vstack([manifest["reference"][name] for name in
                           ("reference_accel", "reference_vel", "reference_disp")])
    controller = NsbcController.from_packed(packed)
    return run_offline(config, controller, reference, backend="replay",
                       driver_options={"table_accel": log["table_accel"],
                                       "table_disp": log["table_disp"]})


def _assert_same_run(daemon_log: dict, offline) -> None:
    assert daemon_log["dropped"] == 0 and daemon_log["complete"]
    assert not np.any(np.asarray(daemon_log["fault_flags"]).astype(int) & (1 << 6))  # OVERRUN
    for name in ("drive", "sigma", "u_r", "u_sigma", "fault_flags", "state"):
        np.testing.assert_array_equal(offline.rows[name], daemon_log[name], err_msg=name)


def test_divergence_trips_offline_and_in_the_daemon_with_the_same_ramp(tmp_path, record_path,
                                                                       replay_backend):
    kobe = record_path(KOBE)
    # the shipped pre-flight checks eq 27 (the bare table), which LM1 passes (13.7 dB)
    with paper_daemon(tmp_path, "exp", "paper-experiment.toml") as daemon:
        _, config_path, _ = daemon
        summary = _run(config_path, str(kobe), "--scale", "0.1", "--controller", "nsbc",
                       "--model", "LM1")
    assert summary["state"] == "FAULT" and "DIVERGENCE" in summary["faults"], summary
    config = load_config(config_path)
    offline = simulate(config, prepare_reference(read_record(kobe), config.sample_rate_hz,
                                                 0.1, config.reference), "nsbc", "LM1")
    assert "DIVERGENCE" in offline.faults and not offline.completed
    log = read_run(summary["log"][0])
    replay = _replay(config, log)
    _assert_same_run(log, replay)
    ramp = np.asarray(log["state"]) == int(State.RAMP_DOWN)
    assert np.count_nonzero(ramp) > 10 and log["drive"][-1] == 0.0
    assert replay.faults == summary["faults"] and not replay.completed


def test_a_velocity_limit_the_record_check_passes_trips_in_both(tmp_path, record_path,
                                                                replay_backend):
    """Kobe 80 % on the paper's plant: the reference peaks at 0.73 m/s, NSBC's drive at
    1.42 m/s (stick-slip spikes through K_sigma); a 1.1 m/s limit lets the record in."""
    kobe = record_path(KOBE)
    limit = ("drive_velocity_mps = 3.0", "drive_velocity_mps = 1.1")
    with paper_daemon(tmp_path, "vel", edits=(limit,)) as daemon:
        _, config_path, _ = daemon
        summary = _run(config_path, str(kobe), "--scale", "0.8")
    config = load_config(config_path)
    reference = prepare_reference(read_record(kobe), config.sample_rate_hz, 0.8,
                                  config.reference)
    assert np.max(np.abs(reference.vel_mps)) < config.safety.drive_velocity_mps
    assert summary["state"] == "FAULT" and "DRIVE_VELOCITY" in summary["faults"], summary
    offline = simulate(config, reference, "nsbc", "LM1")
    assert "DRIVE_VELOCITY" in offline.faults and not offline.completed
    log = read_run(summary["log"][0])
    _assert_same_run(log, _replay(config, log))
