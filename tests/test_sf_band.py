"""The S_f band has one source, the config's ``[metrics] band_hz``.

The daemon's telemetry, the log report, the figures of the report and of
``simulate --plots``, and ``simulate`` itself take their band from the config;
the only place the default is written is :class:`nsbc_rt.config.MetricsConfig`.
Here a config with ``band_hz = [0.2, 10.0]`` changes each of them the same way.
"""

from __future__ import annotations

import ast
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from nsbc_rt import plots
from nsbc_rt.config import MetricsConfig, load_config
from nsbc_rt.metrics import fourier_similarity
from nsbc_rt.rt.ring import FIELD_INDEX, N_FIELDS, SAMPLE_FIELDS
from nsbc_rt.rt.states import State
from nsbc_rt.service import report, telemetry
from nsbc_rt.service.daemon import Daemon

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper-sim.toml"
BAND = (0.2, 10.0)  # not the default: every consumer must follow it
FS = 500.0


def _config_text(band: tuple[float, float]) -> str:
    text = PAPER.read_text(encoding="utf-8")
    new, count = re.subn(r"(?m)^(\[metrics\][^\[]*?^band_hz\s*=\s*)\[[^\]]*\]",
                         rf"\g<1>[{band[0]!r}, {band[1]!r}]", text)
    assert count == 1, "configs/paper-sim.toml has no [metrics] band_hz line"
    return new


@pytest.fixture()
def band_config(tmp_path: Path) -> Path:
    """configs/paper-sim.toml with ``[metrics] band_hz = [0.2, 10.0]``, beside the original."""
    path = tmp_path / "band.toml"
    path.write_text(_config_text(BAND), encoding="utf-8")
    assert load_config(path).metrics.band_hz == BAND
    return path


def _rows(n_running: int = 4000) -> np.ndarray:
    """Ring rows: 100 ARMED, ``n_running`` RUNNING (a broadband reference and a table that
    follows it below ~8 Hz, with noise), 50 RAMP_DOWN."""
    rng = np.random.default_rng(11)
    n = 100 + n_running + 50
    rows = np.zeros((n, N_FIELDS))
    rows[:, FIELD_INDEX["sample"]] = np.arange(n)
    rows[:, FIELD_INDEX["time_s"]] = np.arange(n) / FS
    state = np.full(n, float(State.RUNNING))
    state[:100], state[100 + n_running:] = float(State.ARMED), float(State.RAMP_DOWN)
    rows[:, FIELD_INDEX["state"]] = state
    ref = rng.standard_normal(n)
    rows[:, FIELD_INDEX["reference_accel"]] = ref
    sos = signal.butter(4, 8.0, fs=FS, output="sos")
    rows[:, FIELD_INDEX["table_accel"]] = (signal.sosfilt(sos, ref)
                                           + 0.1 * rng.standard_normal(n))
    return rows


def _running(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep = rows[:, FIELD_INDEX["state"]] == State.RUNNING
    return rows[keep, FIELD_INDEX["reference_accel"]], rows[keep, FIELD_INDEX["table_accel"]]


def _run_dict(rows: np.ndarray, config_toml: str | None) -> dict:
    """The run as :func:`nsbc_rt.service.mcap_read.read_run` returns it, for ``rows``."""
    run = {name: rows[:, i] for i, name in enumerate(SAMPLE_FIELDS)}
    run["sample"] = rows[:, FIELD_INDEX["sample"]].astype(np.int64)
    manifest = {"controller": "nsbc", "model": {"name": "LM1"}, "record": {"scale": 0.8}}
    if config_toml is not None:
        manifest.update(config_toml=config_toml, config_path="band.toml")
    run.update(manifest=manifest, events=[], dropped=0, run_id=7, sample_rate_hz=FS,
               run_end={"type": "run_end", "completed": True}, complete=True,
               parts=["run_000007.mcap"])
    return run


def _telemetry_sf(argv: list[str], rows: np.ndarray) -> float:
    """The final S_f of the telemetry process started with ``argv``, on ``rows``."""
    args = telemetry.build_parser().parse_args(argv)
    stats = telemetry.RunStats(args.band, args.window_s)
    for chunk in np.array_split(rows, 17):
        stats.update(chunk)
    stats.update_sf(time.monotonic(), force=True)
    assert stats.S_f is not None
    return stats.S_f


def _band_edges_drawn(monkeypatch: pytest.MonkeyPatch, draw) -> set[float]:
    """The x of the vertical lines on panel (b) of the figure ``draw()`` saves."""
    figures = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figures.append(fig) or Path(path))
    draw()
    (fig,) = figures
    (ax,) = [a for a in fig.axes if a.get_title(loc="left").startswith("(b)")]
    edges = {float(line.get_xdata()[0]) for line in ax.lines
             if len(line.get_xdata()) == 2 and line.get_xdata()[0] == line.get_xdata()[1]}
    plots.plt.close(fig)
    return edges


