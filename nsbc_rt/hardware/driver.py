"""The driver ABC: a shake table seen by the real-time loop, with its lifecycle.

A :class:`Driver` connects the executor to a table, real or simulated, in the
manner of a ros2_control hardware component.  Its lifecycle::

    UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE
                                   ^  <--deactivate--    |
                                   |                     |
            any state --close--> FINALIZED (deactivates first if ACTIVE)

and, in every configured state, the cycle::

    measurement = driver.read()   # sample k at t = k T
    driver.write(drive_m)         # u[k], held until (k + 1) T

The loop reads and writes every sample from ``configure`` to ``close``; outside
ACTIVE it writes exactly zero.  ``activate`` is the hard loop's ARM (a backend
enables its amplifier, starts a hardware watchdog, checks an interlock, and
raises :class:`~nsbc_rt.errors.DriverError` to refuse); ``deactivate`` comes
once the table rests at zero drive (DISARM, the end of a ramp-down, a FAULT
after its ramp) and leaves the hardware commanded to zero.

Each transition has its real-time contract in its docstring.  ``read`` returns
the driver's own preallocated measurement array laid out by the ``MEAS_*``
constants below; it stays valid until the next ``read``.  Before
:meth:`Driver.configure` and after :meth:`Driver.close`, ``read`` and ``write``
raise (the methods are shadowed on the instance, so the per-sample calls carry
no state check).
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, ClassVar

import numpy as np

from nsbc_rt.errors import ConfigError, DriverError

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
#: an interlock of the table is open (emergency stop, amplifier not ready)
STATUS_INTERLOCK = 16
#: the bits that mean the table no longer follows the drive: a ``DRIVER_FAULT`` while
#: the table moves (the executor checks them every sample)
STATUS_FATAL_MASK = STATUS_GATEWAY_FAULT | STATUS_INTERLOCK


class Lifecycle(enum.Enum):
    """Where a driver is in its lifecycle (see the module docstring)."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


