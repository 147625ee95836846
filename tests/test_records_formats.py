"""Every shared record parses to its independently measured values; readers, detection,
channels.

Reference values: docs/RECORDS.md, "Facts the record tests check" (established
independently of these readers).  Each value is checked to the digit given there
(``round(value, decimals) == expected``).
"""

from __future__ import annotations

import numpy as np
import pytest

from nsbc_rt.config import GRAVITY_MPS2
from nsbc_rt.errors import RecordError
from nsbc_rt.records import read_channels, read_record, record_formats
from nsbc_rt.records.detect import detect_format

GAL = 0.01  # m/s^2

# (file, channel, format, npts, dt [s], unit of the measured peak [m/s^2], peak, decimals,
#  time of the peak [s] or None, decimals of the time)   -- docs/RECORDS.md
MEASURED = [
    ("kobe1995_jma_ns.AT2", None, "peer-at2", 7500, 0.020, GRAVITY_MPS2, -0.8342, 4, 8.52, 2),
    ("elcentro1940_ns_ngawest2.AT2", None, "peer-at2", 5372, 0.010, GRAVITY_MPS2, 0.2808, 4,
     2.18, 2),
    ("elcentro1940_ns_peknold.AT2", None, "peer-at2", 1559, 0.020, GRAVITY_MPS2, 0.3188, 4,
     2.02, 2),
    ("elcentro1940_ns_timeacc.dat", None, "text", 1559, 0.020, GRAVITY_MPS2, 0.3188, 4, 2.02,
     2),
    ("taft1952_021.AT2", None, "peer-at2", 5435, 0.010, GRAVITY_MPS2, 0.1589, 4, 9.14, 2),
    ("tohoku2011_knet_myg004.NS", None, "knet", 30000, 0.010, GAL, 2699.89, 2, 95.60, 2),
    ("noto2024_jma_suzu_47274.csv", "NS", "jma-csv", 12000, 0.010, GAL, 914.9, 1, 39.95, 2),
    ("noto2024_jma_suzu_47274.csv", "EW", "jma-csv", 12000, 0.010, GAL, 1003.1, 1, None, 0),
    ("noto2024_jma_suzu_47274.csv", "UD", "jma-csv", 12000, 0.010, GAL, 562.7, 1, None, 0),
    ("noto2024_jma_wajima_67016.csv", "NS", "jma-csv", 12000, 0.010, GAL, 507.1, 1, 33.36, 2),
    ("noto2024_jma_wajima_67016.csv", "EW", "jma-csv", 12000, 0.010, GAL, 561.0, 1, None, 0),
    ("noto2024_jma_wajima_67016.csv", "UD", "jma-csv", 12000, 0.010, GAL, 775.2, 1, None, 0),
    ("ferndale2022_csmip_ce89486.v2", "1", "csmip-v2", 10100, 0.010, GAL, 388.2, 1, 35.02, 2),
    ("ferndale2022_csmip_ce89486.v2", "2", "csmip-v2", 10100, 0.010, GAL, 261.8, 1, None, 0),
    ("ferndale2022_csmip_ce89486.v2", "3", "csmip-v2", 10100, 0.010, GAL, 108.9, 1, None, 0),
    ("anchorage2018_cosmos_akbmr_ud.V2c", None, "cosmos-v2", 42000, 0.005, GAL, -6.852, 3,
     76.215, 3),
]


def _units_for(name: str) -> str | None:
    return "g" if name.endswith(".dat") else None  # plain text does not say its units


@pytest.mark.parametrize(("name", "channel", "fmt", "npts", "dt", "unit", "peak", "decimals",
                          "time", "time_decimals"), MEASURED,
                         ids=[f"{row[0]}:{row[1]}" for row in MEASURED])
def test_readme_values(record_path, name, channel, fmt, npts, dt, unit, peak, decimals, time,
                       time_decimals) -> None:
    record = read_record(record_path(name), channel=channel, units=_units_for(name))
    assert record.metadata["format"] == fmt
    assert record.npts == npts and record.metadata["npts"] == npts
    assert record.dt_s == pytest.approx(dt, rel=1e-12)
    value, at = record.peak()
    # some peaks are given unsigned: compare the sign only where it gives one
    measured = value / unit if peak < 0 else abs(value) / unit
    assert round(measured, decimals) == pytest.approx(peak, abs=1e-9), (value, at)
    if time is not None:
        assert round(at, time_decimals) == pytest.approx(time, abs=1e-9)