# --------------------------------------------------------------------------- the one literal
def test_the_default_is_the_papers_band() -> None:
    # the paper's S_f band (Sec. 3.1.2); configs/paper-sim.toml states the same
    assert MetricsConfig().band_hz == (0.1, 20.0)
    assert load_config(PAPER).metrics.band_hz == MetricsConfig().band_hz


def _band_literals(path: Path) -> list[tuple[int, str | None]]:
    """(line, enclosing class) of every (0.1, 20) tuple or list literal in ``path``."""
    default = MetricsConfig().band_hz
    found = []

    def visit(node: ast.AST, cls: str | None) -> None:
        for child in ast.iter_child_nodes(node):
            inner = child.name if isinstance(child, ast.ClassDef) else cls
            if (isinstance(child, ast.Tuple | ast.List) and len(child.elts) == 2
                    and all(isinstance(e, ast.Constant) and isinstance(e.value, int | float)
                            and not isinstance(e.value, bool) for e in child.elts)
                    and tuple(float(e.value) for e in child.elts) == default):
                found.append((child.lineno, cls))
            visit(child, inner)

    visit(ast.parse(path.read_text(encoding="utf-8")), None)
    return found


def test_the_default_band_is_written_once_in_the_code() -> None:
    hits = []
    for folder in (ROOT / "nsbc_rt", ROOT / "drivers"):
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            hits += [f"{rel}:{line}" for line, cls in _band_literals(path)
                     if not (rel == "nsbc_rt/config/loader.py" and cls == "MetricsConfig")]
    assert not hits, ("the S_f band is written outside MetricsConfig (use "
                      f"MetricsConfig().band_hz or the config's [metrics] band_hz): {hits}")


def test_fourier_similarity_needs_a_band() -> None:
    ref = np.sin(np.arange(1000) * 0.05)
    with pytest.raises(TypeError):
        fourier_similarity(ref, ref, FS)  # type: ignore[call-arg]


# --------------------------------------------------------------------------- telemetry
def test_the_daemon_gives_telemetry_the_config_band(band_config: Path) -> None:
    command = Daemon(band_config).child_command("telemetry")
    assert command[1:3] == ["-m", "nsbc_rt.service.telemetry"]
    assert telemetry.build_parser().parse_args(command[3:]).band == BAND


def test_telemetry_without_band_uses_the_default() -> None:
    args = telemetry.build_parser().parse_args(["--samples", "x", "--rig", "r"])
    assert args.band == MetricsConfig().band_hz == telemetry.DEFAULT_BAND_HZ


@pytest.mark.parametrize("band", [(0.1, 20.0), (0.1 + 0.2, 1.0 / 3.0), (0.0, 1e3)])
def test_band_argument_round_trips_exactly(band: tuple[float, float]) -> None:
    args = telemetry.build_parser().parse_args(["--samples", "x", "--rig", "r", "--band",
                                                telemetry.band_arg(band)])
    assert args.band == band


