"""``nsbc-rt record inspect`` and ``nsbc-rt record convert`` (design time).

:func:`inspect_record` summarises a record: format, channel, dt, npts, PGA (as
read), PGV and PGD of the reference the table would play (the ``[reference]``
preprocessing at the loop rate, at scale 1), Arias intensity, D5-95,
metadata, the window it judged (:mod:`nsbc_rt.records.window`: its source, the
share of the Arias intensity it keeps, whether it keeps the PGA, a warning
when it leaves out the PGA or more than 5 % of the Arias intensity), and the
capability check at a scale (:mod:`nsbc_rt.records.capability`) of that
window and of the record's strong-motion window.  :func:`plot_record` draws
acceleration, velocity and displacement on one record-time axis with the
window marked, the Fourier amplitude and the 5 %-damped response spectrum.
:func:`convert_record` writes a record as plain CSV (which the ``text`` reader
reads back) or NPZ, at a given rate.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal

from nsbc_rt.config import GRAVITY_MPS2, ReferenceConfig
from nsbc_rt.errors import RecordError
from nsbc_rt.records import Record
from nsbc_rt.records.capability import check_reference, table_limits
from nsbc_rt.records.intensity import (
    DEFAULT_DAMPING,
    DEFAULT_PERIODS_S,
    arias_intensity,
    peak,
    response_spectrum,
    significant_duration,
)
from nsbc_rt.records.prepare import (
    RESAMPLE_WINDOW,
    PreparedReference,
    prepare_reference,
    resample_ratio,
)
from nsbc_rt.records.textio import canonical_units
from nsbc_rt.records.window import check_window, format_window, strong_motion_window


def inspect_record(record: Record, config, scale: float = 1.0,
                   reference_config: ReferenceConfig | None = None,
                   window_source: str | None = None) -> dict[str, Any]:
    """Summary of a record for ``record inspect --json`` (keys in the module docstring).

    Parameters
    ----------
    record
        The record as read.
    config
        Loaded config: loop rate, ``[reference]`` and table limits.
    scale
        Scale of the capability checks.
    reference_config
        Preprocessing (default: the config's ``[reference]``).
    window_source
        Where the window came from, for the messages (default: ``[reference]
        window_s of`` the config file).

    Returns
    -------
    dict
        Besides the record's figures: ``window`` (:meth:`WindowCheck.to_dict`
        of the window judged), ``window_warning`` (its warning or None),
        ``capability`` (that window at ``scale``) and ``strong_motion``
        (``window_s``, ``arias_fraction`` and ``capability`` of
        :func:`~nsbc_rt.records.window.strong_motion_window`).
    """
    ref_config = config.reference if reference_config is None else reference_config
    source = window_source or f"[reference] window_s of {config.path}"
    accel = record.accel_mps2
    pga = peak(accel, record.dt_s)
    d595, t5, t95 = significant_duration(accel, record.dt_s)
    unit_ref = prepare_reference(record, config.sample_rate_hz, 1.0, ref_config)
    at_scale = unit_ref if scale == 1.0 else prepare_reference(
        record, config.sample_rate_hz, scale, ref_config)
    pgv = peak(unit_ref.vel_mps, 1.0 / unit_ref.sample_rate_hz)
    pgd = peak(unit_ref.disp_m, 1.0 / unit_ref.sample_rate_hz)
    offset = unit_ref.metadata["record_time_at_start_s"]
    limits = table_limits(config)
    capability = check_reference(at_scale, limits)
    window = check_window(record, ref_config.window_s, source)
    strong_s = strong_motion_window(record, ref_config.taper_s)
    strong = check_window(record, strong_s, "the record's strong motion")
    strong_ref = prepare_reference(record, config.sample_rate_hz, scale,
                                   dataclasses.replace(ref_config, window_s=strong_s))
    meta = {k: v for k, v in record.metadata.items() if k not in ("header_lines",
                                                                  "int_header", "real_header")}
    return {
        "path": record.metadata.get("path"),
        "format": record.metadata.get("format"),
        "channel": record.metadata.get("channel"),
        "channels": record.metadata.get("channels"),
        "component": record.metadata.get("component"),
        "station": record.metadata.get("station"),
        "event": record.metadata.get("event"),
        "units_in_file": record.metadata.get("units_in_file"),
        "npts": record.npts,
        "dt_s": record.dt_s,
        "duration_s": record.duration_s,
        "pga_mps2": abs(pga.value),
        "pga_signed_mps2": pga.value,
        "pga_g": abs(pga.value) / GRAVITY_MPS2,
        "pga_time_s": pga.time_s,
        "pgv_mps": abs(pgv.value),
        "pgv_time_s": pgv.time_s + offset,
        "pgd_m": abs(pgd.value),
        "pgd_time_s": pgd.time_s + offset,
        "pgv_pgd_of": (f"the prepared reference ([reference] of {config.path}, window "
                       f"{format_window(*ref_config.window_s)}, "
                       f"{config.sample_rate_hz:g} Hz, scale 1)"),
        "arias_mps": arias_intensity(accel, record.dt_s),
        "d5_95_s": d595,
        "t5_s": t5,
        "t95_s": t95,
        "reference": {"window_s": list(ref_config.window_s), "samples": unit_ref.n_samples,
                      "steps": [s["step"] for s in unit_ref.metadata["steps"]]},
        "window": window.to_dict(),
        "window_warning": window.warning,
        "capability": capability.to_dict(),
        "strong_motion": {"window_s": list(strong_s), "source": strong.source,
                          "arias_fraction": strong.arias_fraction,
                          "contains_pga": strong.contains_pga,
                          "capability": check_reference(strong_ref, limits).to_dict()},
        "metadata": _jsonable(meta),
    }


def format_inspection(summary: dict[str, Any]) -> str:
    """Human-readable text of :func:`inspect_record`'s summary.

    The table line names the window it judged.  When that window leaves out the
    PGA or more than 5 % of the Arias intensity, a ``warning:`` line says so and
    a second table line gives the strong-motion window's capability with the
    ``--window`` that selects it.
    """
    cap = summary["capability"]
    window = summary["window"]
    here = format_window(window["start_s"], window["end_s"])
    lines = [
        f"{summary['path']}: {summary['format']}, channel {summary['channel']} of "
        f"{', '.join(map(str, summary['channels'] or []))}",
        f"  station {summary['station']}, event {summary['event']}, units in file "
        f"{summary['units_in_file']}",
        f"  npts {summary['npts']}, dt {summary['dt_s']:g} s, duration {summary['duration_s']:g} s",
        f"  PGA {summary['pga_mps2']:.4g} m/s^2 ({summary['pga_g']:.4g} g) at "
        f"{summary['pga_time_s']:.3f} s",
        f"  Arias {summary['arias_mps']:.4g} m/s, D5-95 {summary['d5_95_s']:.2f} s "
        f"({summary['t5_s']:.2f}-{summary['t95_s']:.2f} s)",
        f"  window {here} ({window['source']}): {100 * window['arias_fraction']:.1f} % of the "
        f"Arias intensity, PGA {'inside' if window['contains_pga'] else 'outside'}",
        f"  PGV {summary['pgv_mps']:.4g} m/s, PGD {summary['pgd_m']:.4g} m (prepared reference, "
        f"window {here}, scale 1)",
        f"  table, window {here}: {'FITS' if cap['fits'] else 'DOES NOT FIT'}: "
        f"{cap['message']}",
    ]
    if summary["window_warning"]:
        strong = summary["strong_motion"]
        start, end = strong["window_s"]
        scap = strong["capability"]
        lines.insert(-2, f"  warning: {summary['window_warning']}")
        lines.append(f"  table, strong motion {format_window(start, end)} (--window "
                     f"{start:g},{end:g}; {100 * strong['arias_fraction']:.1f} % of the Arias "
                     f"intensity): {'FITS' if scap['fits'] else 'DOES NOT FIT'}: "
                     f"{scap['message']}")
    return "\n".join(lines)


def plot_record(record: Record, reference: PreparedReference, path: str | Path) -> Path:
    """Write :func:`record_figure` to the PNG ``path`` (its folder made if needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = record_figure(record, reference)  # selects the Agg backend
    import matplotlib.pyplot as plt

    try:
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)
    return path


