"""Model design by a table-scale margin sweep (``nsbc-rt stability --sweep``, [preflight])."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from helpers import cli

from nsbc_rt.config import PreflightConfig, load_config, parse_config
from nsbc_rt.control.frf import Frf, save_frf
from nsbc_rt.control.models import build_model, stick_state_g0d
from nsbc_rt.control.stability import analyse
from nsbc_rt.control.sweep import (
    MeasuredPlant,
    margins_ok,
    preflight_check,
    read_plant_frf,
    scaled_spec,
    sweep,
)
from nsbc_rt.errors import ConfigError, ModelError

REPO = Path(__file__).resolve().parents[1]
SIM = REPO / "configs" / "paper-sim.toml"
EXPERIMENT = REPO / "configs" / "paper-experiment.toml"
FREQ = np.geomspace(0.05, 60.0, 3000)


def exact_frf(freq_hz: np.ndarray, values: np.ndarray, amplitude_mm: float = 2.0) -> Frf:
    """An Frf holding ``values`` at ``freq_hz`` with coherence 1."""
    return Frf(freq_hz, values, np.ones(freq_hz.size), amplitude_mm, 1000.0, 1, float("nan"))


def write_exact(path: Path, frf: MeasuredPlant) -> Path:
    """Save the FRF of ``frf`` as an ``frf.npz`` (:func:`save_frf`)."""
    return save_frf(frf.frf, path)


def mode_frf(config, zeta: float, freq_hz: np.ndarray = FREQ, f_mode: float = 30.0
             ) -> MeasuredPlant:
    """Exact FRF y0/u of the stick-state table (eq 21) x actuator mode x delay tau."""
    s = 2j * np.pi * freq_hz
    num, den = stick_state_g0d(config.system)
    omega = 2 * np.pi * f_mode
    values = (np.polyval(num, s) / np.polyval(den, s) * np.exp(-s * config.system.delay_s)
              * omega ** 2 / (s * s + 2 * zeta * omega * s + omega ** 2))
    return MeasuredPlant(exact_frf(freq_hz, values))


# --------------------------------------------------------------------------- FRF files
def test_frf_files_are_read_with_the_one_reader(tmp_path):
    # one reader of frf.npz (nsbc_rt.control.frf.load_frf); its errors become ModelError
    config = load_config(SIM)
    frf = mode_frf(config, 0.08)
    back = read_plant_frf(write_exact(tmp_path / "a.npz", frf))
    np.testing.assert_array_equal(back.frf.freq_hz, frf.frf.freq_hz)
    np.testing.assert_array_equal(back.frf.response, frf.frf.response)
    assert back.frf.amplitude_mm == 2.0 and back.frf.sample_rate_hz == 1000.0
    assert back.label == "measured FRF (2 mm peak, a.npz)"
    np.savez(tmp_path / "b.npz", freq_hz=FREQ, frf_real=frf.frf.response.real)
    with pytest.raises(ModelError, match="b.npz: not a valid frf.npz"):
        read_plant_frf(tmp_path / "b.npz")
    (tmp_path / "c.npz").write_text("not a zip")
    with pytest.raises(ModelError, match="not a valid frf.npz"):
        read_plant_frf(tmp_path / "c.npz")
    with pytest.raises(ModelError, match="not a valid frf.npz"):
        read_plant_frf(tmp_path / "missing.npz")
    backwards = MeasuredPlant(exact_frf(FREQ[::-1], frf.frf.response))
    with pytest.raises(ModelError, match="increasing"):
        read_plant_frf(write_exact(tmp_path / "d.npz", backwards))
    nan = MeasuredPlant(exact_frf(FREQ, np.where(FREQ > 10, np.nan, frf.frf.response)))
    with pytest.raises(ModelError, match="non-finite"):
        read_plant_frf(write_exact(tmp_path / "e.npz", nan))


# --------------------------------------------------------------------------- margins
def test_frf_path_agrees_with_the_rational_analysis():
    # Reference: stability.analyse with the rational stick-state plant (eq 21, the
    # exact table without effects); the FRF path on 3000 samples of the same response
    # must give the same margins to interpolation accuracy.
    config = load_config(SIM)
    lm1 = build_model(config.model("LM1"))
    plant = dataclasses.replace(lm1, name="stick", num=lm1.num, den=lm1.den)
    spec = config.model("LM1.5")
    exact = analyse(spec, plant=plant)
    s = 2j * np.pi * FREQ
    frf = MeasuredPlant(exact_frf(FREQ, lm1.g0d(s) * np.exp(-s * lm1.delay_s), 10.0))
    point = sweep(config, "LM1.5", [1.0], frf).points[0]
    assert point.result.gain_margin_db == pytest.approx(exact.gain_margin_db, abs=0.02)
    assert point.result.phase_crossover_hz == pytest.approx(exact.phase_crossover_hz,
                                                            rel=2e-3)
    assert point.result.stable and exact.stable


def test_bare_table_sweep_matches_stability_and_lm15_has_the_larger_margin():
    config = load_config(SIM)
    result = sweep(config, "LM1", [1.0, 1.5], use_configured_plant=False)
    lm1, lm15 = result.points
    # nsbc-rt stability (tests/test_stability.py): LM1 13.68 dB, LM1.5 24.55 dB
    assert lm1.result.gain_margin_db == pytest.approx(
        analyse(config.model("LM1"), config.system).gain_margin_db, abs=1e-6)
    assert lm15.result.gain_margin_db == pytest.approx(
        analyse(config.model("LM1.5"), config.system).gain_margin_db, abs=1e-6)
    assert lm15.result.gain_margin_db > lm1.result.gain_margin_db + 8
    assert lm1.passes and result.recommended.factor == 1.0


def test_lightly_damped_mode_flags_lm1_and_the_sweep_recommends_a_larger_scale():
    config = load_config(SIM)
    frf = mode_frf(config, 0.08)
    result = sweep(config, "LM1", [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6], frf,
                   min_gain_margin_db=6.0, min_phase_margin_deg=30.0)
    first = result.points[0]
    assert not first.result.stable and first.result.gain_margin_db < 0
    # the crossing is at the mode's side of the F_sigma band
    assert 20.0 < first.result.phase_crossover_hz < 30.0
    best = result.recommended
    assert best is not None and 1.1 <= best.factor <= 1.6
    # the smallest: every smaller factor fails, and the recommended one passes
    assert all(not p.passes for p in result.points if p.factor < best.factor)
    assert margins_ok(best.result, 6.0, 30.0)
    assert best.damping_scale == best.stiffness_scale == best.factor
    summary = json.loads(json.dumps(result.summary()))
    assert summary["recommended_factor"] == best.factor
    assert len(summary["points"]) == 7 and summary["plant"].startswith("measured FRF")


def test_margins_ok_treats_no_crossing_as_infinite():
    config = load_config(SIM)
    result = analyse(config.model("LM1"), config.system)
    assert margins_ok(result, 13.0, 50.0)
    assert not margins_ok(result, 14.0, 50.0)
    assert not margins_ok(result, 13.0, 51.0)
    none = dataclasses.replace(result, gain_margin_db=None, phase_margin_deg=None)
    assert margins_ok(none, 99.0, 179.0)
    assert not margins_ok(dataclasses.replace(none, stable=False), 0.0, 0.0)


def test_scaled_spec_multiplies_the_models_own_scales():
    config = load_config(SIM)
    spec = scaled_spec(config.model("LM1.5"), 2.0)
    assert spec.damping_scale == spec.stiffness_scale == 3.0
    with pytest.raises(ModelError, match="transfer function"):
        sweep(config, "eq28", [1.0])


def test_preflight_check_numbers_and_suggestion(tmp_path):
    config = load_config(SIM)
    path = write_exact(tmp_path / "f.npz", mode_frf(config, 0.08))
    pre = PreflightConfig(plant="frf", frf_file=str(path), sweep_scales=(1.0, 2.0, 0.1),
                          min_phase_margin_deg=25.0)
    config = dataclasses.replace(config, preflight=pre)
    verdict = preflight_check(config, "LM1")
    assert not verdict.ok
    assert "gain margin -" in verdict.message and "UNSTABLE" in verdict.message
    assert "suggested: table damping/stiffness x" in verdict.message
    factor = verdict.details["suggested_factor"]
    assert factor == sweep(config, "LM1").recommended.factor
    assert "\n" not in verdict.message
    ok = preflight_check(config, "LM1.5")
    assert ok.ok, ok.message
    tf = preflight_check(config, "eq28")          # as LM1 but a transfer function
    assert not tf.ok and "no scale suggested" in tf.message


# --------------------------------------------------------------------------- config
def test_preflight_section_parses_and_rejects_mistakes():
    base = SIM.read_text()
    text = base + '\n[preflight]\nplant = "frf"\nfrf_file = "frf.npz"\nmin_gain_margin_db = 4\n'
    config = parse_config(tomllib.loads(text), "/x/y/c.toml")
    assert config.preflight.frf_path(config.path) == Path("/x/y/frf.npz")
    assert config.preflight.min_gain_margin_db == 4.0
    assert PreflightConfig().scales()[:3] == [1.0, 1.05, 1.1]
    assert PreflightConfig().scales()[-1] == 2.5 and len(PreflightConfig().scales()) == 31
    for bad, key in (('plant = "frf"\n', "preflight.frf_file"),
                     ('frf_file = "a.npz"\n', "preflight.frf_file"),
                     ("sweep_scales = [2.0, 1.0, 0.1]\n", "preflight.sweep_scales"),
                     ("min_gain_margin_db = -1\n", "preflight.min_gain_margin_db"),
                     ("margin = 1\n", "preflight.margin")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            parse_config(tomllib.loads(base + f"\n[preflight]\n{bad}"), "c.toml")


# --------------------------------------------------------------------------- the CLI
def test_cli_sweep_json_text_and_plots(tmp_path):
    config = load_config(SIM)
    path = write_exact(tmp_path / "f.npz", mode_frf(config, 0.08))
    proc = subprocess.run([*cli(), "stability", "--config", str(SIM), "--sweep", "--model",
                           "LM1", "--frf", str(path), "--scales", "1.0,1.6,0.1", "--json",
                           "--plots", str(tmp_path / "plots")],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert [p["factor"] for p in summary["points"]] == [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6]
    assert not summary["points"][0]["passes"] and summary["recommended_factor"] > 1.0
    assert all(Path(p).stat().st_size > 10_000 for p in summary["plots"])
    text = subprocess.run([*cli(), "stability", "--config", str(SIM), "--sweep"],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert text.returncode == 0, text.stderr
    assert "LM1 against bare table (eq 27)" in text.stdout
    assert "recommended: table c0, k0 x1 " in text.stdout
    bad = subprocess.run([*cli(), "stability", "--config", str(SIM), "--sweep", "--model",
                          "eq28"], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and "transfer function" in bad.stderr


# --------------------------------------------------------------------------- the study
@pytest.mark.slow
def test_sweep_on_an_identified_frf_flags_lm1_and_its_recommendation_is_stable(
        record_path, experiment_frf):
    # stability --sweep against the small-amplitude FRF that
    # nsbc-rt identify measures on the table with its effects flags LM1 and recommends
    # a scale that is stable in simulation (conftest experiment_frf: 10 mm peak, 120 s,
    # the smallest amplitude the analysis can use)
    from nsbc_rt.records import read_record
    from nsbc_rt.records.prepare import prepare_reference
    from nsbc_rt.simulate import simulate

    config = load_config(EXPERIMENT)
    result = sweep(config, "LM1", frf=read_plant_frf(experiment_frf))
    assert "10 mm peak" in result.plant
    assert not result.points[0].passes and not result.points[0].result.stable
    best = result.recommended
    assert best is not None and 1.2 <= best.factor <= 2.0
    models = dict(config.models)
    models["LMrec"] = scaled_spec(config.model("LM1"), best.factor)
    config = dataclasses.replace(config, models=models)
    reference = prepare_reference(read_record(record_path("kobe1995_jma_ns.AT2")),
                                  config.sample_rate_hz, 0.1, config.reference)
    stable = simulate(config, reference, "nsbc", "LMrec")
    unstable = simulate(config, reference, "nsbc", "LM1")
    assert stable.S_f > 94.0 and np.max(np.abs(stable.table_accel)) < 2.0
    assert unstable.S_t < 50.0 or not np.all(np.isfinite(unstable.table_accel))
