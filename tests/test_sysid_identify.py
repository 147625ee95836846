"""``nsbc-rt identify``: open-loop mode, the in-process test on the paper's plant, files."""

from __future__ import annotations

import json
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from helpers import cli

from nsbc_rt.config import load_config, parse_config
from nsbc_rt.control.design import design_from_config
from nsbc_rt.control.frf import load_frf
from nsbc_rt.control.models import build_model
from nsbc_rt.errors import ModelError
from nsbc_rt.rt.controller import NsbcController
from nsbc_rt.sysid.excitation import ExcitationError
from nsbc_rt.sysid.identify import (
    IdentifyOptions,
    identify,
    make_excitation,
    stick_check,
    write_outputs,
)

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "configs" / "paper-sim.toml"
# eq 28 and the Section 3 parameters of the paper
EQ28_NUM = np.array([131.6, 78.96, 2.829e4])
EQ28_DEN = np.array([1.0, 9.665, 431.5, 1980.0, 2.829e4])
TRUE = {"c0": 4780.0, "k0": 71060.0, "c2": 120.0, "k2": 43000.0}


@pytest.fixture(scope="module")
def config():
    return load_config(PAPER)


@pytest.fixture(scope="module")
def short_run(config):
    """120 s at 10 mm on the simulated plant (sensor noise on), in process, 40 s segments."""
    return identify(config, IdentifyOptions(amplitude_mm=10.0, duration_s=120.0,
                                            segment_s=40.0))


@pytest.mark.parametrize("kernel", ["numba", "python"])
def test_open_loop_mode_drives_the_reference_displacement(config, kernel):
    design = design_from_config(config, "open_loop", "LM1")
    assert (design.q_acc, design.q_vel, design.q_disp) == (0.0, 0.0, 1.0)
    assert not np.any(design.sigma_sos[:, :3]) and design.error_sos is None
    controller = NsbcController(design, kernel=kernel)
    rng = np.random.default_rng(0)
    for r_acc, r_vel, r_disp, measured in rng.standard_normal((200, 4)):
        assert controller.step(r_acc, r_vel, r_disp, measured) == r_disp
    with pytest.raises(ModelError, match="open_loop"):
        design_from_config(config, "closed", "LM1")


def test_identification_on_the_paper_plant(short_run):
    summary = short_run.summary()
    # the structure stayed stuck, with the predicted and the simulated friction demand
    stick = summary["stick"]
    assert not stick["sim_slipped"] and stick["margin"] > 2.0
    assert stick["required_mu_peak"] == pytest.approx(stick["sim_friction_coeff_peak"],
                                                      rel=0.05)
    # 120 s is 5 segments: c0, k0, k2 within 1 %, c2 within 5 % of paper Sec. 3.1.1
    for name, value in TRUE.items():
        assert summary[name] == pytest.approx(value, rel=0.05 if name == "c2" else 0.01), name
    # the rational fit within 5 % of eq 28, coefficient by coefficient
    np.testing.assert_allclose(summary["num"], EQ28_NUM, rtol=0.05)
    np.testing.assert_allclose(summary["den"], EQ28_DEN, rtol=0.05)
    assert summary["den"][0] == 1.0
    assert summary["rational_fit"]["converged"]
    # both fits are at the noise level: the squared error over the H1 variance (frf.py;
    # magnitude and phase each contribute one variance, so 2 is expected) has median ~2
    for response in short_run.responses().values():
        normalised = (np.abs(response - short_run.frf.response)
                      / np.abs(short_run.frf.response) / short_run.frf.relative_std()) ** 2
        assert 1.0 < np.median(normalised) < 3.0
    assert 0.9 < summary["coherence"]["median"] <= 1.0
    assert summary["source"] == "in_process"


def test_outputs_files_and_model_toml_in_a_config(short_run, tmp_path):
    files = write_outputs(short_run, tmp_path / "out")
    frf = load_frf(files["frf"])
    np.testing.assert_array_equal(frf.response, short_run.frf.response)
    assert frf.amplitude_mm == 10.0 and frf.sample_rate_hz == 1000.0
    assert Path(files["plot"]).stat().st_size > 10_000
    assert json.loads(Path(files["summary"]).read_text())["num"] == short_run.summary()["num"]
    # the model file's tables are valid [models.NAME] of a config and build inverse models
    snippet = Path(files["model"]).read_text()
    data = tomllib.loads(PAPER.read_text() + "\n" + snippet)
    merged = parse_config(data, "merged")
    for name in ("identified", "identified_physical"):
        model = build_model(merged.model(name))
        assert model.den[0] == 1.0 and len(model.num) == 3
    np.testing.assert_allclose(build_model(merged.model("identified")).num,
                               short_run.rational.num, rtol=1e-15)


def test_stick_check_flags_an_excitation_that_would_slide(config):
    # 3 m/s^2 at 1 Hz: in steady state the storey (2.33 Hz, zeta 0.02) moves 1/(1 -
    # (1/2.33)^2) = 1.23 times the table, so mu = (225 + 200 * 1.23) * 3 / (425 * 9.81)
    # = 0.338 (plus the start transient of the abrupt sine), more than mu_max = 0.22
    t = np.arange(20_000) / 1000.0
    accel = 3.0 * np.sin(2 * np.pi * 1.0 * t)
    check = stick_check(config.system, accel, 1000.0, 0.22)
    assert 0.338 <= check["required_mu_peak"] < 0.338 * 1.3
    assert check["margin"] < 1.0


def test_excitation_beyond_the_safety_limits_is_refused(config):
    with pytest.raises(ExcitationError, match="velocity"):
        make_excitation(config, IdentifyOptions(amplitude_mm=40.0, duration_s=120.0))


def test_cli_identify_json(tmp_path):
    out = tmp_path / "id"
    result = subprocess.run(
        [*cli(), "identify", "--config", str(PAPER), "--amplitude-mm", "2", "--duration",
         "110", "--segment", "20", "--out", str(out), "--json",
         "--write-model", str(tmp_path / "snippet.toml")],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert {"num", "den", "c0", "k0", "c2", "k2", "rational_fit", "physical_fit",
            "coherence", "stick", "files"} <= summary.keys()
    assert len(summary["num"]) == 3 and len(summary["den"]) == 5
    for key in ("frf", "model", "plot", "summary"):
        assert Path(summary["files"][key]).is_file()
    assert (tmp_path / "snippet.toml").read_text() == (out / "model.toml").read_text()
    bad = subprocess.run([*cli(), "identify", "--config", str(PAPER), "--amplitude-mm", "80",
                          "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "safety" in bad.stderr


@pytest.mark.slow
def test_must_show_identification_at_10_mm(tmp_path):
    """docs/REPRODUCTION.md: the issue's command, 300 s at 10 mm, all within 5 %."""
    result = subprocess.run(
        [*cli(), "identify", "--config", str(PAPER), "--amplitude-mm", "10", "--json",
         "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    np.testing.assert_allclose(summary["num"], EQ28_NUM, rtol=0.05)
    np.testing.assert_allclose(summary["den"], EQ28_DEN, rtol=0.05)
    for name, value in TRUE.items():
        assert summary[name] == pytest.approx(value, rel=0.05), name
    assert not summary["stick"]["sim_slipped"]
