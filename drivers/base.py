"""Driver abstraction and backend registry (in the spirit of python-can's ``BusABC``).

A :class:`Driver` connects the real-time loop to a shake table, real or
simulated.  The loop's whole contract with it is::

    with open_driver("sim", **options) as driver:
        while running:
            measurement = driver.read()   # sample k at t = k T
            driver.write(drive_m)         # u[k], held until (k + 1) T

``read`` returns the driver's own preallocated measurement array laid out by the
``MEAS_*`` constants below; it stays valid until the next ``read``.

Backends are found by name through :func:`open_driver`: first those registered
at run time with :func:`register_backend`, then the ``nsbc_rt.drivers`` entry
point group, then a builtin fallback map (so ``"sim"`` works before the package
is pip-installed).  A backend's module is imported only when it is opened.
Nothing in the registry runs per sample.
"""

from __future__ import annotations

import abc
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from types import TracebackType
from typing import Any, ClassVar

import numpy as np

from nsbc_rt.errors import DriverError

# --------------------------------------------------------------------------- measurement layout
#: table acceleration [m/s^2]
MEAS_TABLE_ACCEL = 0
#: table displacement [m]
MEAS_TABLE_DISP = 1
#: sample counter k of the measurement (t = k T), stored as a float [-]
MEAS_SAMPLE = 2
#: bit flags (``STATUS_*``), stored as a float [-]
MEAS_STATUS = 3
#: length of the measurement array
MEASUREMENT_SIZE = 4

#: the table reached its stroke limit during the last sample period (other bits reserved)
STATUS_STROKE_LIMIT = 1
#: the reading is a bridged (predicted) sample: its sensor data did not arrive in time
STATUS_BRIDGED = 2
#: redundant sensors of the reading disagree (e.g. the two accelerometers of the CAN gateway)
STATUS_SENSOR_DISAGREE = 4
#: the table's gateway reports a fault (its watchdog latched, output ramping to zero)
STATUS_GATEWAY_FAULT = 8

#: entry point group that lists driver backends (``name = "module:Class"``)
ENTRY_POINT_GROUP = "nsbc_rt.drivers"

#: backends that work without installed entry points; imported lazily
BUILTIN_BACKENDS: dict[str, str] = {"sim": "drivers.sim.backend:SimPlantDriver",
                                    "can": "drivers.can.backend:CanDriver"}


# --------------------------------------------------------------------------- compiled I/O
@dataclass(frozen=True)
class CompiledIo:
    """A driver's ``read``/``write`` as one compiled kernel (see :meth:`Driver.compiled_io`).

    Attributes
    ----------
    advance
        numba-compiled ``advance(buffer, sample, drive_m)``: what ``write``
        does for sample ``sample`` (hold u = ``drive_m`` [m], move on to the
        next sample), after which ``measurement`` holds the next reading.
    buffer
        float64 array that ``advance`` works on (the driver's own state).
    measurement
        float64[MEASUREMENT_SIZE]: what ``read`` returns (layout ``MEAS_*``).
    sample
        The driver's current sample (the ``sample`` of the next ``advance``).
    budget
        How many samples ``advance`` may do from now before the driver needs
        its Python side again (0: call ``write`` for the next one).
    commit
        ``commit(n, last_drive_m)``: tell the driver that ``advance`` did ``n``
        samples, the last with ``last_drive_m``.
    """

    advance: Callable[..., None]
    buffer: np.ndarray
    measurement: np.ndarray
    sample: Callable[[], int]
    budget: Callable[[], int]
    commit: Callable[[int, float], None]


