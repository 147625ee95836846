"""Measured vs fitted FRF as a PNG, like the paper's Figure 13 (design time).

matplotlib with the Agg backend: files only, never shown.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display, ever: files only

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from nsbc_rt.control.frf import Frf  # noqa: E402

DPI = 120


def plot_frf(frf: Frf, fits: dict[str, np.ndarray], out_path: str | Path,
             title: str = "") -> Path:
    """Magnitude, phase and coherence of ``frf`` with each fitted response of ``fits``.

    Parameters
    ----------
    frf
        The measurement.
    fits
        Label -> model response at ``frf.freq_hz`` (same sampling as the data).
    out_path
        PNG to write.
    """
    out_path = Path(out_path)
    fig, (ax_mag, ax_phase, ax_coh) = plt.subplots(
        3, 1, figsize=(7.5, 8.0), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1]})
    f = frf.freq_hz
    ax_mag.loglog(f, np.abs(frf.response), color="0.3", lw=1.2, label="measured (H1)")
    ax_phase.semilogx(f, np.degrees(np.unwrap(np.angle(frf.response))), color="0.3", lw=1.2)
    styles = ["tab:red", "tab:blue", "tab:green", "tab:orange"]
    for (label, response), color in zip(fits.items(), styles, strict=False):
        ax_mag.loglog(f, np.abs(response), color=color, lw=1.0, ls="--", label=label)
        ax_phase.semilogx(f, np.degrees(np.unwrap(np.angle(response))), color=color, lw=1.0,
                          ls="--")
    ax_coh.semilogx(f, frf.coherence, color="0.3", lw=1.0)
    ax_mag.set_ylabel("|G0d| [m/m]")
    ax_phase.set_ylabel("phase [deg]")
    ax_coh.set_ylabel("coherence [-]")
    ax_coh.set_ylim(0, 1.05)
    ax_coh.set_xlabel("frequency [Hz]")
    ax_mag.legend(loc="lower left", fontsize=8)
    for ax in (ax_mag, ax_phase, ax_coh):
        ax.grid(True, which="both", lw=0.3)
    ax_mag.set_title(title or f"table displacement / drive, {frf.amplitude_mm:g} mm drive")
    fig.tight_layout()
    fig.savefig(out_path, dpi=DPI)
    plt.close(fig)
    return out_path
