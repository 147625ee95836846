"""``[preflight]``: the stability margins a linear model must have before NSBC is armed.

Read by ``nsbc-rt stability --sweep`` and by the daemon's arm command
(:mod:`nsbc_rt.control.sweep`).  Not real-time: validated once into a frozen
dataclass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from nsbc_rt.config.section import Section

#: plants the margins can be computed against
PREFLIGHT_PLANTS = ("bare_table", "frf")
#: the largest factor on c0 and k0 a sweep may try [-]
MAX_SWEEP_SCALE = 100.0


@dataclass(frozen=True)
class PreflightConfig:
    """Minimum margins of the NSBC loop (eq 19) and the plant they are computed on.

    Attributes
    ----------
    enabled
        Check at arm (the daemon refuses NSBC with a model below the minimum).
    min_gain_margin_db, min_phase_margin_deg
        Smallest acceptable gain margin [dB] and phase margin [deg]; a loop
        without a crossing has an infinite margin.
    plant
        ``"bare_table"``: the slip-state table of eq 27 (the paper's analysis);
        ``"frf"``: the measured frequency response in ``frf_file``.
    frf_file
        NPZ with ``freq_hz``, ``frf_real``, ``frf_imag`` (table displacement over
        drive), ``coherence``, ``amplitude_mm``, ``sample_rate_hz``; a relative
        path is relative to the config file's folder.  Required for ``"frf"``.
    min_coherence
        FRF points with a lower coherence are left out [-].
    sweep_scales
        (first, last, step) of the factors on the table's c0 and k0 that
        ``stability --sweep`` and the arm refusal try [-].
    """

    enabled: bool = True
    min_gain_margin_db: float = 6.0
    min_phase_margin_deg: float = 30.0
    plant: str = "bare_table"
    frf_file: str = ""
    min_coherence: float = 0.5
    sweep_scales: tuple[float, float, float] = (1.0, 2.5, 0.05)

    def frf_path(self, config_path: str) -> Path | None:
        """``frf_file`` resolved against the config file's folder (None if unset)."""
        if not self.frf_file:
            return None
        path = Path(self.frf_file)
        return path if path.is_absolute() else Path(config_path).parent / path

    def scales(self) -> list[float]:
        """The sweep's factors, first..last in steps (last included within round-off)."""
        first, last, step = self.sweep_scales
        count = int(math.floor((last - first) / step + 1e-9)) + 1
        return [round(first + i * step, 12) for i in range(count)]


def parse_preflight(section: Section) -> PreflightConfig:
    """Validate ``[preflight]``; every key optional."""
    plant = section.string("plant", "bare_table", choices=PREFLIGHT_PLANTS)
    frf_file = section.string("frf_file", "")
    scales = section.numbers("sweep_scales", (1.0, 2.5, 0.05), length=3)
    first, last, step = (float(v) for v in scales)
    if not (0 < first <= last <= MAX_SWEEP_SCALE and step > 0):
        raise section.error("sweep_scales", "must be [first, last, step] with "
                                            f"0 < first <= last <= {MAX_SWEEP_SCALE:g} and "
                                            "step > 0")
    if (last - first) / step > 1000:
        raise section.error("sweep_scales", "has more than 1000 steps")
    config = PreflightConfig(
        enabled=section.boolean("enabled", True),
        min_gain_margin_db=section.number("min_gain_margin_db", 6.0,
                                          check=lambda v: 0 <= v < 100, what=">= 0 and < 100"),
        min_phase_margin_deg=section.number("min_phase_margin_deg", 30.0,
                                            check=lambda v: 0 <= v < 180,
                                            what=">= 0 and < 180"),
        plant=plant,
        frf_file=frf_file,
        min_coherence=section.number("min_coherence", 0.5, check=lambda v: 0 <= v < 1,
                                     what=">= 0 and < 1"),
        sweep_scales=(first, last, step),
    )
    section.finish()
    if plant == "frf" and not frf_file:
        raise section.error("frf_file", 'is required with plant = "frf"')
    if plant != "frf" and frf_file:
        raise section.error("frf_file", 'has no effect without plant = "frf"')
    return config
