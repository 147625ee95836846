"""The ``sim`` backend's settings: ``[plant]``, the simulated table.

The simulated plant is always the ``sim`` backend; its table is ``[plant]`` (with
``[plant.friction]``, ``[[plant.storey]]``, ``[plant.faults]`` and
``[plant.table]``), which the config loader hands to :func:`parse_settings`
through :func:`nsbc_rt.hardware.registry.parse_settings` for every config (the
offline simulation, the identification and ``nsbc-rt plant`` use it, whichever
backend the daemon drives).  A light module: no numba, nothing of the
simulator; imported by the config loader for every command.  Not real-time:
validated once into frozen dataclasses.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from nsbc_rt.config.constants import GRAVITY_MPS2
from nsbc_rt.config.section import Section

__all__ = ["FAULT_CHANNELS", "FAULT_TIME_BASES", "SPRING_KINDS", "FaultInjection",
           "FrictionConfig", "PlantConfig", "StoreySpring", "TableEffects", "parse_faults",
           "parse_plant", "parse_settings", "parse_table"]


@dataclass(frozen=True)
class FrictionConfig:
    """Sliding interface of the simulated plant (eq 2-5, 24, Karnopp model)."""

    enabled: bool = True
    mu_max: float = 0.22
    mu_min: float = 0.15
    gamma_s_per_m: float = 20.0
    eps_v_mps: float = 0.001
    gravity_mps2: float = GRAVITY_MPS2


@dataclass(frozen=True)
class StoreySpring:
    """Restoring force law of one storey in the simulated plant (eq 23).

    ``kind`` is ``"linear"`` or ``"trilinear"``; for trilinear,
    ``elastic_limits_m`` = (Delta_1, Delta_2) [m] and ``stiffness_ratios`` =
    (r_1, r_2).
    """

    kind: str = "linear"
    elastic_limits_m: tuple[float, float] = (math.inf, math.inf)
    stiffness_ratios: tuple[float, float] = (1.0, 1.0)


#: restoring force laws of a storey (``[[plant.storey]] spring``)
SPRING_KINDS = ("linear", "trilinear")
#: channels a sensor fault can act on (``[plant.faults] *_channel``)
FAULT_CHANNELS = ("both", "accel", "disp")
#: what the times of ``[plant.faults]`` count from
FAULT_TIME_BASES = ("run", "driver")


@dataclass(frozen=True)
class FaultInjection:
    """Sensor faults the simulated plant injects (``[plant.faults]``); all off by default.

    Each fault starts at ``*_at_s`` [s] (absent or ``inf``: never) and lasts
    ``*_duration_s`` [s] (default ``inf``: for ever), both rounded to whole
    samples (a duration is at least one sample).  The faults act on the
    *reading* the driver delivers (``MEAS_*`` of :mod:`nsbc_rt.hardware.driver`), never on
    the simulated table itself; see :mod:`nsbc_rt.drivers.sim.faults` for what each one
    looks like to the loop and what the supervisor can detect.

    Attributes
    ----------
    time_base
        ``"run"`` (default): times count from the start of each run, i.e. from
        the sample at which the hard loop calls ``driver.mark_run_start()``;
        every run start re-arms the faults, and nothing is injected before the
        first run.  A time below one sample period acts from the run's sample 1
        (the reading of sample 0 was taken before the start command).
        ``"driver"``: times count from the driver's sample 0 (its construction
        or ``reset()``).
    stuck_at_s, stuck_duration_s, stuck_channel
        Sensor stuck: the ``stuck_channel`` readings (``"both"``: table
        acceleration and displacement, ``"accel"``, ``"disp"``) stay frozen at
        their values of the first stuck sample [m/s^2, m], while the sample
        counter still advances (new, but constant, readings).
    nan_at_s, nan_duration_s, nan_channel
        The ``nan_channel`` readings are NaN.
    timeout_at_s, timeout_duration_s
        Sensor timeout: no new reading, the driver repeats its last delivered
        measurement unchanged, including its ``MEAS_SAMPLE`` counter.
    spike_at_s, spike_samples
        Spike: for ``spike_samples`` samples [-] (default 1) the readings are
        offset by ``spike_accel_mps2`` [m/s^2] and ``spike_disp_m`` [m] (an
        offset beyond the sensor's range makes an out-of-range reading).
    """

    time_base: str = "run"
    stuck_at_s: float = math.inf
    stuck_duration_s: float = math.inf
    stuck_channel: str = "both"
    nan_at_s: float = math.inf
    nan_duration_s: float = math.inf
    nan_channel: str = "both"
    timeout_at_s: float = math.inf
    timeout_duration_s: float = math.inf
    spike_at_s: float = math.inf
    spike_samples: int = 1
    spike_accel_mps2: float = 0.0
    spike_disp_m: float = 0.0

    @property
    def enabled(self) -> bool:
        """True if any fault is scheduled."""
        return any(math.isfinite(t) for t in (self.stuck_at_s, self.nan_at_s,
                                              self.timeout_at_s, self.spike_at_s))


@dataclass(frozen=True)
class TableEffects:
    """Dynamics of the real table that the linear model of eq 6-8 leaves out
    (``[plant.table]``); all off by default.  See docs/TABLE_EFFECTS.md.

    Attributes
    ----------
    mode_enabled
        Put an actuator/table mode between the drive u and the table: the table
        responds to q with ``q'' + 2 zeta_a(F) omega_a q' + omega_a^2 q =
        omega_a^2 u`` (unit static gain), where F = k0 q - c0 v0 - k0 y0 is the
        actuator force on the table (eq 8 with q in place of u).
    mode_freq_hz
        f_a = omega_a / 2 pi [Hz].
    mode_damping_small, mode_damping_large
        zeta_a at small and at large actuator force [-].
    mode_force_ref_N
        F_ref [N] of the damping law ``zeta_a(F) = zeta_s + (zeta_l - zeta_s)
        x / (1 + x)``, ``x = (F / F_ref)^2``: halfway at |F| = F_ref.
    bearing_friction_N
        Coulomb friction of the table's bearings F_b [N], acting on the table as
        ``-F_b tanh(v0 / v_b)`` (0: none).
    bearing_smoothing_mps
        v_b [m/s] of that smoothing (> 0).
    extra_delay_s
        Pure delay added to the table's tau = ``system.delay_s`` [s]; the
        models keep their own delay, so this is a delay mismatch.
    """

    mode_enabled: bool = False
    mode_freq_hz: float = 30.0
    mode_damping_small: float = 0.1
    mode_damping_large: float = 0.1
    mode_force_ref_N: float = 1000.0
    bearing_friction_N: float = 0.0
    bearing_smoothing_mps: float = 1e-3
    extra_delay_s: float = 0.0

    @property
    def enabled(self) -> bool:
        """True if any effect is on."""
        return (self.mode_enabled or self.bearing_friction_N > 0.0
                or self.extra_delay_s > 0.0)

    def mode_damping(self, force_N: float) -> float:
        """zeta_a(F) of the damping law [-] (see the class docstring)."""
        x = (force_N / self.mode_force_ref_N) ** 2
        return self.mode_damping_small + (self.mode_damping_large
                                          - self.mode_damping_small) * x / (1.0 + x)


@dataclass(frozen=True)
class PlantConfig:
    """The simulated plant: what the ``sim`` backend adds to ``[system]``.

    Attributes
    ----------
    substep_s
        Largest fixed integration step [s] (RK4).
    stroke_m
        Table stroke limit +- [m]; the simulated table hits an end stop there.
    accel_noise_rms_mps2, disp_noise_rms_m
        Seeded white sensor noise on table acceleration [m/s^2] and displacement [m].
    seed
        Seed of the sensor noise.
    friction
        Sliding interface.
    springs
        One per storey of ``[system]``, bottom up.
    faults
        Sensor faults to inject (``[plant.faults]``); none by default.
    table
        Table/actuator effects (``[plant.table]``); none by default.
    """

    substep_s: float = 5e-5
    stroke_m: float = 0.5
    accel_noise_rms_mps2: float = 0.02
    disp_noise_rms_m: float = 1e-5
    seed: int = 1
    friction: FrictionConfig = field(default_factory=FrictionConfig)
    springs: tuple[StoreySpring, ...] = ()
    faults: FaultInjection = field(default_factory=FaultInjection)
    table: TableEffects = field(default_factory=TableEffects)


def parse_faults(section: Section) -> FaultInjection:
    """``[plant.faults]``: every key optional; a detail of a fault that is not
    scheduled (no ``*_at_s``) is an error, so a misspelt start cannot pass silently."""
    d = FaultInjection()

    def start(name: str) -> float:
        return section.number(name, getattr(d, name), check=lambda v: v >= 0,
                              what=">= 0 s (or inf: never)")

    def duration(name: str) -> float:
        return section.number(name, getattr(d, name), check=lambda v: v > 0, what="> 0 s")

    def channel(name: str) -> str:
        return section.string(name, getattr(d, name), choices=FAULT_CHANNELS)

    faults = FaultInjection(
        time_base=section.string("time_base", d.time_base, choices=FAULT_TIME_BASES),
        stuck_at_s=start("stuck_at_s"),
        stuck_duration_s=duration("stuck_duration_s"),
        stuck_channel=channel("stuck_channel"),
        nan_at_s=start("nan_at_s"),
        nan_duration_s=duration("nan_duration_s"),
        nan_channel=channel("nan_channel"),
        timeout_at_s=start("timeout_at_s"),
        timeout_duration_s=duration("timeout_duration_s"),
        spike_at_s=start("spike_at_s"),
        spike_samples=section.integer("spike_samples", d.spike_samples, minimum=1),
        spike_accel_mps2=section.number("spike_accel_mps2", d.spike_accel_mps2,
                                        check=math.isfinite, what="finite"),
        spike_disp_m=section.number("spike_disp_m", d.spike_disp_m, check=math.isfinite,
                                    what="finite"),
    )
    section.finish()
    details = {"stuck": ("stuck_duration_s", "stuck_channel"),
               "nan": ("nan_duration_s", "nan_channel"),
               "timeout": ("timeout_duration_s",),
               "spike": ("spike_samples", "spike_accel_mps2", "spike_disp_m")}
    for fault, keys in details.items():
        if math.isfinite(getattr(faults, f"{fault}_at_s")):
            continue
        for key in keys:
            if key in section.data:
                raise section.error(key, f"has no effect without {fault}_at_s")
    if (math.isfinite(faults.spike_at_s) and faults.spike_accel_mps2 == 0.0
            and faults.spike_disp_m == 0.0):
        raise section.error("spike_at_s", "needs a non-zero spike_accel_mps2 or spike_disp_m")
    return faults


def parse_table(section: Section, sample_rate_hz: float) -> TableEffects:
    """``[plant.table]``: every key optional; mode details without ``mode = true``
    are an error, so a mode cannot be configured and silently left off."""
    nyquist = 0.5 * sample_rate_hz
    d = TableEffects()
    mode_enabled = section.boolean("mode", d.mode_enabled)
    small = section.number("mode_damping_small", d.mode_damping_small,
                           check=lambda v: 0 < v < 10, what="> 0 and < 10")
    table = TableEffects(
        mode_enabled=mode_enabled,
        mode_freq_hz=section.number("mode_freq_hz", d.mode_freq_hz,
                                    check=lambda v: 0 < v < nyquist,
                                    what=f"> 0 and below the Nyquist frequency {nyquist} Hz"),
        mode_damping_small=small,
        mode_damping_large=section.number("mode_damping_large", small,
                                          check=lambda v: 0 < v < 10, what="> 0 and < 10"),
        mode_force_ref_N=section.positive("mode_force_ref_N", d.mode_force_ref_N),
        bearing_friction_N=section.non_negative("bearing_friction_N", d.bearing_friction_N),
        bearing_smoothing_mps=section.positive("bearing_smoothing_mps",
                                               d.bearing_smoothing_mps),
        extra_delay_s=section.number("extra_delay_s", d.extra_delay_s,
                                     check=lambda v: 0 <= v <= 1.0, what=">= 0 and <= 1 s"),
    )
    section.finish()
    if not mode_enabled:
        for key in ("mode_freq_hz", "mode_damping_small", "mode_damping_large",
                    "mode_force_ref_N"):
            if key in section.data:
                raise section.error(key, "has no effect without mode = true")
    return table


def parse_plant(section: Section, system: Any, sample_rate_hz: float) -> PlantConfig:
    """Validate ``[plant]`` (with its friction, storeys, faults and table effects).

    Parameters
    ----------
    section
        The ``[plant]`` table.
    system
        The :class:`~nsbc_rt.config.SystemParams` of ``[system]`` (its storeys are
        the springs' count), or None.
    sample_rate_hz
        The loop rate fs [Hz]: the RK4 substep is at most 1/fs.

    Raises
    ------
    ConfigError
        Naming the key (``plant.friction.mu_min`` ...) and the file.
    """
    period = 1.0 / sample_rate_hz
    d = PlantConfig()
    substep = section.number("substep_s", d.substep_s, check=lambda v: 0 < v <= period,
                             what=f"> 0 and <= the sample period {period} s")
    fr = section.sub("friction", {})
    df = d.friction
    mu_max = fr.number("mu_max", df.mu_max, check=lambda v: 0 <= v < 10, what=">= 0")
    friction = FrictionConfig(
        enabled=fr.boolean("enabled", df.enabled),
        mu_max=mu_max,
        mu_min=fr.number("mu_min", df.mu_min, check=lambda v: 0 <= v <= mu_max,
                         what=f">= 0 and <= mu_max ({mu_max})"),
        gamma_s_per_m=fr.non_negative("gamma_s_per_m", df.gamma_s_per_m),
        eps_v_mps=fr.positive("eps_v_mps", df.eps_v_mps),
        gravity_mps2=fr.positive("gravity_mps2", df.gravity_mps2),
    )
    fr.finish()
    springs = []
    for sub in section.subs("storey"):
        kind = sub.string("spring", StoreySpring.kind, choices=SPRING_KINDS)
        if kind == "trilinear":
            limits = sub.numbers("elastic_limits_m", length=2)
            ratios = sub.numbers("stiffness_ratios", length=2)
            if not 0 < limits[0] < limits[1]:
                raise sub.error("elastic_limits_m", "must be 0 < Delta_1 < Delta_2")
            if not all(0 <= r <= 1 for r in ratios):
                raise sub.error("stiffness_ratios", "must lie in [0, 1]")
            springs.append(StoreySpring("trilinear", limits, ratios))
        else:
            springs.append(StoreySpring())
        sub.finish()
    n_storeys = len(system.storeys) if system else 0
    if springs and len(springs) != n_storeys:
        raise section.error("storey", f"must list {n_storeys} storeys (as [system]), "
                                      f"not {len(springs)}")
    if not springs:
        springs = [StoreySpring() for _ in range(n_storeys)]
    plant = PlantConfig(
        substep_s=substep,
        stroke_m=section.positive("stroke_m", d.stroke_m),
        accel_noise_rms_mps2=section.non_negative("accel_noise_rms_mps2",
                                                  d.accel_noise_rms_mps2),
        disp_noise_rms_m=section.non_negative("disp_noise_rms_m", d.disp_noise_rms_m),
        seed=section.integer("seed", d.seed, minimum=0),
        friction=friction,
        springs=tuple(springs),
        faults=parse_faults(section.sub("faults", {})),
        table=parse_table(section.sub("table", {}), sample_rate_hz),
    )
    if "backend" in section.data:
        raise section.error("backend", "is not a known key: the simulated plant is always the "
                                       "sim backend ([driver] backend names the daemon's)")
    section.finish()
    return plant


def parse_settings(table: Mapping[str, Any], context: Any) -> PlantConfig:
    """The registry's settings parser of the ``sim`` backend: ``[plant]``.

    Parameters
    ----------
    table
        The parsed ``[plant]`` table (``{}`` when the file has none: the defaults).
    context
        A :class:`~nsbc_rt.hardware.registry.SettingsContext`: the file, the
        table's key (``plant``), the loop rate and ``[system]``.

    Raises
    ------
    ConfigError
        Naming the key and the file, for an unknown key (``backend`` too: the
        simulated plant is always the ``sim`` backend) or an impossible value.
    """
    return parse_plant(Section(table, context.key, context.file), context.system,
                       context.sample_rate_hz)
