"""Preprocessing for the table, intensity measures and the capability check.

References: the issue's acceptance numbers (resampling keeps S_f > 99.9 %, every shared
record's displacement ends within 1 mm of zero), scipy (Butterworth responses), closed
forms (SDOF resonance), and docs/RECORDS.md (D5-95 of Kobe, El Centro, Taft).
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import cli
from scipy import signal

from nsbc_rt.config import GRAVITY_MPS2, MetricsConfig, ReferenceConfig, load_config
from nsbc_rt.errors import ConfigError, RecordError
from nsbc_rt.metrics import fourier_similarity
from nsbc_rt.records import Record, prepare_reference, read_channels, read_record
from nsbc_rt.records.capability import (
    TableLimits,
    check_capability,
    check_reference,
    drive_limits,
    require_capability,
    table_limits,
)
from nsbc_rt.records.intensity import (
    arias_intensity,
    response_spectrum,
    significant_duration,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = ["kobe1995_jma_ns.AT2", "elcentro1940_ns_ngawest2.AT2", "elcentro1940_ns_peknold.AT2",
          "elcentro1940_ns_timeacc.dat", "taft1952_021.AT2", "tohoku2011_knet_myg004.NS",
          "noto2024_jma_suzu_47274.csv", "noto2024_jma_wajima_67016.csv",
          "ferndale2022_csmip_ce89486.v2", "anchorage2018_cosmos_akbmr_ud.V2c"]
PAPER = REPO_ROOT / "configs" / "paper-sim.toml"


@pytest.fixture(scope="module")
def config():
    return load_config(PAPER)


def test_resampling_100hz_to_1khz_and_back_keeps_the_spectrum(record_path) -> None:
    # S_f (eq 25, in the [metrics] band) of 100 Hz -> 1 kHz -> 100 Hz against the original
    # exceeds 99.9 %; the K-NET and JMA records are sampled at 100 Hz
    raw = ReferenceConfig(window_s=(0.0, None), taper_s=0.0, pad_before_s=0.0, pad_after_s=0.0)
    for name in ("tohoku2011_knet_myg004.NS", "noto2024_jma_suzu_47274.csv"):
        record = read_record(record_path(name))
        assert record.dt_s == pytest.approx(0.01)
        up = prepare_reference(record, 1000.0, config=raw)
        back = prepare_reference(Record(up.accel_mps2, 0.001), 100.0, config=raw)
        original = prepare_reference(record, 100.0, config=raw)  # same mean/rest steps
        assert back.n_samples == original.n_samples
        s_f = fourier_similarity(original.accel_mps2, back.accel_mps2, 100.0,
                                 MetricsConfig().band_hz)
        assert s_f > 99.9, (name, s_f)


@pytest.mark.parametrize("name", SHARED)
def test_every_shared_record_comes_home(record_path, config, name) -> None:
    # the derived displacement ends within 1 mm of zero with default settings
    for record in read_channels(record_path(name), units="g" if name.endswith(".dat")
                                else None):
        for ref_config in (ReferenceConfig(), config.reference):
            ref = prepare_reference(record, config.sample_rate_hz, 1.0, ref_config)
            assert abs(ref.disp_m[-1]) < 1e-3 and abs(ref.disp_m[0]) < 1e-12
            assert abs(ref.vel_mps[-1]) < 1e-6 and abs(ref.vel_mps[0]) < 1e-12
            assert ref.accel_mps2[0] == 0.0


def test_bandpass_is_zero_phase_butterworth_squared() -> None:
    # a sine in the pass band passes unchanged in phase; at a corner sosfiltfilt gives
    # |H|^2 = 1/2 (-6 dB) for a Butterworth (scipy.signal.butter reference)
    fs, duration = 100.0, 200.0
    t = np.arange(int(fs * duration)) / fs
    config = ReferenceConfig(window_s=(0.0, None), taper_s=20.0, pad_before_s=0.0,
                             pad_after_s=0.0, bandpass_hz=(0.5, 10.0), bandpass_order=4)
    for freq, gain in ((2.0, 1.0), (0.5, 0.5), (10.0, 0.5)):
        accel = np.sin(2 * np.pi * freq * t)
        out = prepare_reference(Record(accel, 1 / fs), fs, config=config)
        middle = slice(int(60 * fs), int(140 * fs))
        corrected = out.accel_mps2 + out.correction_mps2
        ratio = np.dot(corrected[middle], accel[middle]) / np.dot(accel[middle], accel[middle])
        assert ratio == pytest.approx(gain, abs=2e-3), freq
        quadrature = np.dot(corrected[middle], np.cos(2 * np.pi * freq * t[middle]))
        assert abs(quadrature) < 1e-3 * np.dot(accel[middle], accel[middle])
    steps = [s["step"] for s in out.metadata["steps"]]
    assert steps == ["window", "remove_mean", "taper", "pad", "bandpass", "resample", "scale",
                     "rest_correction"]
    sos = signal.butter(4, [0.5, 10.0], btype="bandpass", fs=fs, output="sos")
    _, h = signal.sosfreqz(sos, worN=[2.0], fs=fs)
    assert abs(h[0]) ** 2 == pytest.approx(1.0, abs=1e-3)


def test_linear_baseline_and_target_pga() -> None:
    t = np.arange(2000) * 0.01
    accel = np.sin(2 * np.pi * 1.5 * t) + 0.3 + 0.05 * t
    config = ReferenceConfig(window_s=(0.0, None), baseline="linear", target_pga_mps2=2.0)
    ref = prepare_reference(Record(accel, 0.01), 100.0, 0.5, config)
    steps = {s["step"]: s for s in ref.metadata["steps"]}
    assert "remove_linear" in steps and "remove_mean" not in steps
    scale = steps["scale"]
    assert scale["factor"] == pytest.approx(0.5 * 2.0 / scale["pga_before_mps2"])
    uncorrected = ref.accel_mps2 + ref.correction_mps2
    assert np.max(np.abs(uncorrected)) == pytest.approx(1.0, rel=1e-12)  # 0.5 x 2.0 m/s^2
    with pytest.raises(RecordError, match="all zeros"):
        prepare_reference(Record(np.zeros(100), 0.01), 100.0, config=config)
    with pytest.raises(RecordError, match="Nyquist"):
        prepare_reference(Record(accel, 0.01), 100.0,
                          config=ReferenceConfig(bandpass_hz=(0.1, 60.0)))


def test_reference_config_keys(tmp_path) -> None:
    text = PAPER.read_text().replace(
        "pad_after_s = 3.0", "pad_after_s = 3.0\nbaseline = \"linear\"\nbandpass_hz = [0.1, 0]\n"
        "bandpass_order = 2\ntarget_pga_mps2 = 4.0")
    path = tmp_path / "c.toml"
    path.write_text(text)
    ref = load_config(path).reference
    assert (ref.baseline, ref.bandpass_hz, ref.bandpass_order, ref.target_pga_mps2) == (
        "linear", (0.1, 0.0), 2, 4.0)
    for bad, key in (("bandpass_hz = [2.0, 1.0]", "bandpass_hz"),
                     ("baseline = \"cubic\"", "baseline"), ("bandpass_hz = 5", "bandpass_hz")):
        path.write_text(PAPER.read_text().replace("pad_after_s = 3.0",
                                                  f"pad_after_s = 3.0\n{bad}"))
        with pytest.raises(ConfigError, match=rf"\[reference.{key}\]"):
            load_config(path)


# --------------------------------------------------------------------------- intensity
@pytest.mark.parametrize(("name", "d595", "t5", "t95"), [
    ("kobe1995_jma_ns.AT2", 8.4, 7.5, 15.9),           # docs/RECORDS.md: 8.4 s (7.5-15.9 s)
    ("elcentro1940_ns_peknold.AT2", 23.8, None, None),  # docs/RECORDS.md: 23.8 s
    ("taft1952_021.AT2", 30.3, None, None),             # docs/RECORDS.md: 30.3 s
])
def test_significant_duration_matches_the_measured_values(record_path, name, d595, t5, t95) -> None:
    record = read_record(record_path(name))
    duration, start, end = significant_duration(record.accel_mps2, record.dt_s)
    assert round(duration, 1) == pytest.approx(d595)
    if t5 is not None:
        assert (round(start, 1), round(end, 1)) == pytest.approx((t5, t95))


def test_arias_of_a_sine_closed_form() -> None:
    # a = A sin(w t) over whole periods: integral a^2 = A^2 T / 2
    dt, amp = 0.001, 3.0
    t = np.arange(int(10.0 / dt) + 1) * dt
    accel = amp * np.sin(2 * np.pi * 2.0 * t)
    expected = math.pi / (2 * GRAVITY_MPS2) * amp**2 * 10.0 / 2
    assert arias_intensity(accel, dt) == pytest.approx(expected, rel=1e-6)


def test_response_spectrum_closed_forms() -> None:
    dt = 0.005
    t = np.arange(int(120 / dt)) * dt
    # resonance: steady-state |u| = A / (2 zeta w^2), so PSA = A / (2 zeta)
    period, zeta, amp = 0.5, 0.05, 1.0
    accel = amp * np.sin(2 * np.pi / period * t)
    psa = response_spectrum(accel, dt, np.array([period]), zeta)[0]
    assert psa == pytest.approx(amp / (2 * zeta), rel=5e-3)
    # a very stiff oscillator follows the ground: PSA -> PGA
    rng = np.random.default_rng(3)
    noise = signal.sosfiltfilt(signal.butter(4, 5.0, fs=1 / dt, output="sos"),
                               rng.standard_normal(t.size))
    stiff = response_spectrum(noise, dt, np.array([0.005]), 0.05)[0]
    assert stiff == pytest.approx(np.max(np.abs(noise)), rel=1e-2)


# --------------------------------------------------------------------------- capability
def test_capability_numbers_and_largest_scale() -> None:
    limits = TableLimits(stroke_m=0.1, velocity_mps=1.0, accel_mps2=10.0, force_N=1000.0,
                         moving_mass_kg=200.0)
    accel = np.array([0.0, 8.0, -2.0])
    vel = np.array([0.0, 0.5, 0.0])
    disp = np.array([0.0, -0.25, 0.0])
    cap = check_capability(accel, vel, disp, limits, scale=0.5)
    assert not cap.fits
    by = {c.quantity: c for c in cap.checks}
    assert by["force"].peak == pytest.approx(1600.0)
    assert [c.quantity for c in cap.exceedances] == ["displacement", "force"]
    assert by["displacement"].largest_scale == pytest.approx(0.5 * 0.1 / 0.25)
    assert by["force"].largest_scale == pytest.approx(0.5 * 1000 / 1600)
    assert cap.largest_scale == pytest.approx(0.2)
    message = cap.message()
    assert "reference displacement peaks at 0.2500 m, beyond the stroke limit 0.1 m" in message
    assert "actuator force (table + specimen mass x acceleration) peaks at 1600.0 N" in message
    assert message.endswith("the largest scale that fits is 0.200")
    assert cap.to_dict()["fits"] is False
    # without a force rating the force is reported, not checked
    unrated = dataclasses.replace(limits, force_N=None)
    assert [c.quantity for c in check_capability(accel, vel, disp, unrated, 0.5).exceedances] \
        == ["displacement"]


def test_capability_from_config_and_refusal(record_path, config, tmp_path) -> None:
    limits = table_limits(config)
    assert limits.stroke_m == 0.45 and limits.velocity_mps == 3.0
    assert limits.accel_mps2 == 50.0 and limits.accel_limit_name == "accel_range_mps2"
    assert limits.moving_mass_kg == pytest.approx(315 + 225 + 200)  # paper Sec. 3.1.1
    kobe = read_record(record_path("kobe1995_jma_ns.AT2"))
    full = prepare_reference(kobe, 1000.0, 1.0, config.reference)
    cap = check_reference(full, limits)
    assert cap.fits  # the paper plays Kobe at 100 %
    expected = 0.45 / np.max(np.abs(full.disp_m))
    assert cap.largest_scale == pytest.approx(expected, rel=1e-12)
    over = prepare_reference(kobe, 1000.0, 2.5, config.reference)
    with pytest.raises(RecordError, match=r"beyond the stroke limit 0.45 m.*largest scale "
                                          rf"that fits is {expected:.3f}"):
        require_capability(over, limits, "kobe")
    # a configured force rating: 740 kg x 8.25 m/s^2 = 6.1 kN at 100 %
    path = tmp_path / "force.toml"
    path.write_text(PAPER.read_text().replace("[safety]", "[safety]\nactuator_force_N = 5000.0"))
    rated = table_limits(load_config(path))
    assert rated.force_N == 5000.0
    cap = check_reference(full, rated)
    assert [c.quantity for c in cap.exceedances] == ["force"]
    assert cap.largest_scale == pytest.approx(5000.0 / (740.0 * np.max(np.abs(full.accel_mps2))))


def test_open_loop_drive_is_checked_against_the_drive_limits_only(config) -> None:
    # an identification drive (nsbc-rt identify): 10 mm of band-limited noise to 50 Hz has a
    # command acceleration of hundreds of m/s^2 that the table never sees (its displacement
    # loop filters it), so the accelerometer range and the force do not apply; the
    # supervisor's drive limits do
    fs = 1000.0
    t = np.arange(0, 20.0, 1 / fs)
    disp = 0.01 * np.sin(2 * np.pi * 30.0 * t) * np.sin(np.pi * t / 20.0) ** 2
    vel = np.gradient(disp, 1 / fs)
    accel = np.gradient(vel, 1 / fs)
    assert np.max(np.abs(accel)) > 300.0
    limits = drive_limits(config)
    assert limits.accel_mps2 == config.safety.drive_accel_mps2 == 1000.0
    assert limits.accel_limit_name == "drive_accel_mps2" and limits.moving_mass_kg is None
    assert check_capability(accel, vel, disp, limits).fits
    assert not check_capability(accel, vel, disp, table_limits(config)).fits
    too_fast = check_capability(4 * accel, vel, disp, limits)
    assert [c.quantity for c in too_fast.exceedances] == ["acceleration"]


# --------------------------------------------------------------------------- sliding study
@pytest.mark.slow
def test_nsbc_on_a_sliding_jma_record(record_path) -> None:
    # docs/REPRODUCTION.md, "Other records": Noto Suzu NS (JMA CSV) at 100 %, window
    # 30-70 s, 0.1 Hz high-pass: NSBC S_f >= 97 %, IBC clearly worse when it slides
    proc = subprocess.run(
        [*cli(), "simulate", "--config", str(PAPER), "--record",
         str(record_path("noto2024_jma_suzu_47274.csv")), "--channel", "NS", "--window",
         "30,70", "--bandpass", "0.1,0", "--scale", "1.0", "--case", "ibc:LM1", "--case",
         "nsbc:LM1", "--json", "--quiet", "--jobs", "1"],
        capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr
    ibc, nsbc = (json.loads(line) for line in proc.stdout.splitlines())
    assert nsbc["slid"] and ibc["slid"]
    assert nsbc["S_f"] >= 97.0, nsbc
    assert ibc["S_f"] < nsbc["S_f"] - 20.0, (ibc, nsbc)  # measured 21.5 vs 99.1


def test_the_daemon_refuses_with_the_same_check(record_path, config) -> None:
    # the daemon's load command runs check_capability on the arrays it receives, so a
    # payload that bypasses the CLI's check is refused with the same numbers
    import io
    import types

    from nsbc_rt.service.daemon import Daemon, PayloadError

    kobe = read_record(record_path("kobe1995_jma_ns.AT2"))
    ref = prepare_reference(kobe, config.sample_rate_hz, 2.5, config.reference)
    buffer = io.BytesIO()
    np.savez(buffer, reference_accel=ref.accel_mps2, reference_vel=ref.vel_mps,
             reference_disp=ref.disp_m, metadata=np.array(json.dumps(
                 {"controller": "nsbc", "model": "LM1", "scale": 2.5,
                  "sample_rate_hz": config.sample_rate_hz})))
    expected = check_reference(ref, table_limits(config)).message()
    with pytest.raises(PayloadError) as info:
        Daemon._load(types.SimpleNamespace(config=config), buffer.getvalue())
    assert str(info.value) == expected
    assert "beyond the stroke limit 0.45 m" in expected and "fits is 2.015" in expected
