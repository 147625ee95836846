"""Records: the AT2 reader, the reference preparation and the synthetic record.

References used below:

* docs/RECORDS.md, "Facts the record tests check": npts, dt, PGA and its time for
  each real file, established independently of this reader;
* the 2-column ``elcentro1940_ns_timeacc.dat`` (read with ``numpy.loadtxt``),
  which holds exactly the Peknold file's values (the same section);
* closed forms: the quintic rest correction solved with ``numpy.linalg.solve``;
* ``scipy.integrate.cumulative_trapezoid`` for integration.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import integrate

from nsbc_rt.config import GRAVITY_MPS2, MetricsConfig, ReferenceConfig
from nsbc_rt.errors import NsbcError, RecordError
from nsbc_rt.metrics import band_mask, fourier_amplitude, fourier_similarity, time_similarity
from nsbc_rt.records import (
    Record,
    prepare_reference,
    read_record,
    record_formats,
    reference_from_arrays,
    synthetic_record,
)
from nsbc_rt.records.peer import parse_at2
from nsbc_rt.records.prepare import integrate_to_rest

KOBE = "kobe1995_jma_ns.AT2"
SF_BAND_HZ = MetricsConfig().band_hz  # the S_f band of the runs [Hz]

# docs/RECORDS.md, "Facts the record tests check": npts, dt [s], |PGA| [g] (4 digits),
# |PGA| [m/s^2] (3 digits), time of the peak [s], sign of the peak sample.
MEASURED_AT2 = {
    KOBE: (7500, 0.020, 0.8342, 8.181, 8.52, -1),
    "elcentro1940_ns_ngawest2.AT2": (5372, 0.010, 0.2808, 2.754, 2.18, -1),
    "elcentro1940_ns_peknold.AT2": (1559, 0.020, 0.3188, 3.127, 2.02, -1),
    "taft1952_021.AT2": (5435, 0.010, 0.1589, 1.558, 9.14, -1),
}
HEADER_STYLE = {  # the header fields each file's first lines carry
    KOBE: ("peer-nga-west2", "Kobe Japan", "KJMA", "0"),
    "elcentro1940_ns_ngawest2.AT2": ("peer-nga-west2", "Imperial Valley-02",
                                     "El Centro Array #9", "180"),
    "elcentro1940_ns_peknold.AT2": ("at2-like", None, None, None),
    "taft1952_021.AT2": ("peer-nga-west1", "Kern County", "Taft Lincoln School", "21"),
}


# --------------------------------------------------------------------------- real files
def test_every_shared_at2_parses_and_is_checked(records_dir: Path) -> None:
    names = sorted(p.name for p in records_dir.glob("*.AT2"))
    assert names, "no .AT2 in the shared records"
    assert set(names) == set(MEASURED_AT2), "a shared .AT2 is not in MEASURED_AT2 (add its values)"
    for name in names:
        record = read_record(records_dir / name)
        assert record.metadata["format"] == "peer-at2"


@pytest.mark.parametrize("name", sorted(MEASURED_AT2))
def test_at2_matches_readme(record_path, name: str) -> None:
    npts, dt, pga_g, pga_mps2, peak_time, sign = MEASURED_AT2[name]
    record = read_record(record_path(name))
    assert record.npts == npts == record.metadata["npts"]
    assert record.dt_s == pytest.approx(dt, rel=1e-12)
    peak, time = record.peak()
    assert round(abs(peak) / GRAVITY_MPS2, 4) == pga_g
    assert round(abs(peak), 3) == pga_mps2
    assert time == pytest.approx(peak_time, abs=dt / 2)
    assert math.copysign(1, peak) == sign
    assert record.metadata["units_in_file"] == "g" and record.metadata["units_stated"] is True
    assert record.accel_mps2.dtype == np.float64


@pytest.mark.parametrize("name", sorted(HEADER_STYLE))
def test_at2_metadata(record_path, name: str) -> None:
    style, event, station, component = HEADER_STYLE[name]
    meta = read_record(record_path(name)).metadata
    assert (meta["header_style"], meta["event"], meta["station"], meta["component"]) == (
        style, event, station, component)
    assert len(meta["header_lines"]) == 4
    assert meta["path"] == str(record_path(name))
    if style == "peer-nga-west1":  # "0 POLE @ 13.90000 HZ,  -5 POLE @ .10000"
        assert meta["filter_poles"] == [(0.0, 13.9), (-5.0, 0.1)]


def test_peknold_equals_two_column_dat(record_path) -> None:
    record = read_record(record_path("elcentro1940_ns_peknold.AT2"))
    table = np.loadtxt(record_path("elcentro1940_ns_timeacc.dat"))
    assert table.shape == (1559, 2)
    # both parse the same decimal strings and scale by the same g: bit-identical
    np.testing.assert_array_equal(record.accel_mps2, table[:, 1] * GRAVITY_MPS2)
    np.testing.assert_allclose(table[:, 0], record.time_s(), atol=1e-9)


def test_read_record_dispatch(tmp_path: Path, record_path) -> None:
    assert "peer-at2" in record_formats()
    kobe = record_path(KOBE)
    np.testing.assert_array_equal(read_record(kobe, format="peer-at2").accel_mps2,
                                  read_record(kobe).accel_mps2)
    lower = tmp_path / "kobe.at2"
    lower.write_bytes(kobe.read_bytes())
    assert read_record(lower).npts == 7500
    other = tmp_path / "kobe.xyz"
    other.write_bytes(kobe.read_bytes())
    assert read_record(other).npts == 7500  # recognised by content, whatever the suffix
    assert read_record(other, format="peer-at2").npts == 7500
    unknown = tmp_path / "notes.xyz"
    unknown.write_text("a letter\nnot a record\n")
    with pytest.raises(RecordError, match="suffix '.xyz'"):
        read_record(unknown)
    with pytest.raises(RecordError, match="unknown record format 'seed'"):
        read_record(kobe, format="seed")
    with pytest.raises(RecordError, match="cannot read record") as info:
        read_record(tmp_path / "missing.AT2")
    assert isinstance(info.value.__cause__, OSError)


# --------------------------------------------------------------------------- parsing
HEADER = ("PEER NGA STRONG MOTION DATABASE RECORD\n"
          "Test Quake, 1/1/2000, STATION A, 90\n"
          "ACCELERATION TIME SERIES IN UNITS OF G\n")


def at2(values: list[str], npts: int | None = None,
        npts_line: str | None = None, header: str = HEADER, per_line: int = 5) -> str:
    """A small AT2 text; ``values`` as written in the file."""
    npts = len(values) if npts is None else npts
    npts_line = f"NPTS=   {npts}, DT=   .0100 SEC," if npts_line is None else npts_line
    rows = ["".join(f"{v:>15}" for v in values[i:i + per_line])
            for i in range(0, len(values), per_line)]
    return header + npts_line + "\n" + "\n".join(rows) + "\n"


VALUES = [".1000000E-01", "-.2000000E-01", ".3000000E-01", "-.4000000E+00", ".5000000E-02",
          ".6000000E-01", "-.7000000E-01"]


def test_parse_variants() -> None:
    expected = np.array([float(v) for v in VALUES]) * GRAVITY_MPS2
    texts = {
        "west2": at2(VALUES),
        "west2 spaced": at2(VALUES, npts_line="NPTS =   7 , DT =   .010 SEC ,"),
        "west1 poles": at2(VALUES, npts_line="NPTS=   7, DT=   .0100 SEC,   0 POLE @ 13.9 HZ"),
        "legacy": at2(VALUES, npts_line="     7    .01000    NPTS, DT"),
        "crlf": at2(VALUES).replace("\n", "\r\n"),
        "cr": at2(VALUES).replace("\n", "\r"),
        "no final newline": at2(VALUES).rstrip("\n"),
        "fortran D": at2([v.replace("E", "D") for v in VALUES]),
        "fixed 8F10.5": at2(["0.01000", "-0.02000", "0.03000", "-0.40000", "0.00500",
                             "0.06000", "-0.07000"], per_line=8),
        "touching fixed": HEADER + "NPTS= 7, DT= .01 SEC\n"
                          "0.01000-0.02000 0.03000-0.40000 0.00500\n0.06000-0.07000",
        "blank lines": at2(VALUES) + "\n\n   \n",
    }
    for name, text in texts.items():
        record = parse_at2(text.encode(), source=name)
        np.testing.assert_allclose(record.accel_mps2, expected, rtol=1e-15, err_msg=name)
        assert record.dt_s == 0.01, name


def test_header_free_text_units() -> None:
    text = at2(VALUES, header="Some record\nwritten by hand\nThe units are (g)\n")
    meta = parse_at2(text.encode()).metadata
    assert meta["header_style"] == "at2-like" and meta["station"] is None
    assert meta["title"] == "Some record" and meta["units_stated"] is True
    unstated = parse_at2(at2(VALUES, header="Some record\n").encode()).metadata
    assert unstated["units_in_file"] == "g" and unstated["units_stated"] is False


def bad(tmp_path: Path, content: bytes | str, name: str = "bad.AT2") -> RecordError:
    """Read ``content`` from a file and return the RecordError it raises."""
    path = tmp_path / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    with pytest.raises(RecordError) as info:
        read_record(path)
    error = info.value
    assert isinstance(error, NsbcError) and isinstance(error, ValueError)
    assert error.file == str(path)
    assert str(error).startswith(f"{path}, line {error.line}: ")
    return error


@pytest.mark.parametrize(("content", "line", "text"), [
    (b"", 1, "empty"),
    (b"  \n\n", 1, "empty"),
    (HEADER[:60], 2, "before the header line"),
    (at2(VALUES)[:-20], 6, "file ends after 6 of NPTS = 7"),
    (at2(VALUES, npts_line="this is not a header line"), 4, "NPTS= <n>, DT= <s> SEC"),
    ("garbage\n" * 12, 4, "NPTS= <n>, DT= <s> SEC"),
    (at2(VALUES, npts=8), 6, "file ends after 7 of NPTS = 8 values (line 4)"),
    (at2(VALUES, npts=6), 6, "more values than NPTS = 6"),
    (at2(VALUES, npts=4), 5, "more values than NPTS = 4"),
    (at2(VALUES[:5] + ["abc"] + VALUES[6:]), 6, "expected a number, found 'abc'"),
    (at2(VALUES[:2] + ["nan"] + VALUES[3:]), 5, "found 'nan'"),
    (at2(VALUES[:2] + ["1e999"] + VALUES[3:]), 5, "finite number"),
    (at2(VALUES[:2] + ["1.0.0"] + VALUES[3:]), 5, "found '1.0.0'"),
    (at2(VALUES, npts_line="NPTS= 7.5, DT= .01 SEC"), 4, "NPTS must be a positive integer"),
    (at2(VALUES, npts_line="NPTS= 0, DT= .01 SEC"), 4, "NPTS must be a positive integer"),
    (at2(VALUES, npts_line="NPTS= 7, DT= -.01 SEC"), 4, "DT must be a positive number"),
    (at2(VALUES, npts_line="NPTS= 7, DT= fast"), 4, "DT must be a positive number"),
    (at2(VALUES, npts_line="NPTS= 7"), 4, "no DT= field"),
    (at2(VALUES, header=HEADER.replace("ACCELERATION", "VELOCITY")), 3, "acceleration time"),
    (at2(VALUES, header=HEADER.replace("OF G", "OF CM/S/S")), 3, "units of g"),
    (HEADER.encode() + b"NPTS= 2, DT= .01 SEC\n\x00\x01\xff\xfe\x89PNG", 5, "binary"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", 2, "binary"),
    (b"\xff\xfe\xfd\n" * 6, 4, "NPTS= <n>, DT= <s> SEC"),
])
def test_bad_input_names_file_and_line(tmp_path: Path, content, line: int, text: str) -> None:
    error = bad(tmp_path, content)
    assert error.line == line, str(error)
    assert text in str(error), str(error)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600))
def test_fuzz_random_bytes_only_record_error(data: bytes) -> None:
    try:
        parse_at2(data, source="fuzz.AT2")
    except RecordError as error:
        assert str(error).startswith("fuzz.AT2")


VALID = at2(VALUES).encode()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, len(VALID) - 1), st.integers(0, 255)), max_size=6),
       st.integers(0, len(VALID)))
def test_fuzz_mutated_at2_only_record_error(edits: list[tuple[int, int]], cut: int) -> None:
    data = bytearray(VALID)
    for position, byte in edits:
        data[position] = byte
    try:
        record = parse_at2(bytes(data[:cut]), source="fuzz.AT2")
    except RecordError as error:
        assert error.file == "fuzz.AT2"
    else:
        assert record.npts == record.metadata["npts"]
        assert np.all(np.isfinite(record.accel_mps2))


def test_record_validation() -> None:
    record = Record(np.array([0.0, 1.0, 0.0]), 0.01, {"path": "x"})
    assert not record.accel_mps2.flags.writeable
    assert record.duration_s == pytest.approx(0.03)
    for accel, dt in (([], 0.01), ([[1.0]], 0.01), ([0.0, np.nan], 0.01), ([0.0], 0.0),
                      ([0.0], math.inf), (["a"], 0.01)):
        with pytest.raises(RecordError):
            Record(np.asarray(accel) if accel != ["a"] else accel, dt, {})


# --------------------------------------------------------------------------- prepare
def trapezoid(values: np.ndarray, sample_rate_hz: float) -> np.ndarray:
    return integrate.cumulative_trapezoid(values, dx=1.0 / sample_rate_hz, initial=0.0)


def assert_at_rest_and_consistent(ref) -> None:
    """v and d zero at both ends (1e-9) and a -> v -> d trapezoid-consistent (round-off)."""
    for name in ("vel_mps", "disp_m"):
        array = getattr(ref, name)
        assert abs(array[0]) < 1e-9 and abs(array[-1]) < 1e-9, (name, array[0], array[-1])
    fs = ref.sample_rate_hz
    scale_v = np.max(np.abs(ref.vel_mps))
    scale_d = np.max(np.abs(ref.disp_m))
    np.testing.assert_allclose(trapezoid(ref.accel_mps2, fs), ref.vel_mps, rtol=0,
                               atol=1e-12 * scale_v)
    np.testing.assert_allclose(trapezoid(ref.vel_mps, fs), ref.disp_m, rtol=0,
                               atol=1e-12 * scale_d)


def test_prepare_synthetic_at_rest() -> None:
    ref = prepare_reference(synthetic_record(seed=3), 1000.0)
    assert_at_rest_and_consistent(ref)
    names = [step["step"] for step in ref.metadata["steps"]]
    assert names == ["window", "remove_mean", "taper", "pad", "resample", "scale",
                     "rest_correction"]
    # 20 s record + 0.5 s + 3.0 s of padding, at 1 kHz
    assert ref.n_samples == 23500 and ref.metadata["record_time_at_start_s"] == -0.5
    assert ref.metadata["synthetic"] is True
    assert not ref.accel_mps2.flags.writeable


def test_rest_correction_is_the_quintic() -> None:
    """Constant a0 over T: v(T) = a0 T, d(T) = a0 T^2/2; compare with the closed form."""
    fs, duration, a0 = 1000.0, 10.0, 0.3
    n = round(duration * fs) + 1
    rest = integrate_to_rest(np.full(n, a0), fs)
    assert rest.vel_end_before_mps == pytest.approx(a0 * duration, rel=1e-12)
    assert rest.disp_end_before_m == pytest.approx(a0 * duration**2 / 2, rel=1e-12)
    # p = c3 t^3 + c4 t^4 + c5 t^5 with p(T) = d(T), p'(T) = v(T), p''(T) = 0
    T = duration
    matrix = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4],
                       [6 * T, 12 * T**2, 20 * T**3]])
    c3, c4, c5 = np.linalg.solve(matrix, [a0 * T**2 / 2, a0 * T, 0.0])
    t = np.linspace(0.0, T, n)
    p_dd = 6 * c3 * t + 12 * c4 * t**2 + 20 * c5 * t**3
    p_d = 3 * c3 * t**2 + 4 * c4 * t**3 + 5 * c5 * t**4
    p = c3 * t**3 + c4 * t**4 + c5 * t**5
    # the trapezoid-exact discrete correction differs from it by O((1/(fs T))^2) = 1e-8
    np.testing.assert_allclose(rest.correction_mps2, p_dd, rtol=0, atol=1e-6 * abs(a0))
    np.testing.assert_allclose(rest.vel_mps, a0 * t - p_d, rtol=0, atol=1e-6 * a0 * T)
    np.testing.assert_allclose(rest.disp_m, a0 * t**2 / 2 - p, rtol=0, atol=1e-6 * a0 * T**2)
    assert rest.correction_mps2[0] == 0.0 and abs(rest.correction_mps2[-1]) < 1e-15


def test_resampling_100hz_to_1khz_preserves_band() -> None:
    """Both references span the same time, so their rfft bins coincide (k / T)."""
    record = synthetic_record(seed=5)
    slow = prepare_reference(record, 100.0)
    fast = prepare_reference(record, 1000.0)
    assert fast.n_samples == 10 * slow.n_samples
    freqs, amp_slow = fourier_amplitude(slow.accel_mps2, 100.0)
    freqs_fast, amp_fast = fourier_amplitude(fast.accel_mps2, 1000.0)
    np.testing.assert_allclose(freqs_fast[: freqs.size], freqs, rtol=1e-12)
    band = band_mask(freqs, SF_BAND_HZ)
    a_r, a_y = amp_slow[band], amp_fast[: freqs.size][band]
    similarity = 100.0 / (1.0 + np.sum((a_r - a_y) ** 2) / np.sum(a_r**2))
    assert similarity > 99.999
    # and back to 100 Hz: sample k of 1 kHz is at the time of sample k/10 at 100 Hz
    assert time_similarity(slow.accel_mps2, fast.accel_mps2[::10]) > 99.999
    assert fourier_similarity(slow.accel_mps2, fast.accel_mps2[::10], 100.0,
                              SF_BAND_HZ) > 99.999
    # anti-imaging: nothing above the 100 Hz record's Nyquist (50 Hz) survives
    assert np.sum(amp_fast[freqs_fast > 55.0] ** 2) < 1e-6 * np.sum(amp_fast**2)


def test_downsampling_is_anti_aliased() -> None:
    fs_in, n = 200.0, 4000
    t = np.arange(n) / fs_in
    config = ReferenceConfig(taper_s=1.0, pad_before_s=0.0, pad_after_s=0.0)
    for tone_hz, gain in ((10.0, 1.0), (80.0, 0.0)):  # 80 Hz would alias to 20 Hz at 100 Hz
        ref = reference_from_arrays(np.sin(2 * np.pi * tone_hz * t), 100.0, dt_s=1 / fs_in,
                                    config=config)
        middle = ref.accel_mps2[ref.n_samples // 4: 3 * ref.n_samples // 4]  # 10 s
        rms_gain = np.sqrt(2.0 * np.mean(middle**2))  # a whole number of periods
        assert rms_gain == pytest.approx(gain, abs=2e-3), tone_hz


def test_kobe_first_30s_at_1khz(record_path) -> None:
    record = read_record(record_path(KOBE))
    config = ReferenceConfig(window_s=(0.0, 30.0))  # as configs/paper-sim.toml
    ref = prepare_reference(record, 1000.0, config=config)
    assert ref.n_samples == 33500
    assert_at_rest_and_consistent(ref)
    uncorrected = ref.accel_mps2 + ref.correction_mps2
    # band-limited interpolation of the 50 Hz record: peak within 2 % of the measured 8.181
    assert np.max(np.abs(ref.accel_mps2)) == pytest.approx(8.181, rel=0.02)
    assert np.max(np.abs(ref.disp_m)) < 0.5  # inside the simulated table's stroke
    # the correction: < 0.01 m/s^2 and, above 0.1 Hz, < 1e-6 of the record's band energy
    assert np.max(np.abs(ref.correction_mps2)) < 0.01
    freqs, amp_corr = fourier_amplitude(ref.correction_mps2, 1000.0)
    _, amp_rec = fourier_amplitude(uncorrected, 1000.0)
    band_energy = np.sum(amp_rec[band_mask(freqs, SF_BAND_HZ)] ** 2)
    assert np.sum(amp_corr[freqs >= 0.1] ** 2) < 1e-6 * band_energy
    assert fourier_similarity(uncorrected, ref.accel_mps2, 1000.0, SF_BAND_HZ) > 99.9999


def test_scale_factor_applied() -> None:
    record = synthetic_record(seed=2)
    full = prepare_reference(record, 1000.0)
    part = prepare_reference(record, 1000.0, scale=0.8)
    step = part.metadata["steps"][5]
    assert part.scale == 0.8 and step["step"] == "scale" and step["factor"] == 0.8
    for name in ("accel_mps2", "vel_mps", "disp_m"):
        np.testing.assert_allclose(getattr(part, name), 0.8 * getattr(full, name), rtol=0,
                                   atol=1e-12 * np.max(np.abs(getattr(full, name))))


def test_window_taper_pad_without_resampling() -> None:
    accel = np.random.default_rng(0).standard_normal(1000) + 2.0
    config = ReferenceConfig(window_s=(1.0, 8.0), taper_s=0.5, pad_before_s=0.25,
                             pad_after_s=0.5)
    ref = reference_from_arrays(accel, 100.0, config=config)
    assert ref.n_samples == 700 + 25 + 50  # [1, 8) s at 100 Hz plus the padding
    steps = {step["step"]: step for step in ref.metadata["steps"]}
    assert steps["window"]["first_sample"] == 100 and steps["resample"]["applied"] is False
    assert steps["remove_mean"]["mean_mps2"] == pytest.approx(np.mean(accel[100:800]), rel=1e-12)
    # before correction: zero padding, tapers from an exact zero; the correction is 0 at
    # the ends, so the corrected acceleration starts and ends at 0 too
    uncorrected = ref.accel_mps2 + ref.correction_mps2
    assert np.all(uncorrected[:26] == 0.0) and np.all(uncorrected[-50:] == 0.0)
    assert abs(uncorrected[-51]) < 1e-15
    assert ref.accel_mps2[0] == 0.0 and abs(ref.accel_mps2[-1]) < 1e-15
    assert_at_rest_and_consistent(ref)


@pytest.mark.parametrize(("kwargs", "text"), [
    (dict(config=ReferenceConfig(window_s=(25.0, None))), "window start"),
    (dict(config=ReferenceConfig(window_s=(0.0, 0.5))), "tapers"),
    (dict(sample_rate_hz=1234.5678901), "cannot resample"),
    (dict(sample_rate_hz=0.0), "sample_rate_hz"),
    (dict(scale=math.nan), "scale"),
])
def test_prepare_errors(kwargs: dict, text: str) -> None:
    record = synthetic_record(duration_s=20.0)
    kwargs = {"sample_rate_hz": 1000.0, **kwargs}
    with pytest.raises(RecordError, match=text):
        prepare_reference(record, **kwargs)


def test_window_past_the_record_end_is_clipped() -> None:
    """"The first 30 s" of a 20 s record is the whole record, and the step says so."""
    record = synthetic_record(duration_s=20.0)
    ref = prepare_reference(record, 1000.0, config=ReferenceConfig(window_s=(0.0, 30.0)))
    whole = prepare_reference(record, 1000.0, config=ReferenceConfig(window_s=(0.0, None)))
    np.testing.assert_array_equal(ref.accel_mps2, whole.accel_mps2)
    steps = {step["step"]: step for step in ref.metadata["steps"]}
    assert steps["window"]["clipped_to_record_end"] is True


# --------------------------------------------------------------------------- synthetic
def test_synthetic_deterministic_pga_and_labelled() -> None:
    first, again, other = synthetic_record(seed=7), synthetic_record(seed=7), synthetic_record(8)
    np.testing.assert_array_equal(first.accel_mps2, again.accel_mps2)
    assert not np.array_equal(first.accel_mps2, other.accel_mps2)
    assert np.max(np.abs(first.accel_mps2)) == pytest.approx(8.0, rel=1e-12)
    assert first.npts == 2000 and first.dt_s == 0.01
    meta = first.metadata
    assert meta["format"] == "synthetic" and meta["synthetic"] is True
    assert "SYNTHETIC" in meta["event"] and "NOT a real earthquake" in meta["event"]
    assert meta["station"] == "SYNTHETIC" and meta["generator"]["seed"] == 7
    small = synthetic_record(seed=1, duration_s=12.0, pga_mps2=2.5, dt_s=0.005)
    assert small.npts == 2400 and np.max(np.abs(small.accel_mps2)) == pytest.approx(2.5)


@pytest.mark.parametrize("seed", range(1, 6))
def test_synthetic_is_table_sized(seed: int) -> None:
    ref = prepare_reference(synthetic_record(seed=seed), 1000.0)
    assert 0.3 < np.max(np.abs(ref.vel_mps)) < 2.0  # JMA Kobe NS: 0.92 m/s
    assert np.max(np.abs(ref.disp_m)) < 0.5  # the simulated table's stroke
    assert ref.metadata["steps"][-1]["peak_correction_mps2"] < 0.05


@pytest.mark.parametrize("kwargs", [dict(duration_s=0.0), dict(pga_mps2=-1.0),
                                    dict(dt_s=math.nan), dict(duration_s=0.1)])
def test_synthetic_rejects_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(RecordError):
        synthetic_record(**kwargs)
