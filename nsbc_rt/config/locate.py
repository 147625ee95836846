"""Which config file a command reads: one search order for every ``nsbc-rt`` command.

The first of these that applies is used:

1. ``--config PATH`` on the command line;
2. ``$NSBC_RT_CONFIG``, when it is set and not empty;
3. ``./nsbc-rt.toml`` in the current directory (a rig's own folder);
4. ``$XDG_CONFIG_HOME/nsbc-rt/nsbc-rt.toml`` (``~/.config/nsbc-rt/nsbc-rt.toml`` when
   ``XDG_CONFIG_HOME`` is not set), the user's config;
5. ``/etc/nsbc-rt/nsbc-rt.toml``, where the systemd install puts the service's config
   (``systemd/nsbc-rt.service`` runs ``nsbc-rt daemon --config /etc/nsbc-rt/nsbc-rt.toml``);
6. ``./configs/paper-sim.toml``, the repository's example: the last fallback, so the
   README's commands work from a checkout.

A path that is named (``--config``, ``$NSBC_RT_CONFIG``) must exist: a typo is an
error, never a silent fall-through to the next place.  Steps 3-6 are tried in order,
and the first existing file wins.  When nothing is found, the error names every
place that was searched.

Only :mod:`os` and :mod:`pathlib` are used (no TOML, no dataclasses, no typing, no
numpy): the client commands resolve their config before they contact the daemon.
Nothing here runs per sample.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

from nsbc_rt.config.record import Record
from nsbc_rt.errors import ConfigError

#: the environment variable that names the config file
ENV_VAR = "NSBC_RT_CONFIG"
#: the file name looked for in the current directory and the config folders
FILE_NAME = "nsbc-rt.toml"
#: the service's config, as installed by the README's systemd steps
SYSTEM_CONFIG = Path("/etc/nsbc-rt") / FILE_NAME
#: the repository's example config, relative to the current directory: the last fallback
CHECKOUT_CONFIG = Path("configs") / "paper-sim.toml"

#: where the config is looked for without ``--config``, in words (``--config``'s help)
DEFAULT_SEARCH = (f"${ENV_VAR} if it is set, else the first that exists of ./{FILE_NAME}, "
                  f"$XDG_CONFIG_HOME/nsbc-rt/{FILE_NAME} (~/.config/nsbc-rt/{FILE_NAME}), "
                  f"{SYSTEM_CONFIG} and ./{CHECKOUT_CONFIG} (a checkout's example)")
#: the whole search order in words (``nsbc-rt --help``)
SEARCH_ORDER = f"--config FILE, else {DEFAULT_SEARCH}"


class ConfigNotFoundError(ConfigError, FileNotFoundError):
    """No config file where one was named or searched (the message lists the places)."""


class Place(Record):
    """One place of the search: where it comes from and the file it names.

    An immutable, typed :class:`~nsbc_rt.config.record.Record`, not a dataclass: the
    client commands find their config before they contact the daemon, without
    :mod:`dataclasses` or :mod:`typing`.

    Attributes
    ----------
    source
        ``--config``, ``$NSBC_RT_CONFIG``, ``current directory``, ``user config``,
        ``system config`` or ``checkout example``.
    path
        The file, as it is opened (relative paths are relative to the current
        directory), or None when the source does not apply (no ``--config``,
        ``$NSBC_RT_CONFIG`` unset).
    """

    __slots__ = ("source", "path")
    source: str
    path: Path | None

    def __init__(self, source: str, path: Path | None) -> None:
        self._set(locals())

    @property
    def shown(self) -> str:
        """The place in a message: ``--config FILE``, ``$NSBC_RT_CONFIG=FILE``, a path
        (``./`` before a relative one), ``$NSBC_RT_CONFIG (not set)``."""
        if self.path is None:
            return f"{self.source} (not {'set' if self.source.startswith('$') else 'given'})"
        if self.source == "--config":
            return f"--config {self.path}"
        if self.source.startswith("$"):
            return f"{self.source}={self.path}"
        return str(self.path) if self.path.is_absolute() else f"./{self.path}"


def places(given: str | os.PathLike | None = None, *, env: Mapping[str, str] | None = None,
           system_config: Path | None = None) -> list[Place]:
    """Every place of the search, in order (nothing is opened or checked).

    Parameters
    ----------
    given
        The ``--config`` argument, or None.
    env
        The environment (default :data:`os.environ`).
    system_config
        The system-wide file (None: :data:`SYSTEM_CONFIG`, read when called).
    """
    env = os.environ if env is None else env
    system_config = SYSTEM_CONFIG if system_config is None else Path(system_config)
    named = env.get(ENV_VAR) or None
    xdg = env.get("XDG_CONFIG_HOME") or None
    if xdg is None:
        home = env.get("HOME") or None
        xdg_path = Path(home) / ".config" if home else Path.home() / ".config"
    else:
        xdg_path = Path(xdg)
    return [Place("--config", None if given is None else Path(given)),
            Place(f"${ENV_VAR}", None if named is None else Path(named)),
            Place("current directory", Path(FILE_NAME)),
            Place("user config", xdg_path / "nsbc-rt" / FILE_NAME),
            Place("system config", system_config),
            Place("checkout example", CHECKOUT_CONFIG)]


def search(given: str | os.PathLike | None = None, *, env: Mapping[str, str] | None = None,
           system_config: Path | None = None) -> tuple[Place | None, list[Place]]:
    """The place that decides, and every place of the search; never raises.

    Returns
    -------
    chosen, searched
        ``chosen`` is the first place that applies: a named one (``--config``,
        ``$NSBC_RT_CONFIG``) whether or not its file exists, else the first
        existing file of the others; None when none exists.  ``searched`` lists
        the places looked at, up to and including ``chosen``.
    """
    all_places = places(given, env=env, system_config=system_config)
    searched: list[Place] = []
    for place in all_places:
        searched.append(place)
        if place.path is None:
            continue
        if place.source in ("--config", f"${ENV_VAR}") or place.path.is_file():
            return place, searched
    return None, searched


def locate_config(given: str | os.PathLike | None = None, *,
                  env: Mapping[str, str] | None = None,
                  system_config: Path | None = None) -> Path:
    """The config file a command reads (see the module's search order).

    Parameters
    ----------
    given
        The ``--config`` argument, or None.
    env, system_config
        As in :func:`places`.

    Returns
    -------
    Path
        The file, as named (``--config``, ``$NSBC_RT_CONFIG``) or as found
        (``nsbc-rt.toml`` and ``configs/paper-sim.toml`` relative to the current
        directory, the others absolute).

    Raises
    ------
    ConfigNotFoundError
        If a named file is not a file, or no place of the search has one; the
        message names every place searched.
    """
    chosen, _ = search(given, env=env, system_config=system_config)
    if chosen is not None and chosen.path.is_file():
        return chosen.path
    env_place, *files = places(None, env=env, system_config=system_config)[1:]
    listed = ", ".join(place.shown for place in files)
    if chosen is None:
        raise ConfigNotFoundError(
            f"no config file: ${ENV_VAR} is not set and none of {listed} exists (the "
            f"current directory is {Path.cwd()}); pass --config FILE or set ${ENV_VAR}")
    what = "is a directory, not a file" if chosen.path.is_dir() else "does not exist"
    instead = (f"{env_place.shown}, {listed}" if chosen.source == "--config" else listed)
    raise ConfigNotFoundError(
        f"{chosen.shown} {what} (the current directory is {Path.cwd()}); without it the "
        f"config is looked for in {instead}")