def record_figure(record: Record, reference: PreparedReference):
    """Figure of the record and the reference prepared from it (through its window).

    Five panels.  Acceleration (as read and prepared), velocity and
    displacement (prepared) share one record-time axis spanning the whole
    record and the reference, with the window of the reference's ``window``
    step shaded and the PGA marked (dotted); then the Fourier amplitude and the
    5 %-damped PSA of the whole record as read and of the prepared reference.
    Every panel has its x label.  matplotlib's Agg backend: the caller saves and
    closes it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from nsbc_rt.metrics import fourier_amplitude

    t_ref = reference.time_s() + reference.metadata["record_time_at_start_s"]
    step = next(s for s in reference.metadata["steps"] if s["step"] == "window")
    start_s = float(step["start_s"])
    end_s = record.duration_s if step["end_s"] is None else min(float(step["end_s"]),
                                                                record.duration_s)
    pga = peak(record.accel_mps2, record.dt_s)
    fig, axes = plt.subplots(5, 1, figsize=(9, 13), constrained_layout=True)
    time_axes = axes[:3]
    for ax in time_axes[1:]:
        ax.sharex(time_axes[0])
    time_axes[0].set_xlim(min(0.0, float(t_ref[0])), max(record.duration_s, float(t_ref[-1])))
    for ax in time_axes:
        ax.axvspan(start_s, end_s, color="tab:green", alpha=0.08, lw=0)
        ax.axvline(pga.time_s, color="tab:red", lw=0.8, ls=":")
        ax.set_xlabel("record time [s]")
    axes[0].plot(record.time_s(), record.accel_mps2, lw=0.6, label="as read (whole record)")
    axes[0].plot(t_ref, reference.accel_mps2, lw=0.6,
                 label=f"prepared (scale {reference.scale:g})")
    handles, _ = axes[0].get_legend_handles_labels()
    handles += [Patch(color="tab:green", alpha=0.2,
                      label=f"window {format_window(start_s, end_s)}"),
                Line2D([], [], color="tab:red", lw=0.8, ls=":",
                       label=f"PGA {abs(pga.value):.3g} m/s^2 at {pga.time_s:.2f} s")]
    axes[0].set_ylabel("accel [m/s^2]")
    axes[0].legend(handles=handles, loc="upper right", fontsize=8)
    axes[1].plot(t_ref, reference.vel_mps, lw=0.8, color="tab:orange")
    axes[1].set_ylabel("velocity [m/s] (prepared)")
    axes[2].plot(t_ref, reference.disp_m, lw=0.8, color="tab:orange")
    axes[2].set_ylabel("displacement [m] (prepared)")
    ref_dt = 1.0 / reference.sample_rate_hz
    freqs, amplitude = fourier_amplitude(record.accel_mps2, 1.0 / record.dt_s)
    axes[3].loglog(freqs[1:], amplitude[1:], lw=0.6, label="as read (whole record)")
    freqs, amplitude = fourier_amplitude(reference.accel_mps2, reference.sample_rate_hz)
    keep = freqs <= 0.5 / record.dt_s
    axes[3].loglog(freqs[1:][keep[1:]], amplitude[1:][keep[1:]], lw=0.6,
                   label=f"prepared (window, scale {reference.scale:g})")
    axes[3].set_xlim(0.05, 0.5 / record.dt_s)
    axes[3].set_xlabel("frequency [Hz]")
    axes[3].set_ylabel("Fourier amplitude [m/s]")
    axes[3].legend(loc="lower left", fontsize=8)
    axes[4].semilogx(DEFAULT_PERIODS_S, response_spectrum(record.accel_mps2, record.dt_s),
                     label="as read (whole record)")
    axes[4].semilogx(DEFAULT_PERIODS_S, response_spectrum(reference.accel_mps2, ref_dt),
                     label=f"prepared (window, scale {reference.scale:g})")
    axes[4].set_xlabel("period [s]")
    axes[4].set_ylabel(f"PSA ({100 * DEFAULT_DAMPING:g} %) [m/s^2]")
    axes[4].legend(loc="upper right", fontsize=8)
    title = (f"{Path(str(record.metadata.get('path'))).name} channel "
             f"{record.metadata.get('channel')}")
    fig.suptitle(title)
    return fig


def convert_record(record: Record, out: str | Path, *, rate_hz: float | None = None,
                   config=None, scale: float = 1.0, prepared: bool = False) -> dict[str, Any]:
    """Write ``record`` as CSV (``.csv``/``.txt``) or NPZ (``.npz``).

    Parameters
    ----------
    record
        The record as read.
    out
        Output file; its suffix chooses the format.
    rate_hz
        Output rate [Hz]; ``None``: the record's own (or, with ``prepared``,
        the config's loop rate).
    config
        Loaded config (needed for ``prepared``).
    scale
        Scale factor of ``prepared`` output.
    prepared
        Write the prepared reference (time, accel, vel, disp: the config's
        ``[reference]`` steps, at rest at both ends) instead of the record as
        read (time, accel; only resampled, polyphase, if ``rate_hz`` differs).

    Returns
    -------
    dict
        ``path``, ``rate_hz``, ``samples``, ``columns``.
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".csv", ".txt", ".npz"):
        raise RecordError(f"output must end in .csv, .txt or .npz, not {out.suffix!r}",
                          file=str(out))
    if prepared:
        if config is None:
            raise RecordError("prepared output needs a config", file=str(out))
        rate = float(rate_hz or config.sample_rate_hz)
        ref = prepare_reference(record, rate, scale, config.reference)
        time = ref.time_s() + ref.metadata["record_time_at_start_s"]
        columns = {"time_s": time, "accel_mps2": ref.accel_mps2, "vel_mps": ref.vel_mps,
                   "disp_m": ref.disp_m}
        steps = ref.metadata["steps"]
    else:
        rate = float(rate_hz or 1.0 / record.dt_s)
        accel = record.accel_mps2 * scale
        up, down = resample_ratio(record.dt_s, rate, str(record.metadata.get("path")))
        if up != down:  # the same polyphase resampler as prepare_reference
            accel = signal.resample_poly(accel, up, down, window=RESAMPLE_WINDOW)
            steps = [dict(step="resample", up=up, down=down, window=RESAMPLE_WINDOW)]
        else:
            steps = []
        columns = {"time_s": np.arange(accel.size) / rate, "accel_mps2": accel}
    meta = {"source": record.metadata.get("path"), "format": record.metadata.get("format"),
            "channel": record.metadata.get("channel"), "station": record.metadata.get("station"),
            "event": record.metadata.get("event"), "scale": scale, "prepared": prepared,
            "rate_hz": rate, "steps": steps}
    samples = int(columns["time_s"].size)
    try:
        if suffix == ".npz":
            np.savez(out, **columns, metadata=np.array(json.dumps(_jsonable(meta))))
        else:
            header = [f"# nsbc-rt record convert of {meta['source']} (channel "
                      f"{meta['channel']}, format {meta['format']})",
                      f"# station {meta['station']}, event {meta['event']}",
                      f"# scale {scale:g}, prepared {str(prepared).lower()}",
                      f"# dt = {1.0 / rate!r} s",
                      "# units = m/s2",
                      ",".join(columns)]
            table = np.column_stack(list(columns.values()))
            np.savetxt(out, table, delimiter=",", fmt="%.10g", header="\n".join(header),
                       comments="")
    except OSError as exc:
        raise RecordError(f"cannot write: {exc.strerror or exc}", file=str(out)) from exc
    return {"path": str(out), "rate_hz": rate, "samples": samples, "columns": list(columns)}


def _jsonable(value: Any) -> Any:
    """Metadata as JSON-safe values (tuples to lists, NaN to None, numpy to Python)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if dataclasses.is_dataclass(value):
        return _jsonable(dataclasses.asdict(value))
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def units_option(text: str) -> str:
    """Validate a ``--units`` value (g, gal, m/s2 and spellings); RecordError otherwise."""
    if canonical_units(text) is None:
        raise RecordError(f"--units must be g, gal or m/s2, not {text!r}")
    return text
