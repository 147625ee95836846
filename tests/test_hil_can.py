"""Hardware in the loop over CAN, through the real CLI: the bus broker, the simulated
table (``nsbc-rt plant``) and the daemon (CAN backend) are separate processes.

The daemon plays the Kobe record (``nsbc-rt run``); the test judges the run from
its MCAP log and compares it with the in-process simulation of the same case.
Where SocketCAN exists, the same run goes over ``vcan0`` too.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import cli, free_port

from nsbc_rt.config import load_config
from nsbc_rt.records import read_record
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.service.mcap_read import read_run
from nsbc_rt.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
HIL = REPO / "configs" / "hil-can.toml"
KOBE = "kobe1995_jma_ns.AT2"
RUNNING = 3  # State.RUNNING in the MCAP's state column

pytestmark = pytest.mark.slow


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 60) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _children(pid: int) -> list[int]:
    """Child PIDs of ``pid`` (from /proc)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            found += [int(p) for p in (task / "children").read_text().split()]
    return found


class Rig:
    """Broker + plant node + daemon, each its own process, on a private bus and port."""

    def __init__(self, folder: Path, interface: str = "nsbc_ipc", channel: str | None = None):
        self.folder = folder
        self.interface = interface
        self.channel = channel or str(folder / "can0")
        rig = f"hil{os.getpid()}{folder.name[-6:].replace('_', '')}"
        text = HIL.read_text()
        edits = (('rig = "hil-can"', f'rig = "{rig}"'), ("port = 7448", f"port = {free_port()}"),
                 ('run_dir = "runs"', f'run_dir = "{folder / "runs"}"'),
                 ("ring_seconds = 10.0", f'ring_seconds = 10.0\nshm_dir = "{folder}"'),
                 ('interface = "nsbc_ipc"', f'interface = "{interface}"'),
                 ('channel = "/tmp/nsbc-can0"', f'channel = "{self.channel}"'))
        for old, new in edits:
            assert old in text, old
            text = text.replace(old, new)
        self.config_path = folder / "hil.toml"
        self.config_path.write_text(text)
        self.config = load_config(self.config_path)
        self.broker: subprocess.Popen | None = None
        self.plant: subprocess.Popen | None = None
        self.daemon: subprocess.Popen | None = None
        self.daemon_children: list[int] = []
        self._logs: list = []

    def _log(self, name: str):
        log = open(self.folder / f"{name}.log", "a")
        self._logs.append(log)
        return log

    def start_broker(self) -> None:
        if self.interface != "nsbc_ipc":
            return
        self.broker = subprocess.Popen([*cli(), "canbus", "--channel", self.channel,
                                        "--bitrate", "1000000", "--priority", "85"],
                                       stdout=subprocess.PIPE, stderr=self._log("broker"),
                                       text=True)
        assert "listening on" in self.broker.stdout.readline()

    def start_plant(self, *fault_options: str) -> None:
        self.plant_out = self.folder / f"plant-{time.monotonic_ns()}.out"
        self.plant = subprocess.Popen([*cli(), "plant", "--config", str(self.config_path),
                                       *fault_options], stdout=open(self.plant_out, "w"),
                                      stderr=self._log("plant"))
        deadline = time.monotonic() + 120
        while "simulated table on" not in self.plant_out.read_text():
            assert self.plant.poll() is None, (self.folder / "plant.log").read_text()
            assert time.monotonic() < deadline, "the plant node did not come up"
            time.sleep(0.2)

    def stop_plant(self) -> dict:
        """SIGTERM the plant node; its final counters."""
        _stop(self.plant)
        return json.loads(self.plant_out.read_text().strip().splitlines()[-1])

    def start_daemon(self) -> None:
        self.daemon = subprocess.Popen([*cli(), "daemon", "--config", str(self.config_path)],
                                       stdout=self._log("daemon"), stderr=subprocess.STDOUT,
                                       cwd=self.folder)
        deadline = time.monotonic() + 120
        while self.cli("status", "--json", timeout=60).returncode != 0:
            assert self.daemon.poll() is None, (self.folder / "daemon.log").read_text()
            assert time.monotonic() < deadline, "daemon did not come up"
            time.sleep(0.5)
        self.daemon_children = _children(self.daemon.pid)

    def cli(self, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run([*cli(), *args, "--config", str(self.config_path)],
                              capture_output=True, text=True, timeout=timeout)

    def run(self, record: Path, scale: float, controller: str = "nsbc") -> dict:
        result = self.cli("run", str(record), "--scale", str(scale), "--controller",
                          controller, "--model", "LM1", "--json", "--quiet")
        assert result.stdout.strip(), result.stderr
        summary = json.loads(result.stdout)
        summary["returncode"] = result.returncode
        return summary

    def close(self) -> None:
        if self.daemon is not None:
            _stop(self.daemon)
        for pid in self.daemon_children:  # only what this daemon started, if it is left
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        for proc in (self.plant, self.broker):
            if proc is not None:
                _stop(proc)
        for log in self._logs:
            log.close()
        for leftover in self.folder.glob("nsbc-*"):
            leftover.unlink()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hil")
    rig = Rig(folder)
    try:
        rig.start_broker()
        rig.start_plant()
        rig.start_daemon()
        yield rig
    finally:
        rig.close()


@pytest.fixture(scope="module")
def kobe(record_path) -> tuple[Path, object]:
    path = record_path(KOBE)
    return path, read_record(path)


def _offline(config, record, scale: float, controller: str):
    reference = prepare_reference(record, config.sample_rate_hz, scale, config.reference)
    return reference, simulate(config, reference, controller, "LM1")


def _check_complete_log(summary: dict, n_reference: int) -> dict:
    run = read_run(summary["log"][0]) if len(summary["log"]) == 1 else read_run(summary["log"])
    assert run["complete"] and run["dropped"] == 0
    np.testing.assert_array_equal(run["sample"], np.arange(run["sample"].size))
    assert np.count_nonzero(run["state"] == RUNNING) == n_reference
    return run


@pytest.mark.parametrize("scale", [0.2, 0.8])
def test_hil_kobe_nsbc_matches_the_in_process_simulation(rig, kobe, scale):
    path, record = kobe
    reference, offline = _offline(rig.config, record, scale, "nsbc")
    summary = rig.run(path, scale)
    print(f"HIL NSBC {scale}: S_f {summary['S_f']:.2f} (in-process {offline.S_f:.2f}), "
          f"S_t {summary['S_t']:.2f} (in-process {offline.S_t:.2f})")
    assert summary["returncode"] == 0 and summary["state"] == "IDLE", summary
    run = _check_complete_log(summary, reference.accel_mps2.size)
    driver = run["run_end"]["driver"]
    print(f"driver counters: {driver}")
    assert driver["samples"] > 0.99 * run["sample"].size
    assert summary["S_f"] >= 97.5
    assert abs(summary["S_f"] - offline.S_f) <= 1.0
