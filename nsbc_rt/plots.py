"""Paper-style figures as PNG files (matplotlib, Agg backend; never shown).

* :func:`plot_run`: one closed-loop run like the paper's Figures 7-10,
  (a) table acceleration vs reference, (b) their Fourier amplitude spectra,
  (c) friction coefficient vs sliding displacement, (d) friction coefficient
  vs sliding velocity, (e) storey shear vs inter-storey drift.
* :func:`plot_stability`: Figure 11, (a) Nyquist curves of the open loop of
  eq 19 and (b) |G_e/r| of eq 18.
* :func:`plot_sweep_margins`: gain/phase margins of a table-scale sweep.

Outside the real-time world: these run after a test or an analysis.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")  # no display, ever: files only

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from nsbc_rt.metrics import format_similarity, fourier_amplitude  # noqa: E402

if TYPE_CHECKING:  # pragma: no cover
    from nsbc_rt.control.stability import StabilityResult
    from nsbc_rt.simulate import RunResult

#: frequency axis of the Fourier spectra [Hz]
FOURIER_XLIM_HZ = (0.05, 50.0)
#: frequency axis of |G_e/r| (above ~100 Hz only the delays matter) [Hz]
ERROR_XLIM_HZ = (1e-2, 1e2)
DPI = 120
REFERENCE_STYLE = {"color": "0.45", "lw": 1.0, "label": "reference"}
TABLE_STYLE = {"color": "tab:red", "lw": 0.8, "label": "table"}


def run_stem(result: RunResult) -> str:
    """File stem of a run: ``{controller}_{model}_{scale:.2f}``, e.g. ``nsbc_LM1_0.80``."""
    stem = f"{result.controller}_{result.model}_{result.scale:.2f}"
    return re.sub(r"[^A-Za-z0-9._-]+", "-", stem)


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _as_2d(values: np.ndarray | None, n: int) -> np.ndarray:
    """Storey arrays as (n, N); an absent or empty one as (n, 0)."""
    if values is None:
        return np.zeros((n, 0))
    arr = np.asarray(values, dtype=float)
    return arr.reshape(n, -1) if arr.size else np.zeros((n, 0))


def _panel_time(ax, result: RunResult) -> None:
    ax.plot(result.time_s, result.reference_accel, **REFERENCE_STYLE)
    ax.plot(result.time_s, result.table_accel, **TABLE_STYLE)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("acceleration [m/s$^2$]")
    ax.set_title("(a) table acceleration", loc="left")
    ax.legend(loc="upper right", fontsize="small")
    ax.grid(True, alpha=0.3)


def _panel_fourier(ax, result: RunResult, band_hz: tuple[float, float],
                   title: str | None = None) -> None:
    f_r, a_r = fourier_amplitude(result.reference_accel, result.sample_rate_hz)
    f_y, a_y = fourier_amplitude(result.table_accel, result.sample_rate_hz)
    # log-log: drop the 0 Hz bin
    ax.loglog(f_r[1:], a_r[1:], **REFERENCE_STYLE)
    ax.loglog(f_y[1:], a_y[1:], **TABLE_STYLE)
    ax.axvspan(*band_hz, color="tab:blue", alpha=0.06, lw=0)
    for edge in band_hz:
        ax.axvline(edge, color="tab:blue", lw=0.6, ls="--")
    ax.set_xlim(*FOURIER_XLIM_HZ)
    positive = np.concatenate([a_r[1:], a_y[1:]])
    positive = positive[np.isfinite(positive) & (positive > 0)]
    if positive.size:
        ax.set_ylim(max(positive.max() * 1e-4, positive.min()), positive.max() * 2)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("Fourier amplitude [m/s]")
    ax.set_title(title or f"(b) $S_t$ = {result.S_t:.2f} %, $S_f$ = {result.S_f:.2f} %",
                 loc="left")
    ax.legend(loc="lower left", fontsize="small")
    ax.grid(True, which="both", alpha=0.2)


def _panel_friction(ax, x: np.ndarray, mu: np.ndarray, xlabel: str, title: str) -> None:
    ax.plot(x, mu, color="tab:green", lw=0.7)
    ax.axhline(0.0, color="0.6", lw=0.5)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("friction coefficient [-]")
    ax.set_title(title, loc="left")
    ax.grid(True, alpha=0.3)


def _panel_storeys(ax, drift: np.ndarray, shear: np.ndarray) -> None:
    n_storeys = min(drift.shape[1], shear.shape[1])
    if n_storeys == 0:
        ax.text(0.5, 0.5, "no storeys recorded", ha="center", va="center",
                transform=ax.transAxes)
    for i in range(n_storeys):
        # storey i of the recording is the (i + 2)-th mass of eq 20 (m2 is the first storey)
        ax.plot(drift[:, i] * 1e3, shear[:, i] * 1e-3, lw=0.7,
                label=f"storey {i + 1}" if n_storeys > 1 else None)
    if n_storeys > 1:
        ax.legend(fontsize="small")
    ax.set_xlabel("inter-storey drift [mm]")
    ax.set_ylabel("storey shear [kN]")
    ax.set_title("(e) shear vs drift", loc="left")
    ax.grid(True, alpha=0.3)


def plot_run(result: RunResult, out_dir: str | Path, stem: str | None = None, *,
             band_hz: tuple[float, float]) -> list[Path]:
    """One closed-loop run as a figure like the paper's Figures 7-10.

    Parameters
    ----------
    result
        The run (any object with :class:`~nsbc_rt.simulate.RunResult`'s fields).
        Uses ``time_s`` [s], ``reference_accel``, ``table_accel`` [m/s^2],
        ``plant["friction_coeff"]`` [-], ``plant["sliding_disp"]`` [m],
        ``plant["sliding_vel"]`` [m/s], ``plant["storey_drift"]`` [m] and
        ``plant["storey_shear"]`` [N], each (n,) or (n, N storeys).
    out_dir
        Folder of the PNG (created if needed).
    stem
        File stem; default :func:`run_stem`, e.g. ``nsbc_LM1_0.80``.
    band_hz
        Band marked on the Fourier spectra: the band of the run's S_f, the
        config's ``[metrics] band_hz`` [Hz].

    Returns
    -------
    list of Path
        The PNG written.
    """
    n = np.asarray(result.time_s).size
    plant = result.plant
    mu = np.asarray(plant["friction_coeff"], dtype=float)
    fig = plt.figure(figsize=(13.0, 8.0), layout="constrained")
    grid = fig.add_gridspec(2, 3, height_ratios=(1.0, 1.0))
    _panel_time(fig.add_subplot(grid[0, :2]), result)
    _panel_fourier(fig.add_subplot(grid[0, 2]), result, band_hz)
    _panel_friction(fig.add_subplot(grid[1, 0]),
                    np.asarray(plant["sliding_disp"], dtype=float) * 1e3, mu,
                    "sliding displacement [mm]", "(c) friction vs displacement")
    _panel_friction(fig.add_subplot(grid[1, 1]), np.asarray(plant["sliding_vel"], dtype=float),
                    mu, "sliding velocity [m/s]", "(d) friction vs velocity")
    _panel_storeys(fig.add_subplot(grid[1, 2]), _as_2d(plant.get("storey_drift"), n),
                   _as_2d(plant.get("storey_shear"), n))
    fig.suptitle(f"{result.controller.upper()} with {result.model}, "
                 f"{100 * result.scale:.0f} % excitation")
    path = Path(out_dir) / f"{stem or run_stem(result)}.png"
    return [_save(fig, path)]


def _margin_label(result: StabilityResult) -> str:
    gm = "none" if result.gain_margin_db is None else f"{result.gain_margin_db:.1f} dB"
    pm = "none" if result.phase_margin_deg is None else f"{result.phase_margin_deg:.1f}°"
    return f"{result.model}: GM {gm}, PM {pm}, N = {result.encirclements}"


#: line styles of the models' Nyquist and |G_e/r| curves, in order (each model its own)
MODEL_STYLES = ("-", "--", "-.", (0, (5, 1, 1, 1, 1, 1)), (0, (8, 2)))
#: a curve this close to an earlier one (max |difference| / max |earlier|) lies on it
SAME_CURVE_RTOL = 0.01


def _model_style(i: int, n: int) -> dict:
    """Colour, dash and width of model ``i`` of ``n``: the first widest and lowest, so a
    later model on the same curve leaves it visible on both sides."""
    return {"color": f"C{i}", "ls": MODEL_STYLES[i % len(MODEL_STYLES)],
            "lw": 1.0 + 1.4 * (n - 1 - i) / max(1, n - 1), "zorder": 2 + i}


def _same_curve(results: Sequence[StabilityResult], i: int) -> str | None:
    """Name of the first earlier model whose OL curve lies on model ``i``'s, if any."""
    ol = np.asarray(results[i].open_loop)
    for earlier in results[:i]:
        other = np.asarray(earlier.open_loop)
        if other.shape != ol.shape:
            continue
        scale = float(np.max(np.abs(other), initial=0.0))
        if scale > 0 and float(np.max(np.abs(ol - other))) <= SAME_CURVE_RTOL * scale:
            return earlier.model
    return None


def plot_stability(results: Sequence[StabilityResult], out_path: str | Path) -> Path:
    """Figure 11: (a) Nyquist curves of OL (eq 19), (b) |G_e/r| (eq 18).

    Each model has its colour and line style; the first is drawn widest and
    below the others, so a model whose curve lies on an earlier one (within
    :data:`SAME_CURVE_RTOL`, said in its legend entry: e.g. eq28 on LM1) still
    shows both.  Solid, dashed ...: positive frequencies; the dotted curve of
    the same colour is its mirror image (negative frequencies), as the legend
    says.

    Parameters
    ----------
    results
        One :class:`~nsbc_rt.control.stability.StabilityResult` per model.
    out_path
        PNG to write (its folder is created if needed).

    Returns
    -------
    Path
        ``out_path``.
    """
    from matplotlib.lines import Line2D

    fig, (ax_n, ax_e) = plt.subplots(1, 2, figsize=(12.0, 5.5), layout="constrained")
    theta = np.linspace(0.0, 2 * math.pi, 361)
    ax_n.plot(np.cos(theta), np.sin(theta), color="0.6", lw=0.7, ls="--", label="|OL| = 1")
    extent = 1.5
    n = len(results)
    for i, result in enumerate(results):
        style = _model_style(i, n)
        ol = np.asarray(result.open_loop)
        same = _same_curve(results, i)
        label = _margin_label(result) + (f" (on {same}'s curve)" if same else "")
        ax_n.plot(ol.real, ol.imag, label=label, **style)
        ax_n.plot(ol.real, -ol.imag, color=style["color"], lw=0.6, ls=":",
                  zorder=style["zorder"])
        extent = max(extent, float(np.max(np.abs(ol), initial=0.0)))
        freq = np.asarray(result.freq_hz)
        shown = (freq >= ERROR_XLIM_HZ[0]) & (freq <= ERROR_XLIM_HZ[1])
        if not shown.any():
            shown[:] = True
        error = np.abs(np.asarray(result.error_tf))[shown]
        # log axis: an exact zero (model = plant) is left out, not clipped
        ax_e.loglog(freq[shown], np.where(error > 0, error, np.nan),
                    label=result.model + (f" (on {same})" if same else ""), **style)
    ax_n.plot([-1.0], [0.0], "k+", ms=10, mew=1.5, label="-1")
    if results:  # the dotted curves, explained once for every model
        ax_n.add_line(Line2D([], [], color="0.3", lw=0.6, ls=":",
                             label="dotted, same colour: negative frequencies (mirror)"))
    ax_n.set_aspect("equal", adjustable="box")
    lim = 1.05 * extent
    ax_n.set_xlim(-lim, lim)
    ax_n.set_ylim(-lim, lim)
    ax_n.axhline(0.0, color="0.8", lw=0.5)
    ax_n.axvline(0.0, color="0.8", lw=0.5)
    ax_n.set_xlabel("Re OL")
    ax_n.set_ylabel("Im OL")
    ax_n.set_title("(a) Nyquist curves of OL (eq 19)", loc="left")
    ax_n.legend(loc="lower left", fontsize="small")
    ax_n.grid(True, alpha=0.3)
    # zoom on the critical point
    inset = ax_n.inset_axes((0.1, 0.6, 0.36, 0.36))
    inset.plot(np.cos(theta), np.sin(theta), color="0.6", lw=0.7, ls="--")
    for i, result in enumerate(results):
        style = _model_style(i, n)
        ol = np.asarray(result.open_loop)
        inset.plot(ol.real, ol.imag, **style)
        inset.plot(ol.real, -ol.imag, color=style["color"], lw=0.6, ls=":",
                   zorder=style["zorder"])
    inset.plot([-1.0], [0.0], "k+", ms=8, mew=1.2)
    inset.set_xlim(-2.0, 1.0)
    inset.set_ylim(-1.5, 1.5)
    inset.set_aspect("equal")
    inset.tick_params(labelsize="x-small")
    inset.grid(True, alpha=0.3)
    if results:
        band = results[0].band_hz
        ax_e.axvspan(*band, color="tab:blue", alpha=0.06, lw=0, label="F$_\\sigma$ band")
    ax_e.set_xlabel("frequency [Hz]")
    ax_e.set_ylabel("|G$_{e/r}$| [-]")
    ax_e.set_title("(b) error transfer function $G_{e/r}$ (eq 18)", loc="left")
    ax_e.legend(fontsize="small")
    ax_e.grid(True, which="both", alpha=0.2)
    return _save(fig, Path(out_path))


#: colour of each kind of mark on a log's figure (see :func:`plot_log`)
MARK_COLORS = {"fault": "tab:red", "stop": "tab:blue", "end": "0.4"}


def _mark(ax, marks: Sequence[tuple[float, str, str]], *, labels: bool = True) -> None:
    """Vertical lines at the ``marks`` (time [s], label, kind), labelled at the top (on
    the side with more room); with labels, the legend moves to the upper left."""
    low, high = ax.get_xlim()
    for t, label, kind in marks:
        color = MARK_COLORS.get(kind, "0.4")
        ax.axvline(t, color=color, lw=1.1, ls="--" if kind == "end" else "-", zorder=5)
        if labels:
            right = t > 0.5 * (low + high)
            ax.annotate(label, xy=(t, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(-4 if right else 4, -4), textcoords="offset points",
                        ha="right" if right else "left", va="top", fontsize="small",
                        color=color, zorder=6,
                        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none",
                              "alpha": 0.85})
    ax.set_xlim(low, high)
    if labels and marks and ax.get_legend() is not None:
        ax.legend(loc="upper left", fontsize="small")


def plot_log(run: dict, out_dir: str | Path, *, band_hz: tuple[float, float],
             S_t: float | None, S_f: float | None, metric_samples: int | None = None,
             outcome: str | None = None, marks: Sequence[tuple[float, str, str]] = (),
             cover: str | None = None, alarm: bool = False) -> list[Path]:
    """Figures of a daemon run from its log (see :func:`nsbc_rt.service.mcap_read.read_run`).

    A log holds what the hard loop saw, not the specimen's states, so the
    figure has (a) table acceleration vs reference and (b) their Fourier
    spectra over the samples the metrics cover, (c) the drive and its parts
    u_r / u_sigma and (d) the nonlinear signal sigma (only while RUNNING: the
    controller computes it there) over the whole log.  The title names the
    outcome; panels (a), (c) and (d) mark the stop or the trip with a vertical
    line and its label.

    Parameters
    ----------
    run
        The run as :func:`~nsbc_rt.service.mcap_read.read_run` returns it.
    out_dir
        Folder of the PNG (created if needed).
    band_hz
        The S_f band, marked on the Fourier spectra [Hz].
    S_t, S_f
        The run's similarities (eq 25) [%], shown in panel (b); None: undefined.
        The report (:func:`~nsbc_rt.service.report.report_run`) computes them.
    metric_samples
        How many RUNNING samples, from the first, the metrics cover (panels
        (a) and (b) show those); None: all of them.
    outcome
        How the run ended (e.g. ``FAULT DIVERGENCE at sample 339 (t = 0.339 s)``),
        in the title.
    marks
        ``(time [s], label, kind)`` of the moments to mark; ``kind`` is
        ``fault``, ``stop`` or ``end`` (its colour, :data:`MARK_COLORS`).
    cover
        What the metrics cover (e.g. ``on the 340 samples that ran``), under
        panel (b)'s title.
    alarm
        The title is red (a FAULT).

    Returns
    -------
    list of Path
        The PNG written, ``run_<id>.png``.
    """
    from types import SimpleNamespace

    from nsbc_rt.rt.states import State

    running = run["state"] == State.RUNNING
    shown = np.flatnonzero(running)[:metric_samples]
    view = SimpleNamespace(time_s=run["time_s"][shown],
                           reference_accel=run["reference_accel"][shown],
                           table_accel=run["table_accel"][shown],
                           sample_rate_hz=float(run["sample_rate_hz"]), S_t=S_t, S_f=S_f)
    fig = plt.figure(figsize=(13, 8), layout="constrained")
    grid = fig.add_gridspec(2, 3)
    ax = fig.add_subplot(grid[0, :2])
    _panel_time(ax, view)
    _mark(ax, marks)
    ax = fig.add_subplot(grid[0, 2])
    if shown.size >= 2:
        _panel_fourier(ax, view, band_hz, title=f"(b) $S_t$ = {format_similarity(S_t)}, $S_f$ = "
                                                f"{format_similarity(S_f)}"
                                                + (f"\n{cover}" if cover else ""))
    else:
        ax.text(0.5, 0.5, "too few RUNNING samples", ha="center", va="center",
                transform=ax.transAxes)
        ax.set_title("(b) Fourier spectra", loc="left")
    ax = fig.add_subplot(grid[1, :2])
    for name, color in (("drive", "black"), ("u_r", "tab:blue"), ("u_sigma", "tab:orange")):
        ax.plot(run["time_s"], 1000 * run[name], lw=0.7, color=color, label=name)
    ax.legend(loc="upper right", fontsize="small")
    _mark(ax, marks)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("drive [mm]")
    ax.set_title("(c) drive and its parts", loc="left")
    ax.grid(True, alpha=0.3)
    ax = fig.add_subplot(grid[1, 2])
    ax.plot(run["time_s"], np.where(running, run["sigma"], np.nan), lw=0.6,
            color="tab:purple")
    _mark(ax, marks, labels=False)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("sigma [m/s$^2$]")
    ax.set_title("(d) nonlinear signal (while RUNNING)", loc="left")
    ax.grid(True, alpha=0.3)
    manifest = run.get("manifest") or {}
    title = (f"run {run['run_id']}: {str(manifest.get('controller', '')).upper()} with "
             f"{(manifest.get('model') or {}).get('name', '?')}")
    fig.suptitle(title + (f": {outcome}" if outcome else ""),
                 color="tab:red" if alarm else "black")
    return [_save(fig, Path(out_dir) / f"run_{int(run['run_id']):06d}.png")]


def plot_sweep_margins(sweep, out_path: str | Path) -> Path:
    """Gain and phase margins of a ``stability --sweep`` against the table-scale factor.

    ``sweep`` is a :class:`~nsbc_rt.control.sweep.SweepResult`; the minimums are
    dashed, the recommended factor marked.  Returns ``out_path``.
    """
    factors = np.array([p.factor for p in sweep.points])

    def values(attr: str) -> np.ndarray:
        out = [getattr(p.result, attr) for p in sweep.points]
        return np.array([np.nan if v is None else v for v in out], dtype=float)

    fig, (ax_g, ax_p) = plt.subplots(2, 1, figsize=(7.0, 6.0), sharex=True,
                                     layout="constrained")
    for ax, attr, minimum, unit in ((ax_g, "gain_margin_db", sweep.min_gain_margin_db, "dB"),
                                    (ax_p, "phase_margin_deg", sweep.min_phase_margin_deg,
                                     "deg")):
        ax.plot(factors, values(attr), "o-", ms=3, lw=1.0, color="tab:blue")
        ax.axhline(minimum, color="tab:red", ls="--", lw=1.0, label=f"minimum {minimum:g} {unit}")
        best = sweep.recommended
        if best is not None:
            ax.axvline(best.factor, color="tab:green", lw=1.0,
                       label=f"recommended x{best.factor:g}")
        ax.set_ylabel(f"{attr.split('_')[0]} margin [{unit}]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small")
    ax_p.set_xlabel("factor on the table's c0 and k0 [-]")
    ax_g.set_title(f"{sweep.model} against {sweep.plant} (no crossing: not drawn)", loc="left",
                   fontsize="medium")
    return _save(fig, Path(out_path))
