"""Measured vs fitted FRF as a PNG, like the paper's Figure 13 (design time).

Where the coherence gamma^2 is below ``min_coherence`` (default: the
identification summary's :data:`~nsbc_rt.sysid.identify.GOOD_COHERENCE`, 0.9)
the H1 estimate is noise, and its phase, unwrapped through those bins, walks
off by whole turns (to -1200 deg near 50 Hz on the experiment table).  So
the measured phase is unwrapped over the coherent bins only (each coherent
bin takes the branch nearest its coherent predecessor, the first one's branch
nearest the first fit's phase), the incoherent bins are drawn as grey dots
on the branch nearest the coherent curve, and the phase axis spans the
coherent band's measured and fitted phase.  The magnitude is drawn the same
way (dark where coherent, light grey elsewhere); the coherence panel marks
the threshold.  The legends say so.

matplotlib with the Agg backend: files only, never shown.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display, ever: files only

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nsbc_rt.control.frf import Frf  # noqa: E402
from nsbc_rt.sysid.identify import GOOD_COHERENCE  # noqa: E402

DPI = 120
#: margin of the phase axis beyond the coherent band's phases, of their range [-]
PHASE_MARGIN = 0.08


def coherent_phase_deg(frf: Frf, min_coherence: float = GOOD_COHERENCE,
                       reference_deg: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The measured phase [deg], unwrapped over the coherent bins only.

    Parameters
    ----------
    frf
        The measurement.
    min_coherence
        Bins with ``coherence >= min_coherence`` are coherent.
    reference_deg
        Optional phase [deg] at ``frf.freq_hz`` (a fit's, unwrapped): the
        first coherent bin takes the branch nearest it; without one, its
        principal value (-180 to 180 deg).

    Returns
    -------
    phase_deg, coherent
        The phase of every bin: coherent bins unwrapped along the coherent
        bins; incoherent ones on the branch (k x 360 deg) nearest the coherent
        curve interpolated at their frequency.  ``coherent`` is the mask.  With
        no coherent bin: the principal values, and an all-False mask.
    """
    wrapped = np.degrees(np.angle(frf.response))
    coherent = np.asarray(frf.coherence) >= min_coherence
    if not np.any(coherent):
        return wrapped, coherent
    f = frf.freq_hz
    good = np.degrees(np.unwrap(np.radians(wrapped[coherent])))
    if reference_deg is not None:
        first = int(np.flatnonzero(coherent)[0])
        good += 360.0 * np.round((reference_deg[first] - good[0]) / 360.0)
    phase = np.empty_like(wrapped)
    phase[coherent] = good
    guide = np.interp(f[~coherent], f[coherent], good)
    phase[~coherent] = wrapped[~coherent] + 360.0 * np.round(
        (guide - wrapped[~coherent]) / 360.0)
    return phase, coherent


def phase_limits_deg(phase_deg: np.ndarray, coherent: np.ndarray, freq_hz: np.ndarray,
                     fits_deg: list[np.ndarray]) -> tuple[float, float] | None:
    """The phase axis [deg]: the coherent band's measured and fitted phases, plus a margin.

    The coherent band runs from the first to the last coherent bin; the fits
    count only there.  None (matplotlib's own limits) with no coherent bin.
    """
    if not np.any(coherent):
        return None
    index = np.flatnonzero(coherent)
    band = (freq_hz >= freq_hz[index[0]]) & (freq_hz <= freq_hz[index[-1]])
    values = [phase_deg[coherent]] + [fit[band] for fit in fits_deg]
    low = float(min(np.min(v) for v in values))
    high = float(max(np.max(v) for v in values))
    margin = max(PHASE_MARGIN * (high - low), 10.0)
    return low - margin, high + margin


def plot_frf(frf: Frf, fits: dict[str, np.ndarray], out_path: str | Path,
             title: str = "", min_coherence: float = GOOD_COHERENCE) -> Path:
    """Write :func:`frf_figure` to the PNG ``out_path``; return the path."""
    out_path = Path(out_path)
    fig = frf_figure(frf, fits, title, min_coherence)
    try:
        fig.savefig(out_path, dpi=DPI)
    finally:
        plt.close(fig)
    return out_path


def frf_figure(frf: Frf, fits: dict[str, np.ndarray], title: str = "",
               min_coherence: float = GOOD_COHERENCE):
    """Magnitude, phase and coherence of ``frf`` with each fitted response of ``fits``.

    Parameters
    ----------
    frf
        The measurement.
    fits
        Label -> model response at ``frf.freq_hz`` (same sampling as the data).
    title
        Title (default: the drive amplitude).
    min_coherence
        Coherence gamma^2 [-] below which a bin is drawn grey and left out of
        the phase axis (module docstring).

    Returns
    -------
    matplotlib.figure.Figure
        Three axes: magnitude, phase, coherence; the caller saves and closes it.
    """
    fig, (ax_mag, ax_phase, ax_coh) = plt.subplots(
        3, 1, figsize=(7.5, 8.5), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1]})
    f = frf.freq_hz
    fits_deg = [np.degrees(np.unwrap(np.angle(response))) for response in fits.values()]
    phase, coherent = coherent_phase_deg(frf, min_coherence,
                                         fits_deg[0] if fits_deg else None)
    magnitude = np.abs(frf.response)
    threshold = f"gamma^2 >= {min_coherence:g}"
    ax_mag.loglog(f, magnitude, color="0.8", lw=0.8, label=f"measured, gamma^2 < "
                  f"{min_coherence:g} (noise)")
    ax_mag.loglog(f, np.where(coherent, magnitude, np.nan), color="0.2", lw=1.2,
                  label=f"measured (H1), {threshold}")
    ax_phase.semilogx(f[~coherent], phase[~coherent], ".", color="0.75", ms=2.5,
                      label=f"gamma^2 < {min_coherence:g} (noise; the axis leaves it out)")
    ax_phase.semilogx(f, np.where(coherent, phase, np.nan), color="0.2", lw=1.2,
                      label=f"measured, unwrapped over the bins with {threshold}")
    styles = ["tab:red", "tab:blue", "tab:green", "tab:orange"]
    for (label, response), phase_fit, color in zip(fits.items(), fits_deg, styles,
                                                   strict=False):
        ax_mag.loglog(f, np.abs(response), color=color, lw=1.0, ls="--", label=label)
        ax_phase.semilogx(f, phase_fit, color=color, lw=1.0, ls="--")
    limits = phase_limits_deg(phase, coherent, f, fits_deg)
    if limits is not None:
        ax_phase.set_ylim(*limits)
    ax_coh.semilogx(f, frf.coherence, color="0.3", lw=1.0)
    ax_coh.axhline(min_coherence, color="tab:red", lw=0.8, ls=":",
                   label=f"gamma^2 = {min_coherence:g}")
    ax_mag.set_ylabel("|G0d| [m/m]")
    ax_phase.set_ylabel("phase [deg]")
    ax_coh.set_ylabel("coherence [-]")
    ax_coh.set_ylim(0, 1.05)
    ax_coh.set_xlabel("frequency [Hz]")
    ax_mag.legend(loc="lower left", fontsize=8)
    ax_phase.legend(loc="lower left", fontsize=7)
    ax_coh.legend(loc="lower left", fontsize=7)
    for ax in (ax_mag, ax_phase, ax_coh):
        ax.grid(True, which="both", lw=0.3)
    ax_mag.set_title(title or f"table displacement / drive, {frf.amplitude_mm:g} mm drive")
    fig.tight_layout()
    return fig
