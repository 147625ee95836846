"""``[driver]``: which backend the daemon drives, and every backend's own settings.

The core knows one key, ``[driver] backend`` (default ``"sim"``, the in-process
simulated plant).  Each sub-table ``[driver.<name>]`` belongs to backend
``<name>`` and is validated by that backend's settings parser, found through
:func:`nsbc_rt.hardware.registry.parse_settings` (python-can's model: a bus
validates its own keyword arguments).  Every sub-table in the file is parsed,
not only the selected backend's, so that a misspelt key is an error whichever
backend runs.  The ``sim`` backend's table is ``[plant]`` (the simulated table
also runs behind other backends: ``nsbc-rt plant``), never ``[driver.sim]``.
Not real-time: validated once into a frozen dataclass.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from nsbc_rt.config.section import Section
from nsbc_rt.hardware.registry import SettingsContext, available_backends, parse_settings

__all__ = ["DEFAULT_BACKEND", "SIM_BACKEND", "DriverConfig", "parse_driver"]

#: the backend of the simulated plant; its settings are ``[plant]``
SIM_BACKEND = "sim"
#: ``[driver] backend`` when the file does not name one
DEFAULT_BACKEND = SIM_BACKEND


@dataclass(frozen=True)
class DriverConfig:
    """``[driver]``: the daemon's backend and the validated settings of each backend.

    Attributes
    ----------
    backend
        The backend the daemon opens (``nsbc_rt.hardware.registry.open_driver``).
    settings
        Read-only map from backend name to the object its settings parser
        returned (``can``: :class:`nsbc_rt.drivers.can.settings.CanSettings`):
        one entry per ``[driver.<name>]`` table of the file, one for the
        selected backend (its defaults when it has no table), and ``sim``'s,
        which is the config's ``plant`` (``[plant]``).
    """

    backend: str = DEFAULT_BACKEND
    settings: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

    def settings_of(self, name: str) -> Any:
        """Backend ``name``'s validated settings, or None if the config has none for it."""
        return self.settings.get(name)


def parse_driver(section: Section, sample_rate_hz: float, system: Any,
                 plant: Any) -> DriverConfig:
    """Validate ``[driver]`` and hand each ``[driver.<name>]`` to backend ``<name>``.

    Parameters
    ----------
    section
        The ``[driver]`` table (``{}`` when the file has none).
    sample_rate_hz
        The loop rate fs [Hz], for the backends' checks.
    system
        The ``[system]`` parameters (or None), for the backends' checks.
    plant
        The ``sim`` backend's validated ``[plant]``.

    Raises
    ------
    ConfigError
        Naming the key and the file: ``driver.backend`` naming no known backend,
        a ``[driver.sim]`` table, a key that is no backend's table, or whatever
        a backend's parser refuses (``driver.can.bitrate``...).
    """
    backend = section.string("backend", DEFAULT_BACKEND)
    known = available_backends()
    if backend not in known:
        raise section.error("backend", f"names no driver backend: {backend!r} (known "
                                       f"backends: {', '.join(known) or 'none'})")
    settings: dict[str, Any] = {SIM_BACKEND: plant}
    for name in sorted(set(section.data) - {"backend"}):
        value = section.raw(name)
        if name == SIM_BACKEND:
            raise section.error(name, "is not a known key: the sim backend's table is [plant] "
                                      "(the simulated table), not [driver.sim]")
        if not isinstance(value, Mapping):
            raise section.error(name, "is not a known key ([driver] takes backend and one "
                                      "[driver.NAME] table of settings per backend)")
        settings[name] = _parse_backend(section, name, value, sample_rate_hz, system)
    if backend not in settings:
        settings[backend] = _parse_backend(section, backend, {}, sample_rate_hz, system)
    section.finish()
    return DriverConfig(backend=backend, settings=MappingProxyType(settings))


def _parse_backend(section: Section, name: str, table: Mapping[str, Any],
                   sample_rate_hz: float, system: Any) -> Any:
    """Backend ``name``'s settings from its table (the registry finds its parser)."""
    context = SettingsContext(file=section.file, key=f"{section.key}.{name}",
                              sample_rate_hz=sample_rate_hz, system=system)
    return parse_settings(name, table, context)
