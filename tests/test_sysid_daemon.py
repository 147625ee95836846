"""``nsbc-rt identify --daemon``: the excitation played open loop through the real daemon."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import cli, paper_daemon

from nsbc_rt.config import load_config
from nsbc_rt.rt.states import State
from nsbc_rt.service.mcap_read import read_run
from nsbc_rt.sysid.identify import IdentifyOptions, make_excitation

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "configs" / "paper-sim.toml"


@pytest.fixture()
def daemon(tmp_path):
    """A daemon on its own port, rig name, run and shared-memory folders."""
    with paper_daemon(tmp_path, "sysid") as running:
        yield running


@pytest.mark.slow
def test_identify_through_the_daemon(daemon):
    proc, config, folder = daemon
    args = ["--amplitude-mm", "10", "--duration", "40", "--band", "0.5,50", "--segment", "10"]
    result = subprocess.run(
        [*cli(), "identify", "--config", str(config), *args, "--daemon", "--json", "--quiet",
         "--out", str(folder / "id")], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr + (folder / "daemon.log").read_text()
    summary = json.loads(result.stdout)
    assert summary["source"] == "daemon" and summary["run"]["state"] == "IDLE"
    # the log holds the open-loop run: the drive is the excitation, sample for sample
    run = read_run(summary["run"]["log"][0])
    assert run["manifest"]["controller"] == "open_loop"
    running = run["state"] == State.RUNNING
    loaded = load_config(config)
    excitation = make_excitation(loaded, IdentifyOptions(
        amplitude_mm=10.0, duration_s=40.0, band_hz=(0.5, 50.0), segment_s=10.0))
    np.testing.assert_array_equal(run["drive"][running], excitation.disp_m)
    # 40 s in 10 s segments is a coarse test: the table's parameters within 5 %; c2 (the
    # storey's anti-resonance, smeared by 10 s segments, see docs/IDENTIFICATION.md) is
    # only checked to be positive and of the right order
    for name, value in {"c0": 4780.0, "k0": 71060.0, "k2": 43000.0}.items():
        assert summary[name] == pytest.approx(value, rel=0.05), name
    assert 60.0 < summary["c2"] < 240.0
    assert not summary["stick"].get("sim_slipped", False)
    assert summary["stick"]["margin"] > 2.0
    assert "sim_slipped" not in summary["stick"]  # the daemon path has no plant record
