"""Pre-flight at arm and the divergence trip, through the real daemon.

The daemon runs the paper's plant with the table effects of
``configs/paper-experiment.toml`` (``[plant.table]``, friction 0.2):

* against the FRF of a 10 mm (peak) identification of that table, made in the
  test by the ``nsbc-rt identify`` code path (conftest ``experiment_frf``; 10 mm is
  the smallest amplitude whose FRF the margin analysis can use),
  arming NSBC with LM1 is refused with the margins and the suggested scale, and
  the suggested model arms;
* against the bare table of eq 27 (the paper's analysis) LM1 passes the
  pre-flight, and at 10 % Kobe it diverges as in the paper's Fig. 15: the
  supervisor's divergence detector trips, the table ramps down, the log has the
  FAULT event, and the drive and the table stay far inside the stroke.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
from test_daemon_faults import check_faulted_run, running_daemon

from nsbc_rt.config import load_config
from nsbc_rt.control.sweep import sweep
from nsbc_rt.service.mcap_read import read_run

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
EXPERIMENT = REPO / "configs" / "paper-experiment.toml"


def experiment_edits() -> tuple[tuple[tuple[str, str], ...], str]:
    """Edits that turn the paper-sim daemon config of test_daemon_faults into the
    experiment's plant: friction 0.2 and the [plant.table] section, copied."""
    text = EXPERIMENT.read_text()
    start = text.index("\n[plant.table]") + 1
    table = text[start:text.index("\n\n", start)]
    replace = (("mu_max = 0.22", "mu_max = 0.20"), ("mu_min = 0.15", "mu_min = 0.136"))
    return replace, table + "\n"


def test_arm_is_refused_below_the_margin_with_the_numbers_and_the_suggested_scale(
        tmp_path, record_path, experiment_frf):
    replace, table = experiment_edits()
    experiment = load_config(EXPERIMENT)
    pre = experiment.preflight                   # the shipped minimums
    against_frf = dataclasses.replace(experiment, preflight=dataclasses.replace(
        pre, plant="frf", frf_file=str(experiment_frf)))
    expected = sweep(against_frf, "LM1").recommended   # what the daemon must suggest
    assert expected is not None and expected.factor > 1.0
    append = (table + f'\n[preflight]\nplant = "frf"\nfrf_file = "{experiment_frf}"\n'
              f"min_gain_margin_db = {pre.min_gain_margin_db!r}\n"
              f"min_phase_margin_deg = {pre.min_phase_margin_deg!r}\n"
              f'\n[models."LMrec"]\nkind = "physical"\ntable_scale = {expected.factor!r}\n')
    record = str(record_path("kobe1995_jma_ns.AT2"))
    with running_daemon(tmp_path / "d", replace=replace, append=append) as daemon:
        loaded = daemon.cli("load", record, "--scale", "0.1", "--model", "LM1")
        assert loaded.returncode == 0, loaded.stderr
        refused = daemon.cli("arm")
        assert refused.returncode == 2, (refused.stdout, refused.stderr)
        lines = [line for line in refused.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and "Traceback" not in refused.stderr, refused.stderr
        line = lines[0]
        assert "pre-flight" in line and "model 'LM1'" in line, line
        gm = float(re.search(r"gain margin (-?[\d.]+) dB \(min "
                             f"{pre.min_gain_margin_db:g}" r" dB\)", line).group(1))
        # LM1 against the identified FRF: the 30 Hz mode makes the loop unstable
        # (docs/REPRODUCTION.md, "stability --sweep": -1.9 dB with a 300 s test, -2.1 and
        # -1.3 dB with 120 s tests of seeds 0 and 1)
        assert gm < 0.0 and "closed loop UNSTABLE" in line, line
        assert "frf-10mm.npz" in line and "10 mm peak" in line, line
        factor = float(re.search(r"suggested: table damping/stiffness x([\d.]+)", line)
                       .group(1))
        assert factor == pytest.approx(expected.factor), line
        assert 1.2 <= factor <= 2.0, line
        assert daemon.status()["state"] == "LOADED"
        # the suggested model arms
        assert daemon.cli("unload").returncode == 0
        loaded = daemon.cli("load", record, "--scale", "0.1", "--model", "LMrec")
        assert loaded.returncode == 0, loaded.stderr
        armed = daemon.cli("arm", "--json")
        assert armed.returncode == 0, armed.stderr
        assert json.loads(armed.stdout)["state"] == "ARMED"
        assert daemon.cli("disarm").returncode == 0
        # IBC has no sigma loop: no pre-flight
        assert daemon.cli("unload").returncode == 0
        loaded = daemon.cli("load", record, "--scale", "0.1", "--model", "LM1",
                            "--controller", "ibc")
        assert loaded.returncode == 0, loaded.stderr
        assert daemon.cli("arm").returncode == 0
        assert daemon.cli("disarm").returncode == 0


def test_nsbc_lm1_at_10_percent_diverges_and_the_supervisor_ramps_down_inside_the_stroke(
        tmp_path, record_path):
    replace, table = experiment_edits()
    append = table + "\n[preflight]\nmin_gain_margin_db = 3.0\n"   # eq 27: LM1 has 13.7 dB
    with running_daemon(tmp_path, replace=replace, append=append) as daemon:
        code, summary = daemon.run(str(record_path("kobe1995_jma_ns.AT2")), "--scale", "0.1",
                                   "--model", "LM1")
        assert code == 1 and summary["state"] == "FAULT", summary
        assert "DIVERGENCE" in summary["faults"], summary
        assert "DRIVE_STROKE" not in summary["faults"], summary
        run = read_run(summary["log"][0])
        event = check_faulted_run(run, daemon.config, "DIVERGENCE")
        limits = daemon.config.safety
        # tripped within seconds of the start, long before the stroke: the drive and the
        # table stay a small fraction of their limits through the trip and the ramp
        assert event["trip_time_s"] < 6.0, event
        assert np.max(np.abs(run["drive"])) < 0.2 * limits.drive_stroke_m
        assert np.max(np.abs(run["table_disp"])) < 0.2 * daemon.config.plant.stroke_m
        # the instability shows before the trip: sigma oscillates well above the noise
        trip = event["trip_sample"]
        assert np.std(run["sigma"][trip - 200:trip]) > 10 * daemon.config.plant.\
            accel_noise_rms_mps2
        daemon.clear_to_idle()
