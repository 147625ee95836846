"""``record inspect`` names the window it judged, warns when it misses the strong motion,
and gives the strong-motion window's capability; its plot panels share one time axis."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import cli

from nsbc_rt.config import ReferenceConfig, load_config
from nsbc_rt.records import Record
from nsbc_rt.records.inspect import format_inspection, inspect_record, record_figure
from nsbc_rt.records.prepare import prepare_reference
from nsbc_rt.records.window import check_window, strong_motion_window

REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG = REPO_ROOT / "configs" / "paper-sim.toml"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*cli(), *args], capture_output=True, text=True, timeout=300,
                          cwd=REPO_ROOT)


def burst_record(pga_at_s: float, duration_s: float = 60.0, dt_s: float = 0.01) -> Record:
    """Quiet noise with one strong 4 s burst centred at ``pga_at_s`` (its peak there)."""
    t = np.arange(round(duration_s / dt_s)) * dt_s
    rng = np.random.default_rng(3)
    accel = 0.01 * rng.standard_normal(t.size)
    burst = np.abs(t - pga_at_s) < 2.0
    accel[burst] += 2.0 * np.sin(2 * np.pi * 2.0 * t[burst]) * np.cos(
        np.pi * (t[burst] - pga_at_s) / 4.0) ** 2
    accel[np.argmin(np.abs(t - pga_at_s))] = 5.0
    return Record(accel, dt_s, {"path": "burst.txt", "channel": "X", "format": "text"})


def test_check_window_warns_on_pga_or_arias_cut() -> None:
    record = burst_record(pga_at_s=40.0)
    inside = check_window(record, (30.0, 50.0), "test")
    assert inside.contains_pga and inside.arias_fraction > 0.95 and inside.warning is None
    assert inside.contains_strong_motion
    early = check_window(record, (0.0, 30.0), "test")
    assert not early.contains_pga and early.arias_fraction < 0.05
    assert not early.contains_strong_motion
    assert "the window 0-30 s leaves out the PGA (40.00 s)" in early.warning
    assert "% of the Arias intensity" in early.warning
    # keeps the PGA but cuts the burst's second half: more than 5 % of the Arias intensity
    half = check_window(record, (0.0, 40.5), "test")
    assert half.contains_pga and 0.05 < 1 - half.arias_fraction
    assert "PGA" not in half.warning and "Arias" in half.warning
    whole = check_window(record, (0.0, None), "test")
    assert whole.end_s == record.duration_s and whole.arias_fraction == pytest.approx(1.0)
    assert whole.warning is None


def test_strong_motion_window_keeps_pga_and_95_percent() -> None:
    for at in (5.0, 40.0, 57.0):
        record = burst_record(pga_at_s=at)
        start, end = strong_motion_window(record, taper_s=0.5)
        assert start == int(start) and 0.0 <= start < at < end <= record.duration_s
        check = check_window(record, (start, end), "strong")
        assert check.warning is None and check.arias_fraction >= 0.95
        assert start >= at - 2.0 - 1.5 - 1.0 and end <= at + 2.0 + 1.5 + 1.0


def test_inspect_summary_names_window_and_strong_motion() -> None:
    config = load_config(CONFIG)
    record = burst_record(pga_at_s=45.0)
    summary = inspect_record(record, config)
    assert summary["window"]["source"] == f"[reference] window_s of {CONFIG}"
    assert summary["window"]["start_s"] == 0.0 and summary["window"]["end_s"] == 30.0
    assert summary["window_warning"] == summary["window"]["warning"] is not None
    strong = summary["strong_motion"]
    assert strong["contains_pga"] and strong["arias_fraction"] >= 0.95
    # the quiet 0-30 s fit far more scale than the burst: never offered as the record's
    assert strong["capability"]["largest_scale"] < summary["capability"]["largest_scale"]
    text = format_inspection(summary)
    assert "  warning: the window 0-30 s leaves out the PGA (45.00 s)" in text
    start, end = strong["window_s"]
    assert f"table, strong motion {start:g}-{end:g} s (--window {start:g},{end:g}" in text
    # the strong-motion window given as the window: no warning, and the same capability
    again = inspect_record(record, config, reference_config=ReferenceConfig(
        window_s=(start, end)), window_source="--window")
    assert again["window_warning"] is None and again["window"]["source"] == "--window"
    assert again["capability"] == strong["capability"]
    assert "warning" not in format_inspection(again) and "strong motion" not in \
        format_inspection(again)


def test_inspect_cli_noto_suzu_and_tohoku(record_path) -> None:
    suzu = record_path("noto2024_jma_suzu_47274.csv")
    proc = run("record", "inspect", str(suzu), "--config", str(CONFIG), "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["pga_time_s"] == pytest.approx(39.95)
    window = summary["window"]
    assert not window["contains_pga"] and window["arias_fraction"] < 0.05
    assert "leaves out the PGA (39.95 s)" in summary["window_warning"]
    start, end = summary["strong_motion"]["window_s"]
    assert start <= summary["t5_s"] and summary["t95_s"] <= end
    strong_scale = summary["strong_motion"]["capability"]["largest_scale"]
    assert strong_scale < summary["capability"]["largest_scale"] / 5  # 1.4 against 17.5
    text = run("record", "inspect", str(suzu), "--config", str(CONFIG))
    assert text.returncode == 0, text.stderr
    lines = text.stdout.splitlines()
    assert any(line.startswith("  warning: the window 0-30 s leaves out the PGA") for line in lines)
    assert any(line.startswith("  table, window 0-30 s: FITS") for line in lines)
    assert any(line.startswith(f"  table, strong motion {start:g}-{end:g} s") for line in lines)
    # the suggested --window: judged as given, no warning, the same capability
    given = run("record", "inspect", str(suzu), "--config", str(CONFIG), "--json",
                "--window", f"{start:g},{end:g}")
    assert given.returncode == 0, given.stderr
    given = json.loads(given.stdout)
    assert given["window"]["source"] == f"--window {start:g},{end:g}"
    assert given["window_warning"] is None
    assert given["capability"]["largest_scale"] == pytest.approx(strong_scale)

    tohoku = run("record", "inspect", str(record_path("tohoku2011_knet_myg004.NS")),
                 "--config", str(CONFIG), "--json")
    assert tohoku.returncode == 0, tohoku.stderr
    tohoku = json.loads(tohoku.stdout)
    assert tohoku["pga_time_s"] == pytest.approx(95.6)
    assert "leaves out the PGA (95.60 s)" in tohoku["window_warning"]


def test_inspect_cli_kobe_window_keeps_the_strong_motion(record_path) -> None:
    proc = run("record", "inspect", str(record_path("kobe1995_jma_ns.AT2")), "--config",
               str(CONFIG), "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["window_warning"] is None
    assert summary["window"]["contains_pga"] and summary["window"]["arias_fraction"] > 0.95


def test_record_figure_one_time_axis_labels_and_window() -> None:
    import matplotlib.pyplot as plt

    record = burst_record(pga_at_s=45.0)
    reference = prepare_reference(record, 1000.0, 1.0, ReferenceConfig(window_s=(10.0, 30.0)))
    fig = record_figure(record, reference)
    try:
        axes = fig.axes
        assert len(axes) == 5
        assert all(ax.get_xlabel() for ax in axes)
        limits = {ax.get_xlim() for ax in axes[:3]}
        assert len(limits) == 1
        low, high = limits.pop()
        assert low <= 0.0 and high >= record.duration_s
        for ax in axes[:3]:  # the window shaded: a patch spanning exactly 10-30 s
            spans = [p.get_x() for p in ax.patches] + [p.get_x() + p.get_width()
                                                       for p in ax.patches]
            assert 10.0 in spans and 30.0 in spans
        labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
        assert "window 10-30 s" in labels and any(label.startswith("PGA") for label in labels)
    finally:
        plt.close(fig)
