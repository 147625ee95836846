"""Fuzz tests (hypothesis) of every record parser.

Whatever the bytes (arbitrary, truncated real files, mutated real files, other
encodings, huge numbers, NaN), the only exception that escapes a parser is
:class:`~nsbc_rt.errors.RecordError`, and its message names the file and the line.
The CLI part checks that such a file gives one line on stderr and exit code 2.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
from helpers import cli
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nsbc_rt.errors import RecordError
from nsbc_rt.records import get_format, read_record, record_formats
from nsbc_rt.records.detect import detect_format

SOURCE = "fuzzed.rec"
FORMATS = record_formats()
# one shared file per format, the seed of the mutation tests (docs/RECORDS.md lists them)
SEEDS = {
    "peer-at2": "elcentro1940_ns_peknold.AT2",
    "knet": "tohoku2011_knet_myg004.NS",
    "jma-csv": "noto2024_jma_wajima_67016.csv",
    "csmip-v2": "ferndale2022_csmip_ce89486.v2",
    "cosmos-v2": "anchorage2018_cosmos_akbmr_ud.V2c",
    "text": "elcentro1940_ns_timeacc.dat",
}
# NSBC_FUZZ_EXAMPLES=2000 for a long local run
FUZZ = settings(max_examples=int(os.environ.get("NSBC_FUZZ_EXAMPLES", "60")), deadline=None,
                database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
NASTY = [b"nan", b"NaN", b"inf", b"-inf", b"1e999", b"-1e308", b"1e308", b"9.9e307",
         b"-1.7e308", b"9" * 400, b"1e-400",
         b"\x00", b"\xff\xfe", b"\x81\x40", b",,,,", b"\r", b"\n\n\n", b"-", b".", b"e5",
         b"0x1F", b"1_000", b"\xe7\x8f\xa0", b"   ", b"\t", b"NPTS= 5, DT= 0.01",
         b"Scale Factor 1(gal)/0", b"SAMPLING RATE= 0Hz", b"units=furlongs"]


def _parse_all_ways(data: bytes, fmt: str) -> None:
    """Parse with the format forced, with the user giving units and dt, and detected."""
    parser = get_format(fmt).load()
    for kwargs in ({}, {"units": "g", "dt_s": 0.01}):
        try:
            records = parser(data, SOURCE, **kwargs)
        except RecordError as exc:
            assert exc.file == SOURCE, exc
            assert exc.line is not None and exc.line >= 1, exc
            assert str(exc).startswith(f"{SOURCE}, line {exc.line}: "), exc
        else:
            assert records, "a parser returned no channel"
            for record in records:
                assert record.npts >= 1 and record.dt_s > 0
    detected = detect_format(data)  # never raises
    assert detected is None or detected in FORMATS


@pytest.mark.parametrize("fmt", FORMATS)
@FUZZ
@given(data=st.binary(max_size=2000))
def test_arbitrary_bytes(fmt, data) -> None:
    _parse_all_ways(data, fmt)


@pytest.mark.parametrize("fmt", FORMATS)
@FUZZ
@given(text=st.text(alphabet=st.sampled_from(list("0123456789.-+eEdD ,;\t\n\r#=%NPTSDTgal")),
                    max_size=400))
def test_number_soup(fmt, text) -> None:
    _parse_all_ways(text.encode(), fmt)


def _seed_bytes(records_dir: Path, fmt: str, limit: int = 40000) -> bytes:
    path = records_dir / SEEDS[fmt]
    if not path.is_file():
        pytest.skip(f"record {path} does not exist")
    return path.read_bytes()[:limit]


@pytest.mark.parametrize("fmt", FORMATS)
@FUZZ
@given(cut=st.floats(0.0, 1.0), data=st.data())
def test_truncated_and_mutated_real_files(records_dir, fmt, cut, data) -> None:
    seed = _seed_bytes(records_dir, fmt)
    truncated = seed[: int(cut * len(seed))]
    _parse_all_ways(truncated, fmt)
    position = data.draw(st.integers(0, len(seed)))
    width = data.draw(st.integers(0, 40))
    patch = data.draw(st.sampled_from(NASTY) | st.binary(max_size=20))
    _parse_all_ways(seed[:position] + patch + seed[position + width:], fmt)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("encoding", ["utf-16", "utf-32", "shift_jis", "cp1252", "euc_jp"])
def test_other_encodings(records_dir, fmt, encoding) -> None:
    text = _seed_bytes(records_dir, fmt, 20000).decode("shift_jis" if fmt == "jma-csv"
                                                       else "latin-1")
    _parse_all_ways(text.encode(encoding, errors="replace"), fmt)


HUGE = {
    "peer-at2": b"PEER NGA\nx\nACCELERATION TIME SERIES IN UNITS OF G\nNPTS= 2, DT= .01 SEC\n"
                b" 0.1 1e308\n",
    "knet": b"".join(f"{k:<18}1\n".encode() for k in (
        "Origin Time", "Lat.", "Long.", "Depth. (km)", "Mag.", "Station Code", "Station Lat.",
        "Station Long.", "Station Height(m)", "Record Time")) + b"Sampling Freq(Hz) 100Hz\n"
        b"Duration Time(s)  0.03\nDir.              N-S\nScale Factor      3920(gal)/1\n"
        b"Max. Acc. (gal)   1\nLast Correction   1\nMemo.\n 1 1e307 -1e307\n",
    "jma-csv": b"SITE CODE= 1,1,1,1,1\n SAMPLING RATE= 100Hz\n UNIT  = g\n NS,EW\n"
               b"1,1\n1e308,1\n",
    "csmip-v2": None, "cosmos-v2": None,
    "text": b"0 1\n0.01 1e308\n",
}


@pytest.mark.parametrize("fmt", [f for f, v in HUGE.items() if v is not None])
def test_huge_numbers_name_the_line(fmt) -> None:
    with pytest.raises(RecordError, match="overflows") as info:
        get_format(fmt).load()(HUGE[fmt], SOURCE, units="g" if fmt == "text" else None)
    assert info.value.line == HUGE[fmt].count(b"\n")


def test_cli_one_line_exit_2(tmp_path) -> None:
    bad = tmp_path / "broken.AT2"
    bad.write_bytes(b"PEER NGA STRONG MOTION DATABASE RECORD\nx\nACCELERATION TIME SERIES IN "
                    b"UNITS OF G\nNPTS=  3, DT= .01 SEC\n 0.1 nan 0.2\n")
    with pytest.raises(RecordError, match="line 5"):
        read_record(bad)
    proc = subprocess.run([*cli(), "record", "inspect", str(bad)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{bad}, line 5:" in lines[0] and "nan" in lines[0]
    assert "Traceback" not in proc.stderr and proc.stdout == ""