def test_two_el_centro_parsers_agree(record_path) -> None:
    # docs/RECORDS.md: the Peknold AT2 and the 2-column .dat hold exactly the same 1559 values
    peknold = read_record(record_path("elcentro1940_ns_peknold.AT2"))
    timeacc = read_record(record_path("elcentro1940_ns_timeacc.dat"), units="g")
    np.testing.assert_array_equal(peknold.accel_mps2, timeacc.accel_mps2)
    assert peknold.dt_s == timeacc.dt_s


def test_header_peaks_agree(record_path) -> None:
    # K-NET "Max. Acc. (gal) 2699.886" after mean removal (docs/RECORDS.md)
    knet = read_record(record_path("tohoku2011_knet_myg004.NS"))
    assert np.max(np.abs(knet.accel_mps2)) / GAL == pytest.approx(
        knet.metadata["max_acc_header_gal"], abs=5e-4)
    assert -33000 < knet.metadata["offset_counts"] < -30000  # docs/RECORDS.md: near -31000
    assert knet.metadata["component"] == "NS" and knet.metadata["station"] == "MYG004"
    # CSMIP: each channel's "Peak acceleration" line (3 decimals) and its time
    for record in read_channels(record_path("ferndale2022_csmip_ce89486.v2")):
        value, at = record.peak()
        header = record.metadata["peak_header"]
        assert value / GAL == pytest.approx(header["value"], abs=5e-4)
        assert at == pytest.approx(header["time_s"], abs=1e-9)
    # COSMOS real header #64/#65: -6.851512 cm/s2 at 76.215 s
    cosmos = read_record(record_path("anchorage2018_cosmos_akbmr_ud.V2c"))
    value, at = cosmos.peak()
    assert value / GAL == pytest.approx(cosmos.metadata["peak_header"]["value"], abs=5e-7)
    assert at == pytest.approx(cosmos.metadata["peak_header"]["time_s"], abs=1e-9)


def test_channels_and_default(record_path) -> None:
    suzu = record_path("noto2024_jma_suzu_47274.csv")
    channels = read_channels(suzu)
    assert [r.metadata["channel"] for r in channels] == ["NS", "EW", "UD"]
    assert read_record(suzu).metadata["channel"] == "NS"  # default: NS
    assert read_record(suzu, channel=2).metadata["channel"] == "EW"
    assert read_record(suzu, channel="ud").metadata["channel"] == "UD"
    assert read_record(suzu, channel="E-W").metadata["channel"] == "EW"
    meta = channels[0].metadata
    assert meta["station"].startswith("47274") and "珠洲" in meta["station"]
    assert meta["epicentre"]["magnitude"] == 7.6 and meta["encoding"] == "shift_jis"
    with pytest.raises(RecordError, match=r"no channel 'XY'; the file has 1=NS, 2=EW, 3=UD"):
        read_record(suzu, channel="XY")
    with pytest.raises(RecordError, match="channel 4 does not exist"):
        read_record(suzu, channel=4)
    fern = record_path("ferndale2022_csmip_ce89486.v2")
    names = [r.metadata["component"] for r in read_channels(fern)]
    assert names == ["180", "90", "Up"]
    assert read_record(fern).metadata["component"] == "180"  # first horizontal
    assert read_record(fern, channel="up").metadata["channel_index"] == 3
    # a vertical-only file still gives its channel
    assert read_record(record_path("anchorage2018_cosmos_akbmr_ud.V2c")).metadata[
        "component"] == "BNZ"


def test_detection_by_content(record_path, records_dir, tmp_path) -> None:
    for row in MEASURED:
        path = record_path(row[0])
        assert detect_format(path.read_bytes()) == row[2], row[0]
        # any suffix: the content decides
        renamed = tmp_path / f"{path.stem}.bin"
        renamed.write_bytes(path.read_bytes())
        assert read_record(renamed, units=_units_for(row[0])).npts == row[3]
    assert set(record_formats()) >= {"peer-at2", "knet", "jma-csv", "csmip-v2", "cosmos-v2",
                                     "text"}
    with pytest.raises(RecordError, match="SITE CODE"):
        read_record(record_path("kobe1995_jma_ns.AT2"), format="jma-csv")


