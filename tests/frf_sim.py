"""Test support: an H1 FRF of the simulated table from a band-limited noise test.

A stand-in for ``nsbc-rt identify`` (issue 6 item 1, built elsewhere) so the
sweep and pre-flight tests and the reproduction study have an FRF file:
open-loop band-limited random drive (4th-order Butterworth band 0.1-50 Hz,
rms ``amplitude_mm``), H1 = P_uy / P_uu of table displacement over drive with
Welch averaging (scipy.signal.csd / welch), coherence from scipy.signal.coherence.

Run as a script::

    python tests/frf_sim.py --config configs/paper-experiment.toml --amplitude-mm 2 \
        --out runs/frf-2mm.npz
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import signal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.sim.backend import SimPlantDriver  # noqa: E402
from nsbc_rt.config import Config, load_config  # noqa: E402
from nsbc_rt.control.sweep import write_frf  # noqa: E402


def simulated_frf(config: Config, amplitude_mm: float, seconds: float = 160.0,
                  seed: int = 11, band_hz: tuple[float, float] = (0.1, 50.0),
                  nperseg: int = 8192) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(freq [Hz], H = y0/u, coherence) inside ``band_hz`` from an open-loop noise test."""
    fs = config.sample_rate_hz
    n = int(seconds * fs)
    rng = np.random.default_rng(seed)
    sos = signal.butter(4, band_hz, "bandpass", fs=fs, output="sos")
    drive = signal.sosfilt(sos, rng.standard_normal(n))
    drive *= 1e-3 * amplitude_mm / np.std(drive)
    with SimPlantDriver(system=config.system, plant=config.plant, sample_rate_hz=fs,
                        record_samples=n) as driver:
        for u in drive:
            driver.read()
            driver.write(float(u))
        recording = driver.recording()
    u, y = recording["drive"], recording["table_disp"]      # u[k] and y(kT), as recorded
    freq, p_uu = signal.welch(u, fs, nperseg=nperseg)
    _, p_uy = signal.csd(u, y, fs, nperseg=nperseg)
    _, coherence = signal.coherence(u, y, fs, nperseg=nperseg)
    keep = (freq >= band_hz[0]) & (freq <= band_hz[1])
    # H1 = P_uy / P_uu (scipy's csd(x, y) estimates E[conj(X) Y])
    h1 = p_uy[keep] / p_uu[keep]
    return freq[keep], h1, coherence[keep]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--amplitude-mm", type=float, required=True)
    parser.add_argument("--seconds", type=float, default=160.0)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    config = load_config(args.config)
    freq, h1, coherence = simulated_frf(config, args.amplitude_mm, args.seconds, args.seed)
    path = write_frf(args.out, freq, h1, coherence, args.amplitude_mm, config.sample_rate_hz)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
