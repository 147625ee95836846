"""Whether the table has come to rest once the drive has: the last phase of every run.

When the ramp-down (:mod:`nsbc_rt.rt.ramp`) rests the drive at zero, the table
itself still moves: its own displacement loop and the specimen lag the drive
(on the paper's plant, 20-25 mm from centre at about 0.2 m/s).  The run goes
on with the drive at zero until :class:`SettleWatch` says the table's speed has
stayed low long enough (``[safety] settle_velocity_mps`` for ``settle_hold_s``),
or ``settle_timeout_s`` has passed.  Only then is the run over (IDLE or FAULT)
and its log closed, so the log ends with the table at rest.

The speed is the measured displacement's change over :data:`SETTLE_WINDOW_S`
(a first difference across the window, not sample to sample: the displacement
sensor's noise, 0.01 mm rms on the simulated plant, becomes 0.3 mm/s over
50 ms, 14 mm/s from one 1 kHz sample to the next).
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: the span of the speed estimate: |d[k] - d[k - W]| / (W T) with W T = 50 ms [s]
SETTLE_WINDOW_S = 0.05


class SettleWatch:
    """Watches the table's measured displacement after the drive has come to rest.

    Parameters
    ----------
    limits
        A :class:`~nsbc_rt.config.safety.SupervisorLimits` (its ``settle_*`` keys).
    sample_rate_hz
        The loop rate fs [Hz].
    """

    def __init__(self, limits: Any, sample_rate_hz: float):
        fs = self.fs = float(sample_rate_hz)
        self.window = max(1, round(SETTLE_WINDOW_S * fs))
        self.hold = max(1, round(float(limits.settle_hold_s) * fs))
        self.timeout = max(self.window + self.hold, round(float(limits.settle_timeout_s) * fs))
        self.speed_limit_mps = float(limits.settle_velocity_mps)
        self._per_window = fs / self.window  # 1 / (W T) [1/s]
        self._disp = np.zeros(self.window)   # the last W displacements, a circular buffer
        self.samples = 0
        self.quiet = 0
        self.speed_mps = float("nan")

    def reset(self) -> None:
        """Forget the watch (the drive moves again).  Real-time: no allocation."""
        self.samples = 0
        self.quiet = 0
        self.speed_mps = float("nan")

    def update(self, table_disp_m: float) -> bool:
        """Take one sample's measured displacement [m]; True once the watch is over.

        Over means settled (the speed has been at or below the limit for the
        hold time) or timed out.  Real-time: no allocation but Python floats.
        """
        slot = self.samples % self.window
        if self.samples >= self.window:
            self.speed_mps = abs(float(table_disp_m) - float(self._disp[slot])) * self._per_window
            self.quiet = self.quiet + 1 if self.speed_mps <= self.speed_limit_mps else 0
        self._disp[slot] = table_disp_m
        self.samples += 1
        return self.quiet >= self.hold or self.samples >= self.timeout

    @property
    def settled(self) -> bool:
        """True if the speed stayed at or below the limit for the hold time."""
        return self.quiet >= self.hold

    def summary(self) -> dict[str, Any]:
        """What the run's end reports: settled, the time it took [s], the last speed [m/s]."""
        return {"settled": self.settled, "settle_s": self.samples / self.fs,
                "table_speed_mps": self.speed_mps}
