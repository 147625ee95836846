"""The figures: a report's plot marks the trip or the stop and names the outcome; the
stability figure keeps every model's curve visible and explains its dotted curves.

The figures are caught before they are saved (``plots._save`` replaced), and their
artists inspected; one of each is also written, to check it is a PNG.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from test_report import events_of, make_run

from nsbc_rt import plots
from nsbc_rt.config import load_config
from nsbc_rt.control.stability import analyse_config
from nsbc_rt.service import report

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "paper-sim.toml"


@pytest.fixture
def figures(monkeypatch):
    """The figures the plot functions make, instead of files."""
    made = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: made.append(fig) or Path(path))
    return made


def _panel(fig, prefix: str):
    (ax,) = [a for a in fig.axes if a.get_title(loc="left").startswith(prefix)]
    return ax


def _vertical_lines(ax) -> dict[float, tuple]:
    """x -> colour of each vertical line spanning the axes."""
    found = {}
    for line in ax.get_lines():
        x, y = line.get_xdata(), line.get_ydata()
        if len(x) == 2 and x[0] == x[1] and list(y) == [0, 1]:
            found[float(x[0])] = to_rgba(line.get_color())
    return found


def _texts(ax) -> list[str]:
    return [t.get_text() for t in ax.texts]


def test_a_fault_run_is_marked_at_its_trip_and_named_in_the_title(monkeypatch, figures,
                                                                   tmp_path):
    run = make_run(events_of("fault", 339, faults=("DIVERGENCE",)), played=340)
    monkeypatch.setattr(report, "read_run", lambda paths, siblings: run)
    summary = report.report_run([Path("run_000003.mcap")], plots_dir=tmp_path)
    (fig,) = figures
    title = fig._suptitle
    assert title.get_text().endswith(": FAULT DIVERGENCE at sample 339 (t = 0.339 s)")
    assert to_rgba(title.get_color()) == to_rgba("tab:red")
    for prefix in ("(a)", "(c)", "(d)"):
        lines = _vertical_lines(_panel(fig, prefix))
        assert lines == {0.339: to_rgba(plots.MARK_COLORS["fault"])}, prefix
    assert "FAULT DIVERGENCE" in _texts(_panel(fig, "(a)"))
    assert "FAULT DIVERGENCE" in _texts(_panel(fig, "(c)"))
    fourier = _panel(fig, "(b)").get_title(loc="left")
    assert "0.340 s" in fourier and "340 samples that ran" in fourier
    assert summary["plots"] == [str(tmp_path / "run_000003.png")]
    # sigma is drawn only where the controller computed it (RUNNING)
    (sigma,) = _panel(fig, "(d)").get_lines()[:1]
    values = np.asarray(sigma.get_ydata(), dtype=float)
    assert np.all(np.isfinite(values[:340])) and np.all(np.isnan(values[340:]))


def test_a_stopped_run_is_marked_at_its_stop(monkeypatch, figures, tmp_path):
    run = make_run(events_of("stop", 1480), played=1480)
    monkeypatch.setattr(report, "read_run", lambda paths, siblings: run)
    report.report_run([Path("run_000003.mcap")], plots_dir=tmp_path)
    (fig,) = figures
    assert fig._suptitle.get_text().endswith(": STOPPED at 37.0 % (sample 1480 of 4000)")
    assert to_rgba(fig._suptitle.get_color()) == to_rgba("black")
    assert _vertical_lines(_panel(fig, "(c)")) == {1.48: to_rgba(plots.MARK_COLORS["stop"])}
    assert "STOP" in _texts(_panel(fig, "(c)"))


def test_the_report_figure_is_a_png(monkeypatch, tmp_path):
    run = make_run(events_of("fault", 339, faults=("DIVERGENCE",)), played=340)
    monkeypatch.setattr(report, "read_run", lambda paths, siblings: run)
    (path,) = report.report_run([Path("run_000003.mcap")], plots_dir=tmp_path)["plots"]
    assert Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_stability_keeps_lm1_visible_under_eq28_and_explains_the_dotted_curves(figures):
    results = analyse_config(load_config(CONFIG), ["LM1", "LM1.5", "eq28"])
    plots.plot_stability(results, "unused.png")
    (fig,) = figures
    nyquist = _panel(fig, "(a)")
    legend = [t.get_text() for t in nyquist.get_legend().get_texts()]
    assert any("dotted" in text and "negative frequencies" in text for text in legend), legend
    (eq28,) = [t for t in legend if t.startswith("eq28")]
    assert eq28.endswith("(on LM1's curve)")          # said, not hidden
    assert not any(t.startswith("LM1.5") and "curve" in t for t in legend)
    handles = {t.get_text().split(":")[0]: h for t, h in
               zip(nyquist.get_legend().get_texts(), nyquist.get_legend().legend_handles,
                   strict=True)}
    lm1 = next(line for line in nyquist.get_lines() if line.get_label().startswith("LM1:"))
    top = next(line for line in nyquist.get_lines() if line.get_label().startswith("eq28"))
    # LM1 is wider and below: eq28 drawn on it leaves it visible on both sides
    assert lm1.get_linewidth() > top.get_linewidth() + 0.5
    assert lm1.get_zorder() < top.get_zorder()
    styles = {name: handles[name].get_linestyle() for name in ("LM1", "LM1.5", "eq28")}
    assert len(set(styles.values())) == 3, styles
    error = _panel(fig, "(b)")
    labels = [t.get_text() for t in error.get_legend().get_texts()]
    assert "eq28 (on LM1)" in labels
    widths = {line.get_label(): line.get_linewidth() for line in error.get_lines()}
    assert widths["LM1"] > widths["eq28 (on LM1)"]
