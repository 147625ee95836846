"""``[driver]`` and ``[driver.can]``: which backend the daemon drives, and the CAN settings.

Without a ``[driver]`` section the daemon opens ``[plant] backend`` (the in-process
simulated plant).  With ``[driver] backend = "can"`` it opens the CAN backend, and
``[plant]`` describes the simulated table that ``nsbc-rt plant`` runs on the other end
of the bus.  Not real-time: validated once into frozen dataclasses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from nsbc_rt.config.section import Section

#: how the CAN driver bridges a short gap in the sensor frames
BRIDGE_MODES = ("hold", "extrapolate")


@dataclass(frozen=True)
class CanConfig:
    """The CAN backend and its gateway (``[driver.can]``).

    Attributes
    ----------
    interface, channel, bitrate, fd
        python-can bus settings (``can.Bus(interface=..., channel=..., bitrate=...,
        fd=...)``); any python-can interface: ``socketcan``, ``pcan``, ``kvaser``,
        ``vector``, ``virtual``, or ``nsbc_ipc`` (the cross-process bus of
        :mod:`nsbc_rt.drivers.canbus`, channel = the broker's socket path).
    bus_options
        Further keyword options for ``can.Bus`` (``[driver.can.bus_options]``).
    dbc
        The protocol's DBC file; empty: the packaged ``drivers/can/nsbc_table.dbc``.
    bridge_samples
        Longest gap in the sensor frames that is bridged [samples]; a longer
        one stops the sample counter (the supervisor's sensor timeout).
    bridge
        ``"hold"`` the last reading, or ``"extrapolate"`` it linearly.
    timeout_periods
        A sensor frame is missing when it is later than this many sample
        periods after the previous one [-] (> 1).
    accel_disagree_mps2
        The two accelerometers disagree when they differ by more [m/s^2].
    heartbeat_s
        Period of the heartbeat frames in both directions [s].
    gateway_watchdog_s
        The gateway ramps its output to zero when no valid drive frame or
        heartbeat has arrived for this long [s].
    gateway_ramp_mps
        Speed of the gateway's own ramp to zero [m/s].
    gateway_drive_wait_s
        How long past its tick the gateway waits for a late drive frame before it
        holds the previous one [s].  Less than a period keeps the gateway on its
        clock as hardware would be; longer lets the simulated table wait out a
        stalled host (the HIL config: this VM stalls processes for tens of ms).
    """

    interface: str = "nsbc_ipc"
    channel: str = "/tmp/nsbc-can0"
    bitrate: int = 1_000_000
    fd: bool = False
    bus_options: dict[str, Any] = field(default_factory=dict)
    dbc: str = ""
    bridge_samples: int = 3
    bridge: str = "hold"
    timeout_periods: float = 1.5
    accel_disagree_mps2: float = 0.5
    heartbeat_s: float = 0.1
    gateway_watchdog_s: float = 0.05
    gateway_ramp_mps: float = 0.1
    gateway_drive_wait_s: float = 0.0005

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``can.Bus`` for these settings."""
        kwargs = dict(self.bus_options)
        kwargs.update(interface=self.interface, channel=self.channel, bitrate=self.bitrate)
        if self.fd:
            kwargs["fd"] = True
        return kwargs


@dataclass(frozen=True)
class DriverConfig:
    """``[driver]``: the daemon's backend and its options (passed as keyword ``can=``...)."""

    backend: str = "sim"
    can: CanConfig | None = None

    def options(self) -> dict[str, Any]:
        """Backend-specific keyword options for ``open_driver``."""
        return {"can": self.can} if self.can is not None else {}


def parse_can(section: Section, sample_rate_hz: float) -> CanConfig:
    """Validate ``[driver.can]``."""
    options = section.raw("bus_options", {})
    if not isinstance(options, dict):
        raise section.error("bus_options", "must be a table of can.Bus keyword options")
    period = 1.0 / sample_rate_hz
    can = CanConfig(
        interface=section.string("interface", "nsbc_ipc"),
        channel=section.string("channel", "/tmp/nsbc-can0"),
        bitrate=section.integer("bitrate", 1_000_000, minimum=10_000),
        fd=section.boolean("fd", False),
        bus_options=dict(options),
        dbc=section.string("dbc", ""),
        bridge_samples=section.integer("bridge_samples", 3, minimum=0),
        bridge=section.string("bridge", "hold", choices=BRIDGE_MODES),
        timeout_periods=section.number("timeout_periods", 1.5, check=lambda v: 1 < v <= 100,
                                       what="> 1 and <= 100 sample periods"),
        accel_disagree_mps2=section.positive("accel_disagree_mps2", 0.5),
        heartbeat_s=section.number("heartbeat_s", 0.1, check=lambda v: period <= v <= 10,
                                   what=f"between the sample period {period} s and 10 s"),
        gateway_watchdog_s=section.number("gateway_watchdog_s", 0.05,
                                          check=lambda v: 2 * period <= v <= 10,
                                          what=f"between two sample periods ({2 * period} s) "
                                               "and 10 s"),
        gateway_ramp_mps=section.positive("gateway_ramp_mps", 0.1),
        gateway_drive_wait_s=section.number("gateway_drive_wait_s", 0.5 * period,
                                            check=lambda v: 0 <= v <= 1.0,
                                            what="between 0 and 1 s"),
    )
    if not can.interface or not can.channel:
        raise section.error("interface" if not can.interface else "channel",
                            "must not be empty")
    section.finish()
    return can


def parse_driver(section: Section, sample_rate_hz: float) -> DriverConfig:
    """Validate ``[driver]`` (and ``[driver.can]`` when the backend is ``can``)."""
    backend = section.string("backend", "sim")
    can = None
    if backend == "can" or "can" in section.data:
        can = parse_can(section.sub("can", {}), sample_rate_hz)
    section.finish()
    return DriverConfig(backend=backend, can=can)
