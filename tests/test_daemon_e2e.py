"""End to end: the daemon's real processes, real Zenoh on loopback, the real CLI."""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_log_ends_at_rest, cli, paper_daemon

from nsbc_rt.config import load_config
from nsbc_rt.records import read_record
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.service.mcap_read import read_run
from nsbc_rt.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "configs" / "paper-sim.toml"


@pytest.fixture()
def daemon(tmp_path):
    """A daemon on its own port, rig name, run and shared-memory folders."""
    with paper_daemon(tmp_path, "test") as running:
        yield running


def _run(config: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*cli(), *args, "--config", str(config)], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_run_kobe_80_percent_through_the_daemon(daemon, record_path):
    proc, config, folder = daemon
    kobe = record_path("kobe1995_jma_ns.AT2")
    result = _run(config, "run", str(kobe), "--scale", "0.8", "--json", "--quiet")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert {"S_t", "S_f", "samples", "log", "state", "faults"} <= summary.keys()
    assert summary["state"] == "IDLE" and summary["faults"] == []
    # the MCAP alone: every sample, no gaps in the counter
    run = read_run(summary["log"][0])
    loaded = load_config(config)
    reference = prepare_reference(read_record(kobe), loaded.sample_rate_hz, 0.8,
                                  loaded.reference)
    n_reference = reference.accel_mps2.size
    assert run["complete"] and run["dropped"] == 0
    np.testing.assert_array_equal(run["sample"], np.arange(run["sample"].size))
    assert run["sample"].size == run["run_end"]["samples"]
    running = run["state"] == 3
    assert np.count_nonzero(running) == n_reference  # duration x rate
    assert_log_ends_at_rest(run, loaded.safety)  # the run ended once the table had settled
    # the log holds what re-simulates the run: the manifest's reference is the one played
    np.testing.assert_allclose(run["manifest"]["reference"]["reference_accel"],
                               reference.accel_mps2, rtol=0, atol=1e-12)
    offline = simulate(loaded, reference, "nsbc", "LM1")
    assert summary["S_f"] >= 97.5
    assert abs(summary["S_f"] - offline.S_f) <= 0.5
    # report from the log alone gives the same numbers
    report = subprocess.run([*cli(), "report", *summary["log"], "--json"],
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    from_log = json.loads(report.stdout)
    assert from_log["S_f"] == pytest.approx(summary["S_f"], abs=1e-9)
    assert from_log["dropped"] == 0 and from_log["samples"] == summary["samples"]
    # SIGTERM: clean exit, shared memory removed
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0
    assert not list(folder.glob("nsbc-*"))


@pytest.mark.slow
def test_illegal_commands_and_bad_payloads_are_refused(daemon):
    proc, config, _ = daemon
    started = _run(config, "start")
    assert started.returncode == 2 and "Traceback" not in started.stderr
    assert "cannot start in IDLE" in started.stderr
    cleared = _run(config, "clear")
    assert cleared.returncode == 2 and "only a FAULT can be cleared" in cleared.stderr
    # a raw, malformed load payload gets an error reply; the daemon lives on
    from nsbc_rt.service.client import DaemonClient

    with DaemonClient(load_config(config).daemon) as client:
        with pytest.raises(Exception, match="not a valid reference"):
            client.request("load", b"definitely not an npz")
        assert client.request("status")["state"] == "IDLE"
    assert proc.poll() is None
