"""Talking to a running daemon: Zenoh sessions and command requests.

The daemon listens on ``tcp/127.0.0.1:<port>`` by default (multicast scouting
off, see :mod:`nsbc_rt.service.zenoh_config`); clients connect there and send
queries to ``nsbc/<rig>/cmd/<name>``.  Every reply is a JSON object with
``ok`` and, on refusal, ``error``.  Nothing here runs in the real-time loop.

A client needs only the config's ``[daemon]`` table (:func:`read_daemon_config`),
and this module imports no numpy: ``nsbc-rt status``, ``stop``, ``abort`` ... start
in a fraction of a second.
"""

from __future__ import annotations

import json
import time
import tomllib
from pathlib import Path

from nsbc_rt.config.section import Section
from nsbc_rt.config.service import DaemonConfig, parse_daemon
from nsbc_rt.errors import ConfigError, NsbcError
from nsbc_rt.service.zenoh_session import close_session


class DaemonUnreachableError(NsbcError, ConnectionError):
    """No daemon answered."""


class CommandRefusedError(NsbcError, RuntimeError):
    """The daemon refused a command (the message says why)."""

    exit_code = 2


def read_daemon_config(path: str | Path) -> DaemonConfig:
    """The ``[daemon]`` table of config file ``path``, validated (defaults: DaemonConfig's).

    Only that table is read and checked (by the loader's own
    :func:`~nsbc_rt.config.service.parse_daemon`): a client needs the daemon's
    address and rig name, and a ``stop`` or ``abort`` must not be refused for a
    mistake elsewhere in a file the running daemon read long ago.

    Raises
    ------
    ConfigError
        If the file is missing, is not TOML, or its ``[daemon]`` table is invalid.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read config: {exc.strerror}", file=str(path)) from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"not valid TOML: {exc}", file=str(path)) from exc
    return parse_daemon(Section(data.get("daemon", {}), "daemon", str(path)))


def daemon_session(daemon: DaemonConfig):
    """The daemon's Zenoh session: listens on its configured endpoint."""
    import zenoh

    from nsbc_rt.service.zenoh_config import listen_config, load_zenoh_config

    if daemon.zenoh:
        config = load_zenoh_config(daemon.zenoh, allow_remote=daemon.allow_remote)
    else:
        config = listen_config(daemon.port)
    return zenoh.open(config)


def client_session(daemon: DaemonConfig):
    """A client's Zenoh session, connected to the daemon's endpoint."""
    import zenoh

    from nsbc_rt.service.zenoh_config import client_config_for

    return zenoh.open(client_config_for(daemon))


class DaemonClient:
    """Send commands to the daemon of ``daemon.rig``.

    Parameters
    ----------
    daemon
        The ``[daemon]`` section of the config the daemon runs with.
    """

    def __init__(self, daemon: DaemonConfig, wait_s: float = 0.0):
        self.daemon = daemon
        self.session = None
        deadline = time.monotonic() + wait_s
        while True:  # with wait_s > 0: until the daemon answers a status query
            try:
                self.session = client_session(daemon)
                if wait_s > 0:
                    self.request("status", timeout_s=max(1.0, min(5.0, wait_s)))
                return
            except Exception as exc:  # zenoh raises its own error types
                self.close()
                if time.monotonic() > deadline:
                    if isinstance(exc, NsbcError):
                        raise
                    raise DaemonUnreachableError(
                        f"cannot reach the nsbc-rt daemon of rig {daemon.rig!r} on port "
                        f"{daemon.port}: {exc}") from exc
                time.sleep(0.5)

    def request(self, name: str, payload: bytes = b"", timeout_s: float = 30.0) -> dict:
        """Send command ``name``; return the reply, or raise if refused/unanswered.

        Raises
        ------
        DaemonUnreachableError
            If no daemon replied within ``timeout_s``.
        CommandRefusedError
            If the daemon refused the command.
        """
        key = f"nsbc/{self.daemon.rig}/cmd/{name}"
        replies = self.session.get(key, payload=payload or None, timeout=timeout_s)
        for reply in replies:
            if reply.ok is None:
                continue
            answer = json.loads(reply.ok.payload.to_bytes())
            if not answer.get("ok"):
                raise CommandRefusedError(f"{name} refused: {answer.get('error')}")
            return answer
        raise DaemonUnreachableError(
            f"no nsbc-rt daemon answered {key} within {timeout_s:g} s (is "
            f"`nsbc-rt daemon` running for rig {self.daemon.rig!r} on port "
            f"{self.daemon.port}?)")

    def close(self) -> None:
        """Close the session (idempotent)."""
        if self.session is not None:
            close_session(self.session)
            self.session = None

    def __enter__(self) -> DaemonClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
