"""Which part of a record a ``[reference]`` window keeps (design time).

``record inspect`` judges a record through the window the table would play
(``--window``, else the config's ``[reference] window_s``).  A window that
leaves out the record's PGA, or more than :data:`ARIAS_CUT_WARN` of its Arias
intensity, plays a different ground motion than the record's strong motion:
:func:`check_window` says so, and :func:`strong_motion_window` gives a window
that keeps it.

Times are record times [s]: sample ``i`` is at ``i * dt``.  A window
``(start, end)`` keeps ``start <= t < end`` (``end=None``: to the end of the
record), as :func:`nsbc_rt.records.prepare.prepare_reference` does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from nsbc_rt.records import Record
from nsbc_rt.records.intensity import arias_cumulative, significant_duration

__all__ = ["ARIAS_CUT_WARN", "STRONG_MOTION_ARIAS", "STRONG_MOTION_MARGIN_S", "WindowCheck",
           "check_window", "format_window", "strong_motion_window"]

#: a window that leaves out more than this fraction of the Arias intensity is warned about [-]
ARIAS_CUT_WARN = 0.05
#: the Arias fractions that bound the strong-motion window: it keeps the central 95 % [-]
STRONG_MOTION_ARIAS = (0.025, 0.975)
#: margin of the strong-motion window beyond those bounds, outside the taper [s]
STRONG_MOTION_MARGIN_S = 1.0


@dataclass(frozen=True)
class WindowCheck:
    """What a window keeps of a record (:func:`check_window`).

    Attributes
    ----------
    start_s, end_s
        The window [s] of record time, ``end_s`` clipped to the record's end.
    source
        Where the window came from (``--window``, ``[reference] window_s of FILE``,
        ``the strong motion``...).
    arias_fraction
        Fraction of the record's Arias intensity inside the window [-] (1 for a
        record without energy).
    pga_time_s
        Time of the record's PGA [s].
    contains_pga
        Whether the PGA lies in the window.
    t5_s, t95_s
        The record's 5 % and 95 % Arias times [s] (NaN without energy).
    """

    start_s: float
    end_s: float
    source: str
    arias_fraction: float
    pga_time_s: float
    contains_pga: bool
    t5_s: float
    t95_s: float

    @property
    def contains_strong_motion(self) -> bool:
        """Whether the 5-95 % Arias interval lies in the window."""
        return (not math.isfinite(self.t5_s)
                or (self.start_s <= self.t5_s and self.t95_s <= self.end_s))

    @property
    def warning(self) -> str | None:
        """One line when the window leaves out the PGA or > 5 % of the Arias intensity."""
        cut = 1.0 - self.arias_fraction
        missing = []
        if not self.contains_pga:
            missing.append(f"the PGA ({self.pga_time_s:.2f} s)")
        if cut > ARIAS_CUT_WARN:
            missing.append(f"{100 * cut:.1f} % of the Arias intensity (5-95 %: "
                           f"{self.t5_s:.2f}-{self.t95_s:.2f} s)")
        if not missing:
            return None
        return (f"the window {format_window(self.start_s, self.end_s)} leaves out "
                f"{' and '.join(missing)}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (NaN as None)."""
        def finite(value: float) -> float | None:
            return value if math.isfinite(value) else None

        return {"start_s": self.start_s, "end_s": self.end_s, "source": self.source,
                "arias_fraction": self.arias_fraction, "contains_pga": self.contains_pga,
                "contains_strong_motion": self.contains_strong_motion,
                "t5_s": finite(self.t5_s), "t95_s": finite(self.t95_s),
                "warning": self.warning}


def _bounds(record: Record, window_s: tuple[float, float | None]) -> tuple[int, int]:
    """First and one-past-last sample of ``window_s``, as ``prepare_reference`` cuts it."""
    start_s, end_s = window_s
    first = math.ceil(start_s / record.dt_s - 1e-9)
    last = record.npts if end_s is None else math.ceil(end_s / record.dt_s - 1e-9)
    return max(first, 0), min(last, record.npts)


def check_window(record: Record, window_s: tuple[float, float | None],
                 source: str) -> WindowCheck:
    """What ``window_s`` keeps of ``record``: its Arias fraction, PGA, 5-95 % interval.

    Parameters
    ----------
    record
        The record as read.
    window_s
        ``(start, end)`` [s] of record time (``end=None``: to the end).
    source
        Where the window came from, for the messages.
    """
    accel = record.accel_mps2
    first, last = _bounds(record, window_s)
    cumulative = arias_cumulative(accel, record.dt_s)
    total = float(cumulative[-1])
    if total > 0 and last > first:
        fraction = float(cumulative[last - 1] - cumulative[first]) / total
    else:
        fraction = 1.0 if total <= 0 else 0.0
    pga_index = int(np.argmax(np.abs(accel)))
    _, t5, t95 = significant_duration(accel, record.dt_s)
    end_s = record.duration_s if window_s[1] is None else min(window_s[1], record.duration_s)
    return WindowCheck(start_s=float(window_s[0]), end_s=float(end_s), source=source,
                       arias_fraction=min(max(fraction, 0.0), 1.0),
                       pga_time_s=pga_index * record.dt_s,
                       contains_pga=first <= pga_index < last, t5_s=t5, t95_s=t95)


def strong_motion_window(record: Record, taper_s: float) -> tuple[float, float]:
    """A whole-second window [s] that keeps the PGA and the central 95 % of the Arias intensity.

    From the earlier of the PGA and the 2.5 % Arias time to the later of the PGA
    and the 97.5 % Arias time, widened by ``taper_s`` (the cosine taper eats the
    window's ends) plus :data:`STRONG_MOTION_MARGIN_S` on each side, rounded
    outwards to whole seconds and clipped to the record.  So it holds at least
    95 % of the Arias intensity and never draws a warning from
    :func:`check_window`.  The whole record for a record without energy.
    """
    accel = record.accel_mps2
    _, low, high = significant_duration(accel, record.dt_s, *STRONG_MOTION_ARIAS)
    if not math.isfinite(low):
        return 0.0, float(record.duration_s)
    pga_time = int(np.argmax(np.abs(accel))) * record.dt_s
    margin = taper_s + STRONG_MOTION_MARGIN_S
    start = max(0.0, float(math.floor(min(low, pga_time) - margin)))
    end = min(float(record.duration_s), float(math.ceil(max(high, pga_time) + margin)))
    return start, end


def format_window(start_s: float, end_s: float | None) -> str:
    """``0-30 s`` (or ``12.5-end``) for messages."""
    end = "end" if end_s is None else f"{end_s:g}"
    return f"{start_s:g}-{end} s"
