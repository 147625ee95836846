"""``nsbc-rt record inspect`` and ``nsbc-rt record convert`` (design time).

:func:`inspect_record` summarises a record: format, channel, dt, npts, PGA (as
read), PGV and PGD of the reference the table would play (the config's
``[reference]`` preprocessing at the loop rate, at scale 1), Arias intensity,
D5-95, metadata, and the capability check at a scale
(:mod:`nsbc_rt.records.capability`).  :func:`plot_record` draws acceleration,
velocity, displacement, the Fourier amplitude and the 5 %-damped response
spectrum.  :func:`convert_record` writes a record as plain CSV (which the
``text`` reader reads back) or NPZ, at a given rate.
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


def inspect_record(record: Record, config, scale: float = 1.0,
                   reference_config: ReferenceConfig | None = None) -> dict[str, Any]:
    """Summary of a record for ``record inspect --json`` (keys in the module docstring).

    Parameters
    ----------
    record
        The record as read.
    config
        Loaded config: loop rate, ``[reference]`` and table limits.
    scale
        Scale of the capability check.
    reference_config
        Preprocessing (default: the config's ``[reference]``).
    """
    ref_config = config.reference if reference_config is None else reference_config
    accel = record.accel_mps2
    pga = peak(accel, record.dt_s)
    d595, t5, t95 = significant_duration(accel, record.dt_s)
    unit_ref = prepare_reference(record, config.sample_rate_hz, 1.0, ref_config)
    at_scale = unit_ref if scale == 1.0 else prepare_reference(
        record, config.sample_rate_hz, scale, ref_config)
    pgv = peak(unit_ref.vel_mps, 1.0 / unit_ref.sample_rate_hz)
    pgd = peak(unit_ref.disp_m, 1.0 / unit_ref.sample_rate_hz)
    offset = unit_ref.metadata["record_time_at_start_s"]
    capability = check_reference(at_scale, table_limits(config))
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
        "pgv_pgd_of": (f"the prepared reference ([reference] of {config.path}, "
                       f"{config.sample_rate_hz:g} Hz, scale 1)"),
        "arias_mps": arias_intensity(accel, record.dt_s),
        "d5_95_s": d595,
        "t5_s": t5,
        "t95_s": t95,
        "reference": {"window_s": list(ref_config.window_s), "samples": unit_ref.n_samples,
                      "steps": [s["step"] for s in unit_ref.metadata["steps"]]},
        "capability": capability.to_dict(),
        "metadata": _jsonable(meta),
    }


def format_inspection(summary: dict[str, Any]) -> str:
    """Human-readable text of :func:`inspect_record`'s summary."""
    cap = summary["capability"]
    lines = [
        f"{summary['path']}: {summary['format']}, channel {summary['channel']} of "
        f"{', '.join(map(str, summary['channels'] or []))}",
        f"  station {summary['station']}, event {summary['event']}, units in file "
        f"{summary['units_in_file']}",
        f"  npts {summary['npts']}, dt {summary['dt_s']:g} s, duration {summary['duration_s']:g} s",
        f"  PGA {summary['pga_mps2']:.4g} m/s^2 ({summary['pga_g']:.4g} g) at "
        f"{summary['pga_time_s']:.3f} s",
        f"  PGV {summary['pgv_mps']:.4g} m/s, PGD {summary['pgd_m']:.4g} m (prepared reference, "
        f"window {summary['reference']['window_s']})",
        f"  Arias {summary['arias_mps']:.4g} m/s, D5-95 {summary['d5_95_s']:.2f} s "
        f"({summary['t5_s']:.2f}-{summary['t95_s']:.2f} s)",
        f"  table: {'FITS' if cap['fits'] else 'DOES NOT FIT'}: {cap['message']}",
    ]
    return "\n".join(lines)


def plot_record(record: Record, reference: PreparedReference, path: str | Path) -> Path:
    """PNG of acceleration (as read and prepared), velocity, displacement, Fourier and PSA."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nsbc_rt.metrics import fourier_amplitude

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t_ref = reference.time_s() + reference.metadata["record_time_at_start_s"]
    fig, axes = plt.subplots(5, 1, figsize=(9, 12), constrained_layout=True)
    axes[0].plot(record.time_s(), record.accel_mps2, lw=0.6, label="as read")
    axes[0].plot(t_ref, reference.accel_mps2, lw=0.6, label="prepared")
    axes[0].set_ylabel("accel [m/s^2]")
    axes[0].legend(loc="upper right")
    axes[1].plot(t_ref, reference.vel_mps, lw=0.8)
    axes[1].set_ylabel("velocity [m/s]")
    axes[2].plot(t_ref, reference.disp_m, lw=0.8)
    axes[2].set_ylabel("displacement [m]")
    axes[2].set_xlabel("record time [s]")
    freqs, amplitude = fourier_amplitude(record.accel_mps2, 1.0 / record.dt_s)
    axes[3].loglog(freqs[1:], amplitude[1:], lw=0.6)
    axes[3].set_xlim(0.05, 0.5 / record.dt_s)
    axes[3].set_xlabel("frequency [Hz]")
    axes[3].set_ylabel("Fourier amplitude [m/s]")
    psa = response_spectrum(record.accel_mps2, record.dt_s)
    axes[4].semilogx(DEFAULT_PERIODS_S, psa)
    axes[4].set_xlabel("period [s]")
    axes[4].set_ylabel(f"PSA ({100 * DEFAULT_DAMPING:g} %) [m/s^2]")
    title = (f"{Path(str(record.metadata.get('path'))).name} channel "
             f"{record.metadata.get('channel')}")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