# --------------------------------------------------------------------------- compiled I/O
@dataclass(frozen=True)
class CompiledIo:
    """A driver's ``read``/``write`` as one compiled kernel (see :meth:`Driver.compiled_io`).

    Attributes
    ----------
    advance
        A C-callable kernel (a numba ``cfunc`` of signature
        :data:`nsbc_rt.rt.compiled_cycle.IO_SIGNATURE`: ``advance(buffer,
        buffer_len, record, record_rows, record_cols, sample, drive_m)``): what
        ``write`` does for sample ``sample`` (hold u = ``drive_m`` [m], move on
        to the next sample, and store the sample in ``record`` if it has a row
        for it), after which ``measurement`` holds the next reading.
    buffer
        float64 C-contiguous array that ``advance`` works on (the driver's own state).
    record
        float64 C-contiguous 2-D array of the driver's recording (zero rows: none).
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
    record: np.ndarray
    measurement: np.ndarray
    sample: Callable[[], int]
    budget: Callable[[], int]
    commit: Callable[[int, float], None]


# --------------------------------------------------------------------------- the ABC
class Driver(abc.ABC):
    """A shake table seen by the real-time loop: one measurement in, one drive out.

    Subclasses implement :meth:`read`, :meth:`write` and :meth:`from_config`, and
    optionally the lifecycle hooks :meth:`_on_configure`, :meth:`_on_activate`,
    :meth:`_on_deactivate` and :meth:`_on_close`.  The public transitions
    (:meth:`configure`, :meth:`activate`, :meth:`deactivate`, :meth:`close`)
    check the lifecycle here, so the hooks need not.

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

    def __init__(self, sample_rate_hz: float) -> None:
        rate = float(sample_rate_hz)
        if not rate > 0.0:
            raise DriverError(f"{type(self).__name__}: sample rate must be > 0 Hz, "
                              f"not {sample_rate_hz!r}")
        self.sample_rate_hz = rate
        self._lifecycle = Lifecycle.UNCONFIGURED
        #: completed activations and deactivations since construction [-]
        self.activations = 0
        self.deactivations = 0
        # shadow the per-sample methods until configured: zero cost once they are
        self.read = self._read_unavailable  # type: ignore[method-assign]
        self.write = self._write_unavailable  # type: ignore[method-assign]

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> Driver:
        """The backend for a loaded config (not yet configured).

        ``config`` is a :class:`nsbc_rt.config.Config`; the backend takes what it
        needs from it (the loop rate, its own validated ``[driver.<name>]``
        settings in ``config.driver.settings``, ...).  ``overrides`` are
        backend-specific keyword options (a recording length, a kernel, an open
        bus for tests).  Not real-time.
        """
        raise DriverError(f"backend {cls.__name__} cannot be opened from a config")

    @classmethod
    def parse_settings(cls, table: Any, context: Any) -> Any:
        """Validate the backend's config table (see :mod:`nsbc_rt.hardware.registry`).

        The default accepts only an empty table and has no settings (None);
        a backend with options overrides it, or registers a light parser.  Not
        real-time.

        Raises
        ------
        ConfigError
            Naming the first key of a non-empty table and the file.
        """
        if table:
            first = sorted(table)[0]
            raise ConfigError(f"is not a known key (backend {cls.__name__} has no options)",
                              file=context.file, key=f"{context.key}.{first}")
        return None

    # ------------------------------------------------------------------ per sample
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
            If the driver is not configured or is closed.
        """

    @abc.abstractmethod
    def write(self, drive_m: float) -> None:
        """Send the drive u[k] [m] for the current sample.

        Real-time: no allocation, logging or I/O beyond the backend's own
        transport.

        Raises
        ------
        DriverError
            If the driver is not configured or is closed.
        """

    # ------------------------------------------------------------------ lifecycle
    @property
    def lifecycle(self) -> Lifecycle:
        """The driver's lifecycle state."""
        return self._lifecycle

    @property
    def active(self) -> bool:
        """True between :meth:`activate` and :meth:`deactivate`."""
        return self._lifecycle is Lifecycle.ACTIVE

    def configure(self) -> None:
        """UNCONFIGURED -> INACTIVE: acquire the backend's resources; idempotent.

        Not real-time: called once before the loop's first sample (the hard-loop
        process at start-up, an offline run before it starts).  It may block
        (open a bus, load a protocol, connect to a device).

        Raises
        ------
        DriverError
            If the driver is closed, or the backend cannot acquire what it needs.
        """
        if self._lifecycle is Lifecycle.FINALIZED:
            raise DriverError(f"{type(self).__name__}: configure() on a closed driver")
        if self._lifecycle is not Lifecycle.UNCONFIGURED:
            return
        self._on_configure()
        del self.read, self.write  # the class's per-sample methods from now on
        self._lifecycle = Lifecycle.INACTIVE

    def activate(self) -> None:
        """INACTIVE -> ACTIVE: the table is armed (enable, watchdog, interlocks).

        Called by the hard loop while it handles ARM, between two samples, with
        the drive at zero; it should return within ~100 ms (the loop re-anchors
        its pacing after a command).  Not per sample.

        Raises
        ------
        DriverError
            If the driver is not INACTIVE, or the backend refuses (its reason is
            the message; the driver stays INACTIVE and the arm is refused).
        """
        if self._lifecycle is not Lifecycle.INACTIVE:
            raise DriverError(f"{type(self).__name__}: cannot activate a driver that is "
                              f"{self._lifecycle.value}")
        try:
            self._on_activate()
        except DriverError:
            self._safe_deactivate()
            raise
        except Exception as exc:  # a backend's own failure is still a refusal, with its reason
            self._safe_deactivate()
            raise DriverError(f"{type(self).__name__}: activation failed: {exc}") from exc
        self._lifecycle = Lifecycle.ACTIVE
        self.activations += 1

    def deactivate(self) -> None:
        """ACTIVE -> INACTIVE: the table rests, the hardware is left commanded to zero.

        Called once the loop has written zero drive at rest (DISARM, UNLOAD or
        SHUTDOWN from ARMED, the end of a ramp-down, a FAULT after its ramp) and
        by :meth:`close`.  Idempotent outside ACTIVE.  It must not raise: a
        backend counts its own errors (see :meth:`statistics`).  Not per sample;
        it should return within a few milliseconds.
        """
        if self._lifecycle is not Lifecycle.ACTIVE:
            return
        self._lifecycle = Lifecycle.INACTIVE
        self.deactivations += 1
        self._safe_deactivate()

    def _safe_deactivate(self) -> None:
        try:
            self._on_deactivate()
        except Exception:  # noqa: BLE001 - deactivation is best effort by contract
            pass

    def close(self) -> None:
        """Deactivate if ACTIVE, release the resources; idempotent.

        Later ``read``/``write``/``configure`` raise DriverError.  Not real-time.
        """
        if self._lifecycle is Lifecycle.FINALIZED:
            return
        self.deactivate()
        configured = self._lifecycle is not Lifecycle.UNCONFIGURED
        self._lifecycle = Lifecycle.FINALIZED
        self.read = self._read_unavailable  # type: ignore[method-assign]
        self.write = self._write_unavailable  # type: ignore[method-assign]
        if configured:
            self._on_close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has been called."""
        return self._lifecycle is Lifecycle.FINALIZED

    # hooks: the defaults do nothing
    def _on_configure(self) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """Acquire the backend's resources (see :meth:`configure`)."""

    def _on_activate(self) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """Arm the hardware (see :meth:`activate`); raise DriverError to refuse."""

    def _on_deactivate(self) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """Disarm the hardware, leaving it commanded to zero (see :meth:`deactivate`)."""

    def _on_close(self) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """Release the backend's resources; called once by :meth:`close` if configured."""

    # ------------------------------------------------------------------ optional hooks
    def mark_run_start(self) -> None:  # noqa: B027 - optional hook, deliberately not abstract
        """A run starts with the sample whose measurement :meth:`read` just returned.

        The loop calls this once per run, while it starts the run, after that
        sample's ``read`` and before its ``write``, and takes the sample's values
        from the measurement array afterwards: a backend may deliver the reading
        anew here (the ``sim`` backend restarts its sensor noise at the run's
        sample 0).  The default does nothing; the ``sim`` backend also times its
        injected faults from here.  Not per
        sample, but called inside the paced loop: it must return within well
        under a sample period (no I/O that can block).
        """

    def statistics(self) -> dict[str, Any]:
        """The driver's counters, for the run's log: ``activations`` and
        ``deactivations``; a backend adds its own (frames, gaps, errors...).

        Not per sample: called at the end of a run.
        """
        return {"activations": self.activations, "deactivations": self.deactivations}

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
        the executor then runs whole stretches of RUNNING samples without the
        interpreter (:mod:`nsbc_rt.rt.compiled_cycle`).  Drivers with real I/O
        (CAN) return None and are called through ``read``/``write``.  Not per
        sample: asked once per run.
        """
        return None

    # ------------------------------------------------------------------ plumbing
    def _read_unavailable(self) -> np.ndarray:
        raise DriverError(f"{type(self).__name__}: read() on a driver that is "
                          f"{self._lifecycle.value}")

    def _write_unavailable(self, drive_m: float) -> None:
        raise DriverError(f"{type(self).__name__}: write() on a driver that is "
                          f"{self._lifecycle.value}")

    def __enter__(self) -> Driver:
        self.configure()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.sample_rate_hz:g} Hz {self._lifecycle.value}>"
