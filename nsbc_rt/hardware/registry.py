"""Driver backends by name, and their settings (in the spirit of python-can's interfaces).

A backend is a :class:`~nsbc_rt.hardware.driver.Driver` subclass found by name:
first those registered at run time with :func:`register_backend`, then the
``nsbc_rt.drivers`` entry point group, then the builtin map (so ``sim`` and
``can`` work before the package is pip-installed).  A backend's module is
imported only when it is needed.

Each backend validates its own config table, ``[driver.<name>]`` (``[plant]``
for ``sim``, the simulated table), as python-can's buses validate their own
keyword arguments: :func:`parse_settings` hands the table to the backend's
settings parser, found the same way (a ``settings`` target given at
registration, the ``nsbc_rt.driver_settings`` entry point group, the builtin
map) or, failing those, the class's own :meth:`~nsbc_rt.hardware.driver.Driver`
``parse_settings`` classmethod.  A settings parser is a light module (the config
loader imports it for every command), the backend's class module may be heavy.

Nothing in the registry runs per sample.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from nsbc_rt.errors import ConfigError, DriverError

if TYPE_CHECKING:  # the ABC (and numpy) is imported when a backend is, not to parse a config
    from importlib.metadata import EntryPoint

    from nsbc_rt.hardware.driver import Driver

#: entry point group that lists driver backends (``name = "module:Class"``)
ENTRY_POINT_GROUP = "nsbc_rt.drivers"
#: entry point group that lists backends' settings parsers (``name = "module:function"``)
SETTINGS_GROUP = "nsbc_rt.driver_settings"

#: backends that work without installed entry points; imported lazily
BUILTIN_BACKENDS: dict[str, str] = {"sim": "nsbc_rt.drivers.sim.backend:SimPlantDriver",
                                    "can": "nsbc_rt.drivers.can.backend:CanDriver"}
#: their settings parsers (light modules: no numba, no python-can)
BUILTIN_SETTINGS: dict[str, str] = {"sim": "nsbc_rt.drivers.sim.settings:parse_settings",
                                    "can": "nsbc_rt.drivers.can.settings:parse_settings"}


@dataclass(frozen=True)
class SettingsContext:
    """What a backend's settings parser may check its table against.

    Attributes
    ----------
    file
        The config file, for error messages.
    key
        The table's name in the file (``driver.can``, ``plant``).
    sample_rate_hz
        The loop rate fs [Hz] (``[loop]``).
    system
        The linear parameters of table and specimen (``[system]``), or None.
    """

    file: str
    key: str
    sample_rate_hz: float
    system: Any = None


#: a settings parser: ``parse(table, context) -> settings`` (raises ConfigError naming the key)
SettingsParser = Callable[[Mapping[str, Any], SettingsContext], Any]

_registered: dict[str, type[Driver] | str] = {}
_registered_settings: dict[str, SettingsParser | str] = {}


def _check_target(name: str, target: Any, kind: str) -> None:
    if isinstance(target, str):
        module, _, attr = target.partition(":")
        if not module or not attr:
            raise DriverError(f"backend {name!r}: {kind} must be 'module:{kind}', not "
                              f"{target!r}")


def register_backend(name: str, target: type[Driver] | str,
                     settings: SettingsParser | str | None = None) -> None:
    """Register (or replace) a backend under ``name``.

    Parameters
    ----------
    name
        Backend name, as in ``[driver] backend``.
    target
        A :class:`Driver` subclass, or ``"module:Class"`` imported when needed.
        Registered backends take precedence over entry points and builtins.
    settings
        Its settings parser (a callable or ``"module:function"``); None: the
        class's ``parse_settings``.

    Raises
    ------
    DriverError
        If ``name`` is empty or a target is neither an object of the right kind
        nor a ``"module:attr"`` string.
    """
    from nsbc_rt.hardware.driver import Driver

    if not isinstance(name, str) or not name:
        raise DriverError(f"backend name must be a non-empty string, not {name!r}")
    _check_target(name, target, "Class")
    if not isinstance(target, str) and not (isinstance(target, type)
                                            and issubclass(target, Driver)):
        raise DriverError(f"backend {name!r}: target must be a Driver subclass or "
                          f"'module:Class', not {target!r}")
    if settings is not None:
        _check_target(name, settings, "function")
        if not isinstance(settings, str) and not callable(settings):
            raise DriverError(f"backend {name!r}: settings must be callable or "
                              f"'module:function', not {settings!r}")
        _registered_settings[name] = settings
    else:
        _registered_settings.pop(name, None)
    _registered[name] = target


def _entry_points(group: str) -> dict[str, EntryPoint]:
    # importlib.metadata costs ~25-40 ms to import: only when a backend is looked up, not
    # on every import of the config package (the client commands' start-up)
    from importlib import metadata

    return {ep.name: ep for ep in metadata.entry_points(group=group)}


def available_backends() -> list[str]:
    """Names of all known backends, sorted (nothing is imported)."""
    return sorted(set(BUILTIN_BACKENDS) | set(_entry_points(ENTRY_POINT_GROUP))
                  | set(_registered))


def _import_target(name: str, target: str) -> Any:
    module_name, _, attr_path = target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for attr in attr_path.split("."):
            obj = getattr(obj, attr)
    except Exception as exc:  # ImportError, AttributeError, or the module's own error
        raise DriverError(f"backend {name!r}: cannot import {target!r}: {exc}") from exc
    return obj


def _lookup(name: str, registered: Mapping[str, Any], group: str,
            builtin: Mapping[str, str]) -> Any:
    """The object registered for ``name`` (imported), or None if none is known."""
    if name in registered:
        target = registered[name]
        return _import_target(name, target) if isinstance(target, str) else target
    entry_points = _entry_points(group)
    if name in entry_points:
        try:
            return entry_points[name].load()
        except Exception as exc:
            raise DriverError(f"backend {name!r}: cannot load entry point "
                              f"{entry_points[name].value!r}: {exc}") from exc
    if name in builtin:
        return _import_target(name, builtin[name])
    return None


def backend_class(name: str) -> type[Driver]:
    """The Driver subclass registered under ``name`` (importing it if needed).

    Raises
    ------
    DriverError
        If no backend has that name (the message lists the known ones), its
        module cannot be imported (chained ``from`` the cause), or it is not
        a Driver subclass.
    """
    from nsbc_rt.hardware.driver import Driver

    cls = _lookup(name, _registered, ENTRY_POINT_GROUP, BUILTIN_BACKENDS)
    if cls is None:
        known = ", ".join(available_backends()) or "none"
        raise DriverError(f"unknown driver backend {name!r} (known backends: {known})")
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise DriverError(f"backend {name!r}: {cls!r} is not a Driver subclass")
    return cls


def parse_settings(name: str, table: Mapping[str, Any], context: SettingsContext) -> Any:
    """Validate backend ``name``'s config table into its settings object.

    Not real-time.  Imports only the backend's settings parser when it has one
    of its own (builtins, entry points, registrations), else its class.

    Raises
    ------
    ConfigError
        Raised by the backend, naming ``context.key``'s offending key and the
        file; or if ``name`` is no known backend.
    """
    if not isinstance(table, Mapping):
        raise ConfigError("must be a table", file=context.file, key=context.key)
    try:
        parser = _lookup(name, _registered_settings, SETTINGS_GROUP, BUILTIN_SETTINGS)
        if parser is None:
            parser = backend_class(name).parse_settings
    except DriverError as exc:
        raise ConfigError(str(exc), file=context.file, key=context.key) from exc
    return parser(table, context)


def open_driver(name: str, config: Any, **overrides: Any) -> Driver:
    """Open backend ``name`` for ``config``: construct it and :meth:`~Driver.configure` it.

    Not real-time: imports, constructs and configures the backend.  The
    returned driver is INACTIVE; use it as a context manager to close it.

    Raises
    ------
    DriverError
        See :func:`backend_class`; the backend may raise its own errors (e.g.
        :class:`~nsbc_rt.errors.ConfigError`, or a DriverError from configure).
    """
    driver = backend_class(name).from_config(config, **overrides)
    try:
        driver.configure()
    except BaseException:
        driver.close()
        raise
    return driver