@pytest.mark.parametrize("text", ["1", "1,2,3", "a,b", "5,1", "-1,2"])
def test_band_argument_rejects(text: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        telemetry.build_parser().parse_args(["--samples", "x", "--rig", "r", "--band", text])
    assert "--band" in capsys.readouterr().err


# --------------------------------------------------------------------------- telemetry = report
def test_telemetry_and_report_follow_the_config_band_alike(
        band_config: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rows = _rows()
    ref, meas = _running(rows)
    expected = fourier_similarity(ref, meas, FS, BAND)
    default = fourier_similarity(ref, meas, FS, MetricsConfig().band_hz)
    assert abs(expected - default) > 5.0  # the band matters here [%]

    live = _telemetry_sf(Daemon(band_config).child_command("telemetry")[3:], rows)
    run = _run_dict(rows, band_config.read_text(encoding="utf-8"))
    monkeypatch.setattr(report, "read_run", lambda paths, siblings: run)
    logged = report.report_run([Path("run_000007.mcap")])["S_f"]
    assert math.isclose(live, expected, rel_tol=1e-12)
    assert math.isclose(logged, expected, rel_tol=1e-12)


def test_report_of_a_log_without_config_uses_the_default(
        monkeypatch: pytest.MonkeyPatch) -> None:
    rows = _rows()
    ref, meas = _running(rows)
    monkeypatch.setattr(report, "read_run", lambda paths, siblings: _run_dict(rows, None))
    s_f = report.report_run([Path("run_000007.mcap")])["S_f"]
    assert math.isclose(s_f, fourier_similarity(ref, meas, FS, MetricsConfig().band_hz),
                        rel_tol=1e-12)


# --------------------------------------------------------------------------- figures
def test_report_figure_marks_the_config_band_and_shows_its_numbers(
        band_config: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    rows = _rows()
    run = _run_dict(rows, band_config.read_text(encoding="utf-8"))
    monkeypatch.setattr(report, "read_run", lambda paths, siblings: run)
    summaries = []
    edges = _band_edges_drawn(monkeypatch, lambda: summaries.append(
        report.report_run([Path("run_000007.mcap")], plots_dir=tmp_path)))
    assert edges == set(BAND)
    assert summaries[0]["plots"] == [str(tmp_path / "run_000007.png")]


def test_simulate_plots_mark_the_config_band(band_config: Path,
                                             monkeypatch: pytest.MonkeyPatch,
                                             tmp_path: Path) -> None:
    from test_plots import _synthetic_run

    import nsbc_rt.simulate
    from nsbc_rt.cli import _run_case

    monkeypatch.setattr(nsbc_rt.simulate, "simulate",
                        lambda config, reference, controller, model, kernel: _synthetic_run())
    edges = _band_edges_drawn(monkeypatch, lambda: _run_case(
        (str(band_config), None, "nsbc", "LM1", str(tmp_path), "numba")))
    assert edges == set(BAND)


# --------------------------------------------------------------------------- simulate
def test_simulate_computes_s_f_in_the_config_band(band_config: Path) -> None:
    from nsbc_rt.records import prepare_reference, synthetic_record
    from nsbc_rt.simulate import simulate

    config = load_config(band_config)
    reference = prepare_reference(synthetic_record(duration_s=6.0), config.sample_rate_hz,
                                  scale=0.1)
    result = simulate(config, reference, "nsbc", "LM1")
    running = (result.state == int(State.RUNNING) if result.state.size
               else np.ones(result.reference_accel.size, dtype=bool))
    ref, table = result.reference_accel[running], result.table_accel[running]
    finite = np.isfinite(ref) & np.isfinite(table)
    assert finite.all()
    assert math.isclose(result.S_f, fourier_similarity(ref, table, config.sample_rate_hz, BAND),
                        rel_tol=1e-12)
