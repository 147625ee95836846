"""The ``can`` backend's settings: ``[driver.can]``, the bus and the gateway protocol.

:func:`parse_settings` is the backend's settings parser for
:func:`nsbc_rt.hardware.registry.parse_settings`: the config loader hands it the
``[driver.can]`` table of every config that has one, whichever backend the
daemon drives, so that a misspelt key is an error either way.  A light module,
imported by the config loader: no cantools, and python-can only when the table
leaves out ``interface`` or ``channel``.  Not real-time: validated once into a
frozen dataclass.

``interface`` and ``channel`` follow python-can's own configuration, as
``can.Bus()`` does: a key the table leaves out comes from
:func:`can.util.load_config` (``can.rc``, ``$CAN_INTERFACE``/``$CAN_CHANNEL``/
``$CAN_CONFIG``, then ``~/can.conf``, ``/etc/can.conf``, ``~/.can``,
``~/.canrc``; ``can.ini`` on Windows), given the keys the table sets, so a key
in the table always wins.  When neither the table nor python-can's
configuration names an interface, python-can's configuration is not used and
the defaults (``nsbc_ipc`` on ``/tmp/nsbc-can0``) apply; a channel nobody sets
is the default one.  See docs/CAN.md.
"""

from __future__ import annotations

import configparser
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from nsbc_rt.config.section import Section

__all__ = ["BRIDGE_MODES", "DRIVE_WAIT_PERIODS", "PYTHON_CAN_KEYS", "CanSettings", "parse_can",
           "parse_settings", "python_can_config"]


#: how the CAN driver bridges a short gap in the sensor frames
BRIDGE_MODES = ("hold", "extrapolate")
#: ``[driver.can] gateway_drive_wait_s`` by default: this fraction of a sample period [-]
DRIVE_WAIT_PERIODS = 0.5
#: the ``[driver.can]`` keys that python-can's own configuration supplies when absent
PYTHON_CAN_KEYS = ("interface", "channel")


@dataclass(frozen=True)
class CanSettings:
    """The CAN backend and its gateway (``[driver.can]``).

    Attributes
    ----------
    interface, channel, bitrate, fd
        python-can bus settings (``can.Bus(interface=..., channel=..., bitrate=...,
        fd=...)``); any python-can interface: ``socketcan``, ``pcan``, ``kvaser``,
        ``vector``, ``virtual``, or ``nsbc_ipc`` (the cross-process bus of
        :mod:`nsbc_rt.drivers.canbus`, channel = the broker's socket path).  A
        channel from python-can's configuration keeps python-can's type (``0``
        is an int, as ``can.Bus`` gets it).
    config_context
        python-can's configuration context (``can.Bus(config_context=...)``: the
        section of its file, the suffix of its environment variables); empty:
        its ``[default]`` section.
    from_python_can
        The keys of :data:`PYTHON_CAN_KEYS` that came from python-can's
        configuration, not from ``[driver.can]`` nor the defaults.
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
        While enabled, the gateway latches its watchdog and ramps its output to
        zero when no valid drive frame or heartbeat has arrived for this long [s].
    gateway_ramp_mps
        Speed of the gateway's own ramps to zero (watchdog, disabled) [m/s].
    gateway_drive_wait_s
        How long past its tick the gateway waits for a late drive frame before it
        holds the previous one [s].  Less than a period keeps the gateway on its
        clock as hardware would be; longer lets the simulated table wait out a
        stalled host (the HIL config: this VM stalls processes for tens of ms).
        ``[driver.can]``'s default is :data:`DRIVE_WAIT_PERIODS` sample periods
        (the dataclass's: that at 1 kHz).
    """

    interface: str = "nsbc_ipc"
    channel: str | int = "/tmp/nsbc-can0"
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
    gateway_drive_wait_s: float = DRIVE_WAIT_PERIODS / 1000.0
    config_context: str = ""
    from_python_can: tuple[str, ...] = ()

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``can.Bus`` for these settings."""
        kwargs = dict(self.bus_options)
        kwargs.update(interface=self.interface, channel=self.channel, bitrate=self.bitrate)
        if self.fd:
            kwargs["fd"] = True
        if self.config_context:
            kwargs["config_context"] = self.config_context
        return kwargs

    def bus_description(self) -> str:
        """``interface 'x', channel 'y'``, and which of them python-can's configuration gave."""
        text = f"interface {self.interface!r}, channel {self.channel!r}"
        if self.from_python_can:
            text += f" ({' and '.join(self.from_python_can)} from python-can's configuration)"
        return text


def python_can_config(given: Mapping[str, Any], context: str = "") -> dict[str, Any] | None:
    """What python-can's own configuration makes of the bus keys ``given``.

    Parameters
    ----------
    given
        The :data:`PYTHON_CAN_KEYS` that ``[driver.can]`` sets; they win.
    context
        python-can's configuration context ("": its default).

    Returns
    -------
    dict or None
        :func:`can.util.load_config` of ``given`` (its ``interface`` and
        ``channel``, ``None`` where nothing sets one); None when ``given`` has no
        interface and python-can's configuration names none either (``can.rc``,
        its environment variables and files, in ``context`` or the default).

    Raises
    ------
    can.exceptions.CanInterfaceNotImplementedError
        The interface is not a python-can interface.
    ValueError, configparser.Error
        python-can's configuration cannot be read (``$CAN_CONFIG`` not JSON,
        a malformed file, an impossible value).
    """
    import can
    from can.util import load_config, load_environment_config, load_file_config

    if "interface" not in given:
        sources = [can.rc, load_environment_config(), load_file_config()]
        if context:
            sources += [load_environment_config(context), load_file_config(section=context)]
        if not any(source.get("interface") or source.get("bustype") for source in sources):
            return None
    return load_config(config=dict(given), context=context or None)


