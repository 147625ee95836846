"""``nsbc-rt record inspect|convert`` and the record options of simulate/load (real CLI)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import cli

from nsbc_rt.records import read_record

REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(REPO_ROOT / "configs" / "paper-sim.toml")


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*cli(), *args], capture_output=True, text=True, timeout=300,
                          cwd=REPO_ROOT)


def test_inspect_json(record_path) -> None:
    path = record_path("noto2024_jma_suzu_47274.csv")
    proc = run("record", "inspect", str(path), "--config", CONFIG, "--json", "--channel", "EW")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    for key in ("format", "npts", "dt_s", "pga_mps2", "pga_time_s", "channel", "pgv_mps",
                "pgd_m", "arias_mps", "d5_95_s", "metadata", "capability"):
        assert key in summary, key
    assert summary["format"] == "jma-csv" and summary["channel"] == "EW"
    assert summary["npts"] == 12000 and summary["dt_s"] == pytest.approx(0.01)
    assert round(summary["pga_mps2"] / 0.01, 1) == 1003.1  # the EW peak, 1003.1 gal
    assert summary["capability"]["fits"] is True


def test_inspect_refusal_plot_and_all_channels(record_path, tmp_path) -> None:
    path = record_path("ferndale2022_csmip_ce89486.v2")
    png = tmp_path / "fern.png"
    proc = run("record", "inspect", str(path), "--config", CONFIG, "--json", "--all-channels",
               "--scale", "8", "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["channel"] for r in rows] == ["180", "90", "Up"]
    for row in rows:
        assert open(row["plot"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    text = run("record", "inspect", str(record_path("kobe1995_jma_ns.AT2")), "--config", CONFIG,
               "--scale", "3")
    assert text.returncode == 0 and "DOES NOT FIT" in text.stdout
    assert "beyond the stroke limit 0.45 m" in text.stdout


def test_convert_round_trip(record_path, tmp_path) -> None:
    source = record_path("tohoku2011_knet_myg004.NS")
    record = read_record(source)
    csv = tmp_path / "myg004.csv"
    proc = run("record", "convert", str(source), str(csv), "--json")
    assert proc.returncode == 0, proc.stderr
    back = read_record(csv)  # the text reader reads the header's dt and units back
    assert back.metadata["format"] == "text" and back.dt_s == pytest.approx(0.01)
    np.testing.assert_allclose(back.accel_mps2, record.accel_mps2, rtol=1e-9, atol=1e-12)
    npz = tmp_path / "myg004.npz"
    proc = run("record", "convert", str(source), str(npz), "--prepared", "--rate", "200",
               "--config", CONFIG, "--window", "80,120", "--bandpass", "0.1,0")
    assert proc.returncode == 0, proc.stderr
    with np.load(npz) as data:
        assert data["time_s"][1] - data["time_s"][0] == pytest.approx(0.005)
        assert abs(data["disp_m"][-1]) < 1e-3 and abs(data["vel_mps"][-1]) < 1e-6
        meta = json.loads(str(data["metadata"]))
    assert [s["step"] for s in meta["steps"]][4] == "bandpass"
    target = tmp_path / "target.npz"
    proc = run("record", "convert", str(source), str(target), "--prepared", "--config", CONFIG,
               "--window", "80,120", "--target-pga", "5.0", "--scale", "0.5")
    assert proc.returncode == 0, proc.stderr
    with np.load(target) as data:
        meta = json.loads(str(data["metadata"]))
    scale = next(s for s in meta["steps"] if s["step"] == "scale")
    assert scale["target_pga_mps2"] == 5.0
    assert scale["factor"] == pytest.approx(0.5 * 5.0 / scale["pga_before_mps2"])


@pytest.mark.parametrize(("args", "text"), [
    (("record", "inspect", "{dat}"), "does not say its units"),
    (("record", "inspect", "{dat}", "--units", "g", "--channel", "EW"), "no channel 'EW'"),
    (("record", "inspect", "{dat}", "--format", "knet"), "Origin Time"),
    (("record", "convert", "{dat}", "out.xyz", "--units", "g"), "must end in .csv"),
    (("simulate", "--config", CONFIG, "--record", "{kobe}", "--scale", "3", "--quiet"),
     "the largest scale that fits is"),
    (("load", "{kobe}", "--config", CONFIG, "--scale", "3"), "beyond the stroke limit"),
])
def test_user_mistakes_are_one_line_exit_2(record_path, tmp_path, args, text) -> None:
    names = {"dat": str(record_path("elcentro1940_ns_timeacc.dat")),
             "kobe": str(record_path("kobe1995_jma_ns.AT2"))}
    argv = [a.format(**names) if "{" in a else a for a in args]
    argv = [str(tmp_path / a) if a == "out.xyz" else a for a in argv]
    proc = run(*argv)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and text in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
