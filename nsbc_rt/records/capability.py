"""Can the table play this reference?  (design time, before the table moves)

One check, used by ``load``, ``simulate``, ``run``, ``record inspect`` and the
daemon's load command, against the limits of a config:

=====================  ================================  ===============================
quantity               peak of the prepared reference    limit (config)
=====================  ================================  ===============================
displacement [m]       max |disp_m|                      ``[safety] drive_stroke_m``
velocity [m/s]         max |vel_mps|                     ``[safety] drive_velocity_mps``
acceleration [m/s^2]   max |accel_mps2|                  smaller of ``[safety]
                                                         drive_accel_mps2`` and
                                                         ``accel_range_mps2`` (the table
                                                         accelerometer's full scale)
actuator force [N]     (m0 + m1 + m2 + ...) x max |a|    ``[safety] actuator_force_N``
                                                         (unchecked when not set)
=====================  ================================  ===============================

The force is the inertia force of the table and the whole specimen moving with
it [N] (``[system] table_mass_kg`` plus ``SystemParams.specimen_mass_kg``), the
upper bound the actuator must supply while the specimen sticks (once it
slides, friction caps the specimen's share).

Every preparation step is linear in the amplitude, so every peak is
proportional to the scale, and the largest scale that fits is
``scale * min(limit / peak)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from nsbc_rt.config.safety import SupervisorLimits
from nsbc_rt.errors import RecordError


@dataclass(frozen=True)
class TableLimits:
    """What the table can do (from a config: :func:`table_limits`).

    Attributes
    ----------
    stroke_m, velocity_mps, accel_mps2
        Largest |displacement| [m], |velocity| [m/s], |acceleration| [m/s^2].
    accel_limit_name
        Which config key ``accel_mps2`` came from.
    force_N
        Actuator force rating [N], or ``None`` (not checked).
    moving_mass_kg
        Table plus specimen mass [kg], or ``None`` (force not computed).
    """

    stroke_m: float
    velocity_mps: float
    accel_mps2: float
    accel_limit_name: str = "drive_accel_mps2"
    force_N: float | None = None
    moving_mass_kg: float | None = None


@dataclass(frozen=True)
class Exceedance:
    """One limit a reference exceeds (or, in ``Capability.checks``, any limit)."""

    quantity: str
    peak: float
    limit: float | None
    unit: str
    config_key: str
    largest_scale: float | None

    @property
    def exceeded(self) -> bool:
        """Whether the peak is beyond the limit."""
        return self.limit is not None and self.peak > self.limit


@dataclass(frozen=True)
class Capability:
    """Result of :func:`check_capability`.

    Attributes
    ----------
    scale
        Scale of the checked reference.
    checks
        One :class:`Exceedance` per quantity (displacement, velocity,
        acceleration, force), exceeded or not.
    largest_scale
        Largest scale at which every checked peak fits [-] (``inf`` for an
        all-zero reference).
    """

    scale: float
    checks: tuple[Exceedance, ...]
    largest_scale: float

    @property
    def exceedances(self) -> tuple[Exceedance, ...]:
        """The checks that fail."""
        return tuple(c for c in self.checks if c.exceeded)

    @property
    def fits(self) -> bool:
        """Whether the reference fits every limit."""
        return not self.exceedances

    def message(self) -> str:
        """One line: each exceedance with its numbers and the largest scale that fits."""
        if self.fits:
            return (f"fits the table at scale {self.scale:g} (largest scale that fits: "
                    f"{self.largest_scale:.3f})")
        parts = [_describe(c) for c in self.exceedances]
        return (f"at scale {self.scale:g} the {'; the '.join(parts)}; the largest scale that "
                f"fits is {self.largest_scale:.3f}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "scale": self.scale,
            "fits": self.fits,
            "largest_scale": None if math.isinf(self.largest_scale) else self.largest_scale,
            "checks": [dict(quantity=c.quantity, peak=c.peak, limit=c.limit, unit=c.unit,
                            config_key=c.config_key, exceeded=c.exceeded,
                            largest_scale=c.largest_scale) for c in self.checks],
            "message": self.message(),
        }


_NAMES = {"displacement": ("reference displacement", "stroke limit"),
          "velocity": ("reference velocity", "velocity limit"),
          "acceleration": ("reference acceleration", "acceleration limit"),
          "force": ("actuator force (table + specimen mass x acceleration)",
                    "actuator force limit")}


def _describe(check: Exceedance) -> str:
    what, limit = _NAMES[check.quantity]
    digits = 4 if check.unit in ("m", "m/s") else 1 if check.unit == "N" else 3
    return (f"{what} peaks at {check.peak:.{digits}f} {check.unit}, beyond the {limit} "
            f"{check.limit:g} {check.unit} ([safety] {check.config_key})")


def table_limits(config) -> TableLimits:
    """The :class:`TableLimits` of a loaded config (``[safety]`` and ``[system]``)."""
    safety = config.safety if config.safety is not None else SupervisorLimits()
    accel, name = safety.drive_accel_mps2, "drive_accel_mps2"
    if safety.accel_range_mps2 < accel:
        accel, name = safety.accel_range_mps2, "accel_range_mps2"
    system = config.system
    mass = None if system is None else system.table_mass_kg + system.specimen_mass_kg
    return TableLimits(stroke_m=safety.drive_stroke_m, velocity_mps=safety.drive_velocity_mps,
                       accel_mps2=accel, accel_limit_name=name,
                       force_N=getattr(safety, "actuator_force_N", None),
                       moving_mass_kg=mass)


def drive_limits(config) -> TableLimits:
    """The limits of a reference that *is* the drive command (open-loop identification).

    Played open loop, the reference displacement is written to the table as the
    drive; the table's acceleration is not the reference's second derivative
    (the table's own displacement loop filters it).  So only the supervisor's
    drive limits apply: stroke, velocity and ``drive_accel_mps2`` of the
    command; neither the accelerometers' range nor the actuator force.
    """
    safety = config.safety if config.safety is not None else SupervisorLimits()
    return TableLimits(stroke_m=safety.drive_stroke_m, velocity_mps=safety.drive_velocity_mps,
                       accel_mps2=safety.drive_accel_mps2, accel_limit_name="drive_accel_mps2",
                       force_N=None, moving_mass_kg=None)


def check_capability(accel_mps2: np.ndarray, vel_mps: np.ndarray, disp_m: np.ndarray,
                     limits: TableLimits, scale: float = 1.0) -> Capability:
    """Check a prepared reference (at ``scale``) against the table's limits.

    Parameters
    ----------
    accel_mps2, vel_mps, disp_m
        The reference [m/s^2, m/s, m] (``PreparedReference`` arrays).
    limits
        From :func:`table_limits`.
    scale
        The scale the reference was prepared at (for the largest scale).

    Returns
    -------
    Capability
    """
    peak_a = _peak(accel_mps2)
    rows = [("displacement", _peak(disp_m), limits.stroke_m, "m", "drive_stroke_m"),
            ("velocity", _peak(vel_mps), limits.velocity_mps, "m/s", "drive_velocity_mps"),
            ("acceleration", peak_a, limits.accel_mps2, "m/s^2", limits.accel_limit_name)]
    if limits.moving_mass_kg is not None:
        rows.append(("force", limits.moving_mass_kg * peak_a, limits.force_N, "N",
                     "actuator_force_N"))
    checks = []
    for quantity, peak, limit, unit, key in rows:
        largest = None
        if limit is not None:
            largest = math.inf if peak == 0.0 else scale * limit / peak
        checks.append(Exceedance(quantity, peak, limit, unit, key, largest))
    largest_all = min((c.largest_scale for c in checks if c.largest_scale is not None),
                      default=math.inf)
    return Capability(scale=float(scale), checks=tuple(checks), largest_scale=largest_all)


def check_reference(reference, limits: TableLimits) -> Capability:
    """:func:`check_capability` of a :class:`~nsbc_rt.records.prepare.PreparedReference`."""
    return check_capability(reference.accel_mps2, reference.vel_mps, reference.disp_m, limits,
                            reference.scale)


def require_capability(reference, limits: TableLimits, source: str | None = None
                       ) -> Capability:
    """:func:`check_reference`, raising RecordError (with the numbers) if it does not fit."""
    capability = check_reference(reference, limits)
    if not capability.fits:
        raise RecordError(f"the table cannot play this reference: {capability.message()}",
                          file=source)
    return capability


def _peak(values: np.ndarray) -> float:
    values = np.asarray(values, dtype=np.float64)
    return float(np.max(np.abs(values))) if values.size else 0.0