def parse_can(section: Section, sample_rate_hz: float) -> CanSettings:
    """Validate ``[driver.can]`` (every key optional: the defaults of :class:`CanSettings`).

    Parameters
    ----------
    section
        The ``[driver.can]`` table.
    sample_rate_hz
        The loop rate fs [Hz]; the heartbeat, the gateway's watchdog and its
        drive wait are checked against the sample period 1/fs.

    Raises
    ------
    ConfigError
        Naming the key (``driver.can.bitrate`` ...) and the file.
    """
    options = section.raw("bus_options", {})
    if not isinstance(options, dict):
        raise section.error("bus_options", "must be a table of can.Bus keyword options")
    period = 1.0 / sample_rate_hz
    d = CanSettings()
    context = section.string("config_context", d.config_context)
    given = {key: section.string(key) for key in PYTHON_CAN_KEYS if key in section.data}
    for key, value in given.items():
        if not value:
            raise section.error(key, "must not be empty")
    bus, from_python_can = _bus_keys(section, given, context)
    can = CanSettings(
        interface=bus.get("interface", d.interface),
        channel=bus.get("channel", d.channel),
        bitrate=section.integer("bitrate", d.bitrate, minimum=10_000),
        fd=section.boolean("fd", d.fd),
        bus_options=dict(options),
        dbc=section.string("dbc", d.dbc),
        bridge_samples=section.integer("bridge_samples", d.bridge_samples, minimum=0),
        bridge=section.string("bridge", d.bridge, choices=BRIDGE_MODES),
        timeout_periods=section.number("timeout_periods", d.timeout_periods,
                                       check=lambda v: 1 < v <= 100,
                                       what="> 1 and <= 100 sample periods"),
        accel_disagree_mps2=section.positive("accel_disagree_mps2", d.accel_disagree_mps2),
        heartbeat_s=section.number("heartbeat_s", d.heartbeat_s,
                                   check=lambda v: period <= v <= 10,
                                   what=f"between the sample period {period} s and 10 s"),
        gateway_watchdog_s=section.number("gateway_watchdog_s", d.gateway_watchdog_s,
                                          check=lambda v: 2 * period <= v <= 10,
                                          what=f"between two sample periods ({2 * period} s) "
                                               "and 10 s"),
        gateway_ramp_mps=section.positive("gateway_ramp_mps", d.gateway_ramp_mps),
        gateway_drive_wait_s=section.number("gateway_drive_wait_s",
                                            DRIVE_WAIT_PERIODS * period,
                                            check=lambda v: 0 <= v <= 1.0,
                                            what="between 0 and 1 s"),
        config_context=context,
        from_python_can=from_python_can,
    )
    section.finish()
    return can


def _bus_keys(section: Section, given: dict[str, str], context: str
              ) -> tuple[dict[str, Any], tuple[str, ...]]:
    """``interface`` and ``channel``: the table's, else python-can's configuration's.

    Returns the keys found (the defaults fill the others) and those that came
    from python-can's configuration.  An interface python-can does not know, or
    a configuration it cannot read, is a ConfigError naming the key and the file.
    """
    if len(given) == len(PYTHON_CAN_KEYS):
        return given, ()
    missing = next(key for key in PYTHON_CAN_KEYS if key not in given)
    where = "python-can's configuration" + (f" (context {context!r})" if context else "")
    import can
    from can.exceptions import CanInterfaceNotImplementedError

    try:
        found = python_can_config(given, context)
    except CanInterfaceNotImplementedError as exc:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        if "interface" in given:
            raise section.error("interface", f"names no python-can interface: "
                                             f"{given['interface']!r} (known: {known})") from exc
        raise section.error("interface", f"is not set, and {where} names no python-can "
                                         f"interface: {exc} (known: {known})") from exc
    except (ValueError, TypeError, configparser.Error) as exc:
        raise section.error(missing, f"is not set, and {where} cannot be read: "
                                     f"{str(exc).splitlines()[0]}") from exc
    if found is None:
        return given, ()
    bus = dict(given)
    taken = []
    for key in PYTHON_CAN_KEYS:
        if key not in given and found.get(key) not in (None, ""):
            bus[key] = found[key]
            taken.append(key)
    return bus, tuple(taken)


def parse_settings(table: Mapping[str, Any], context: Any) -> CanSettings:
    """The registry's settings parser of the ``can`` backend: ``[driver.can]``.

    Parameters
    ----------
    table
        The parsed ``[driver.can]`` table.
    context
        A :class:`~nsbc_rt.hardware.registry.SettingsContext` (the file, the key
        ``driver.can``, the loop rate).

    Raises
    ------
    ConfigError
        Naming the key and the file, for an unknown key or an impossible value.
    """
    return parse_can(Section(table, context.key, context.file), context.sample_rate_hz)