def test_units_where_the_file_says_and_where_it_does_not(record_path) -> None:
    dat = record_path("elcentro1940_ns_timeacc.dat")
    with pytest.raises(RecordError, match=r"line 1: .*does not say its units.*--units"):
        read_record(dat)
    in_g = read_record(dat, units="g")
    in_gal = read_record(dat, units="gal")
    np.testing.assert_allclose(in_gal.accel_mps2 * GRAVITY_MPS2 / GAL, in_g.accel_mps2,
                               rtol=1e-15)
    assert read_record(dat, units="m/s2").metadata["units_in_file"] == "m/s2"
    with pytest.raises(RecordError, match="header states gal, not 'g'"):
        read_record(record_path("noto2024_jma_suzu_47274.csv"), units="g")
    with pytest.raises(RecordError, match="units of g, not 'gal'"):
        read_record(record_path("kobe1995_jma_ns.AT2"), units="gal")
    with pytest.raises(RecordError, match="unknown acceleration units 'furlong'"):
        read_record(dat, units="furlong")
    with pytest.raises(RecordError, match="not dt = 0.01"):
        read_record(dat, units="g", dt_s=0.01)


# --------------------------------------------------------------------------- text variants
@pytest.mark.parametrize(("text", "kwargs"), [
    ("0.0 0.1\n0.01 -0.2\n0.02 0.3\n", {"units": "g"}),
    ("0.0,0.1\r\n0.01,-0.2\r\n0.02,0.3\r\n", {"units": "g"}),
    ("# El Centro\n# units = g\ntime acc\n0.0;0.1\n0.01;-0.2\n0.02;0.3", {}),
    ("0.1\n-0.2\n0.3\n", {"units": "g", "dt_s": 0.01}),
    ("# dt = 0.01 s, units: g\n0.1\n-0.2\n\n0.3\n", {}),
    ("% comment\n  .1D0\t\n-.2D0  \n  3.0E-01\n", {"units": "g", "dt_s": 0.01}),
])
def test_text_variants(tmp_path, text, kwargs) -> None:
    path = tmp_path / "record.txt"
    path.write_text(text, newline="")
    record = read_record(path, **kwargs)
    np.testing.assert_allclose(record.accel_mps2, np.array([0.1, -0.2, 0.3]) * GRAVITY_MPS2,
                               rtol=1e-15)
    assert record.dt_s == pytest.approx(0.01)


@pytest.mark.parametrize(("text", "kwargs", "line", "message"), [
    ("0.1\n0.2\n", {"units": "g"}, 1, "give the step"),
    ("0 0.1\n0.01 0.2\n0.03 0.2\n", {"units": "g"}, 3, "not uniform"),
    ("0 0.1\n0.01 0.2 0.3\n", {"units": "g"}, 2, "expected 2 value"),
    ("0 0.1\n0.01 abc\n", {"units": "g"}, 2, "expected a number, found 'abc'"),
    ("0 0.1\n0.01 1e999\n", {"units": "g"}, 2, "finite"),
    ("0 0.1\n0.01 1e308\n", {"units": "g"}, 2, "overflows"),
])
def test_text_errors(tmp_path, text, kwargs, line, message) -> None:
    path = tmp_path / "record.txt"
    path.write_text(text)
    with pytest.raises(RecordError, match=message) as info:
        read_record(path, **kwargs)
    assert info.value.file == str(path) and info.value.line == line


@pytest.mark.parametrize("name", sorted({row[0] for row in MEASURED}))
def test_line_endings_do_not_matter(record_path, tmp_path, name) -> None:
    # JMA's own downloads are often CRLF, the shared copies LF (docs/RECORDS.md); CSMIP is CRLF
    data = record_path(name).read_bytes()
    lf = data.replace(b"\r\n", b"\n")
    expected = [r.accel_mps2 for r in read_channels(record_path(name), units=_units_for(name))]
    for variant, content in (("crlf", lf.replace(b"\n", b"\r\n")), ("lf", lf)):
        path = tmp_path / f"{variant}_{name}"
        path.write_bytes(content)
        got = [r.accel_mps2 for r in read_channels(path, units=_units_for(name))]
        assert len(got) == len(expected)
        for a, b in zip(got, expected, strict=True):
            np.testing.assert_array_equal(a, b)
