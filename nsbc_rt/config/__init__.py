"""Configuration: TOML files validated into frozen dataclasses, and where the file is.

The loader is :mod:`nsbc_rt.config.loader` (:func:`load_config`, :func:`parse_config`,
:class:`Config` and the layout of a config file); each section's own types live in a
module of this package (``[daemon]`` in :mod:`~nsbc_rt.config.daemon`, ``[realtime]``
in :mod:`~nsbc_rt.config.service`, ``[safety]``, ``[driver]``, ``[preflight]``,
``[foxglove]``), and :mod:`~nsbc_rt.config.locate` finds the file a command reads.

This package imports none of them itself: a name of :data:`__all__` (or any other
public name of the loader) is imported from its module the first time it is used
(PEP 562), so ``from nsbc_rt.config import load_config, Config`` works as it
always has, while ``import nsbc_rt.config.locate`` or ``nsbc_rt.config.daemon``
costs only what those modules use: the client commands (``nsbc-rt status``,
``stop``, ``abort`` ...) never import the whole loader.  Nothing here runs per
sample.
"""

from __future__ import annotations

import importlib
import importlib.util

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (about 3 ms at start-up)
if TYPE_CHECKING:  # what a type checker sees; at run time __getattr__ imports them
    from typing import Any

    from nsbc_rt.config.constants import GRAVITY_MPS2
    from nsbc_rt.config.daemon import DaemonConfig
    from nsbc_rt.config.driver import DriverConfig
    from nsbc_rt.config.foxglove import FoxgloveConfig
    from nsbc_rt.config.loader import (
        CONTROLLER_MODES,
        OPEN_LOOP_MODE,
        CaseConfig,
        Config,
        ControllerConfig,
        MetricsConfig,
        ModelSpec,
        PhysicalModelSpec,
        ReferenceConfig,
        Storey,
        SystemParams,
        TransferFunctionModelSpec,
        load_config,
        parse_config,
    )
    from nsbc_rt.config.preflight import PREFLIGHT_PLANTS, PreflightConfig
    from nsbc_rt.config.safety import SupervisorLimits
    from nsbc_rt.config.service import RealtimeConfig

__all__ = [
    "CONTROLLER_MODES", "GRAVITY_MPS2", "OPEN_LOOP_MODE", "CaseConfig", "Config",
    "ControllerConfig", "DaemonConfig", "DriverConfig", "FoxgloveConfig", "MetricsConfig",
    "ModelSpec", "PREFLIGHT_PLANTS", "PhysicalModelSpec", "PreflightConfig",
    "RealtimeConfig", "ReferenceConfig", "Storey", "SupervisorLimits", "SystemParams",
    "TransferFunctionModelSpec", "load_config", "parse_config",
]

#: the names defined outside the loader, and the module of each (the rest: the loader's)
_OWNERS = {
    "GRAVITY_MPS2": "constants",
    "DaemonConfig": "daemon",
    "DriverConfig": "driver",
    "FoxgloveConfig": "foxglove",
    "PREFLIGHT_PLANTS": "preflight",
    "PreflightConfig": "preflight",
    "SupervisorLimits": "safety",
    "RealtimeConfig": "service",
}


def __getattr__(name: str) -> Any:
    """Import ``name`` from the module that defines it (PEP 562), once.

    A name of :data:`_OWNERS` comes from its own module, any other public name
    from :mod:`~nsbc_rt.config.loader`.  A private name or the name of a
    submodule raises :class:`AttributeError`, so that ``from nsbc_rt.config
    import locate`` imports the submodule alone.
    """
    owner = _OWNERS.get(name)
    missing = AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if owner is None:
        if name.startswith("_") or importlib.util.find_spec(f"{__name__}.{name}"):
            raise missing
        owner = "loader"
    try:
        value = getattr(importlib.import_module(f"{__name__}.{owner}"), name)
    except AttributeError:
        raise missing from None
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