# --------------------------------------------------------------------------- the ABC
class Driver(abc.ABC):
    """A shake table seen by the real-time loop: one measurement in, one drive out.

    Subclasses implement :meth:`read`, :meth:`write` and optionally
    :meth:`_close` and :meth:`mark_run_start`.  After :meth:`close`, ``read``
    and ``write`` raise :class:`~nsbc_rt.errors.DriverError`; this is enforced
    here (the methods are shadowed on the instance), so subclasses need no
    per-call check.

    Attributes
    ----------
    sample_rate_hz
        Sample rate fs of the loop [Hz]; the sample period is T = 1/fs [s].
    hardware_paced
        True if :meth:`read` blocks until the hardware delivers the next
        sample (the driver sets the pace); False if the loop must pace itself.
    """

    hardware_paced: ClassVar[bool] = False
    sample_rate_hz: float
    _closed: bool = False

    def __init__(self, sample_rate_hz: float) -> None:
        self.sample_rate_hz = float(sample_rate_hz)
        self._closed = False

    @abc.abstractmethod
    def read(self) -> np.ndarray:
        """The measurement of the current sample.

        Real-time: no allocation, logging or I/O; returns the driver's own
        preallocated float64 array of ``MEASUREMENT_SIZE`` (layout ``MEAS_*``),
        valid until the next ``read``.  A hardware-paced driver blocks until
        the next sample arrives (and raises
        :class:`~nsbc_rt.errors.DriverTimeoutError` if it does not).

        Raises
        ------
        DriverError
            If the driver is closed.
        """

    @abc.abstractmethod
    def write(self, drive_m: float) -> None:
        """Send the drive u[k] [m] for the current sample.

        Real-time: no allocation, logging or I/O beyond the backend's own
        transport.

        Raises
        ------
        DriverError
            If the driver is closed.
        """

    def mark_run_start(self) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """A run starts with the sample whose measurement :meth:`read` just returned.

        The hard loop calls this once per run, while handling the start
        command, after that sample's ``read`` and before its ``write``.  The
        default does nothing; the ``sim`` backend uses it to time its injected
        faults from the run start (``[plant.faults] time_base = "run"``).  A
        hardware backend might timestamp or trigger a recorder here.  Not per
        sample, but called inside the paced loop: it must return within
        well under a sample period (no I/O that can block).
        """

    def statistics(self) -> dict[str, Any]:
        """The backend's counters (frames, gaps, errors...), for the run's log.

        Not per sample: the hard loop calls it at the end of a run.  The default
        has none.
        """
        return {}

    def prewarm(self) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """Touch the code and data the next :meth:`write` uses, changing nothing.

        The hard loop may call this shortly before each deadline (``[realtime]
        prewarm_ns``), so that the timed cycle that follows does not start with
        cold caches.  It must leave every observable state of the driver as it
        was.  The default does nothing.  Real-time: no allocation, no I/O.
        """

    def compiled_io(self) -> CompiledIo | None:
        """The driver's per-sample I/O as a compiled kernel, or None (the default).

        A driver whose ``read``/``write`` are themselves a compiled kernel on
        its own buffers (the simulated plant) may return a :class:`CompiledIo`;
        the hard loop then runs whole stretches of RUNNING samples without the
        interpreter (:mod:`nsbc_rt.rt.compiled_cycle`).  Drivers with real I/O
        (CAN) return None and are called through ``read``/``write``.  Not per
        sample: asked once per run.
        """
        return None

    def _close(self) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """Release the backend's resources; called once by :meth:`close`."""

    def close(self) -> None:
        """Close the driver; idempotent.  Later ``read``/``write`` raise DriverError."""
        if self._closed:
            return
        self._closed = True
        # shadow the per-sample methods on the instance: zero cost while open
        self.read = self._read_closed  # type: ignore[method-assign]
        self.write = self._write_closed  # type: ignore[method-assign]
        self._close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has been called."""
        return self._closed

    def _read_closed(self) -> np.ndarray:
        raise DriverError(f"{type(self).__name__}: read() on a closed driver")

    def _write_closed(self, drive_m: float) -> None:
        raise DriverError(f"{type(self).__name__}: write() on a closed driver")

    def __enter__(self) -> Driver:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.sample_rate_hz:g} Hz {state}>"


# --------------------------------------------------------------------------- registry
_registered: dict[str, type[Driver] | str] = {}


def register_backend(name: str, target: type[Driver] | str) -> None:
    """Register (or replace) a backend under ``name``.

    Parameters
    ----------
    name
        Backend name used by :func:`open_driver`.
    target
        A :class:`Driver` subclass, or ``"module:Class"`` imported when opened.
        Registered backends take precedence over entry points and builtins.

    Raises
    ------
    DriverError
        If ``name`` is empty or ``target`` is neither a Driver subclass nor a
        ``"module:Class"`` string.
    """
    if not isinstance(name, str) or not name:
        raise DriverError(f"backend name must be a non-empty string, not {name!r}")
    if isinstance(target, str):
        module, _, attr = target.partition(":")
        if not module or not attr:
            raise DriverError(f"backend {name!r}: target must be 'module:Class', not {target!r}")
    elif not (isinstance(target, type) and issubclass(target, Driver)):
        raise DriverError(f"backend {name!r}: target must be a Driver subclass or "
                          f"'module:Class', not {target!r}")
    _registered[name] = target


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def available_backends() -> list[str]:
    """Names of all known backends, sorted (nothing is imported)."""
    return sorted(set(BUILTIN_BACKENDS) | set(_entry_points()) | set(_registered))


def _import_target(name: str, target: str) -> Any:
    module_name, _, attr_path = target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for attr in attr_path.split("."):
            obj = getattr(obj, attr)
    except Exception as exc:  # ImportError, AttributeError, or the module's own error
        raise DriverError(f"backend {name!r}: cannot import {target!r}: {exc}") from exc
    return obj


def backend_class(name: str) -> type[Driver]:
    """The Driver subclass registered under ``name`` (importing it if needed).

    Raises
    ------
    DriverError
        If no backend has that name (the message lists the known ones), its
        module cannot be imported (chained ``from`` the cause), or it is not
        a Driver subclass.
    """
    entry_points = _entry_points()
    if name in _registered:
        target = _registered[name]
        cls = _import_target(name, target) if isinstance(target, str) else target
    elif name in entry_points:
        try:
            cls = entry_points[name].load()
        except Exception as exc:
            raise DriverError(f"backend {name!r}: cannot load entry point "
                              f"{entry_points[name].value!r}: {exc}") from exc
    elif name in BUILTIN_BACKENDS:
        cls = _import_target(name, BUILTIN_BACKENDS[name])
    else:
        known = ", ".join(available_backends()) or "none"
        raise DriverError(f"unknown driver backend {name!r} (known backends: {known})")
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise DriverError(f"backend {name!r}: {cls!r} is not a Driver subclass")
    return cls


def open_driver(name: str, **kwargs: Any) -> Driver:
    """Open the backend called ``name`` with keyword options ``kwargs``.

    Not real-time: imports and constructs the backend.

    Raises
    ------
    DriverError
        See :func:`backend_class`; the backend's constructor may raise its own
        errors (e.g. :class:`~nsbc_rt.errors.ConfigError`).
    """
    return backend_class(name)(**kwargs)
