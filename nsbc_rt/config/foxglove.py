"""``[foxglove]``: the settings of ``nsbc-rt foxglove``, the live view's WebSocket server.

Not real-time: validated once into a frozen dataclass.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from nsbc_rt.config.section import Section

#: the highest viewer rate [Hz] (Foxglove's plots gain nothing above a few hundred Hz)
MAX_RATE_HZ = 1000.0
#: the largest per-client queue of the WebSocket server [messages]
MAX_BACKLOG = 1_000_000


@dataclass(frozen=True)
class FoxgloveConfig:
    """The live view's server settings (``[foxglove]``).

    Attributes
    ----------
    host
        Address the WebSocket server binds to: a loopback address (127.0.0.0/8,
        ``::1``, ``localhost``) unless ``allow_remote`` is true.
    port
        TCP port of the server [-]; 0 takes a free port (the server prints it).
    rate_hz
        Messages per second of the plot channel [Hz]: one sample in
        ``D = round(fs / rate_hz)`` (at least 1) is sent.
    backlog
        Messages the server queues per client before it drops that client's oldest
        [messages] (the SDK's ``message_backlog_size``).
    allow_remote
        Allow ``host`` beyond loopback (an explicit choice; SSH port forwarding
        needs no such change, see docs/FOXGLOVE.md).
    """

    host: str = "127.0.0.1"
    port: int = 8765
    rate_hz: float = 100.0
    backlog: int = 1024
    allow_remote: bool = False


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and the addresses of 127.0.0.0/8 and ``::1``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_foxglove(fx: Section) -> FoxgloveConfig:
    """Validate ``[foxglove]`` (defaults: :class:`FoxgloveConfig`'s)."""
    d = FoxgloveConfig()
    config = FoxgloveConfig(
        host=fx.string("host", d.host, max_length=255),
        port=fx.integer("port", d.port, minimum=0, maximum=65535),
        rate_hz=fx.positive("rate_hz", d.rate_hz, maximum=MAX_RATE_HZ, unit="Hz"),
        backlog=fx.integer("backlog", d.backlog, minimum=1, maximum=MAX_BACKLOG),
        allow_remote=fx.boolean("allow_remote", d.allow_remote),
    )
    if not config.host:
        raise fx.error("host", "must not be empty")
    if not config.allow_remote and not is_loopback(config.host):
        raise fx.error("host", f"{config.host!r} is not a loopback address; set "
                               "allow_remote = true to serve beyond this machine")
    fx.finish()
    return config
