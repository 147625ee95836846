"""``nsbc-rt foxglove``: the rig's live telemetry, status and events as a Foxglove
WebSocket server.

A process of its own, a Zenoh client of the daemon like ``nsbc-rt monitor``: it
subscribes to ``nsbc/<rig>/telemetry``, ``status`` and ``events``
(:mod:`nsbc_rt.service.telemetry_codec` decodes them) and serves three channels with
the ``foxglove-sdk`` WebSocket server (:func:`foxglove.start_server`), bound to
127.0.0.1:8765 by default (``[foxglove]``, :class:`~nsbc_rt.config.FoxgloveConfig`):

* ``/nsbc/samples_decimated``: one sample in ``D = round(fs / rate_hz)`` (the samples whose number
  is a multiple of D), the log's plot sample with the live fields (scalars only),
  timestamped with the wall-clock time of the sample's cycle (its ``cycle_start_s`` on
  CLOCK_MONOTONIC, moved to the wall clock);
* ``/nsbc/status``: each status as it arrives (10 Hz), or once a second
  ``state = "no daemon"`` while none has arrived for :data:`STALE_S`; the server then
  also shows a warning in the viewer;
* ``/nsbc/log``: every hard-loop event as a ``foxglove.Log``.

Topics, schemas and fields: :mod:`nsbc_rt.service.foxglove_schema`.  The daemon never
waits for this process: the telemetry is published with Zenoh's congestion control
DROP, and the SDK queues up to ``backlog`` messages per viewer, dropping that viewer's
oldest when the queue is full (docs/FOXGLOVE.md).  SIGINT and SIGTERM stop it cleanly.
Nothing here runs in the real-time loop.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Protocol, TextIO

import numpy as np

from nsbc_rt.config.foxglove import MAX_RATE_HZ, FoxgloveConfig, is_loopback
from nsbc_rt.errors import ConfigError, NsbcError
from nsbc_rt.rt.ring import FIELD_INDEX, SAMPLE_FIELDS
from nsbc_rt.rt.states import State
from nsbc_rt.service.foxglove_schema import (
    LOG_TOPIC,
    PLOT_TOPIC,
    STATUS_SCHEMA_NAME,
    STATUS_TOPIC,
    decimation,
    fault_names,
    live_plot_message,
    log_fields,
    plot_schema,
    plot_schema_name,
    status_message,
    status_schema,
)
from nsbc_rt.service.lifeline import stop_on_signals
from nsbc_rt.service.mcap_encode import Decimator, plot_message
from nsbc_rt.service.telemetry_codec import (
    BatchTracker,
    TelemetryError,
    decode_batch,
    decode_event,
    decode_header,
    decode_status,
    key_expressions,
)

STALE_S = 2.0          #: no status for this long: the daemon counts as gone [s]
NO_DAEMON_PERIOD_S = 1.0  #: period of the "no daemon" status [s]
TICK_S = 0.2           #: how often the worker checks for a silent daemon [s]
RETRY_S = 0.5          #: wait between two attempts to reach the daemon [s]
_FAULT = int(State.FAULT)
_START = FIELD_INDEX["cycle_start_s"]


class FoxgloveServeError(NsbcError, OSError):
    """The WebSocket server cannot start (the address is taken or not this machine's)."""

    exit_code = 2


class Sink(Protocol):
    """Where :class:`LiveView` sends its messages (:class:`FoxgloveSink`, or a test's)."""

    def plot(self, message: bytes, log_time_ns: int) -> None: ...

    def status(self, message: dict, log_time_ns: int) -> None: ...

    def event(self, level: int, name: str, text: str, log_time_ns: int) -> None: ...

    def daemon(self, present: bool) -> None: ...


# --------------------------------------------------------------------------- Zenoh -> messages
class LiveView:
    """Telemetry, status and event payloads in, plot/status/Log messages out.

    The Zenoh callbacks call :meth:`on_batch`, :meth:`on_status` and :meth:`on_event`
    (from zenoh's threads: every method takes the lock); the worker calls
    :meth:`tick`.

    Parameters
    ----------
    sink
        Receives the messages.
    rig
        The rig's name (for the status while there is no daemon).
    sample_rate_hz
        fs of the loop [Hz].
    rate_hz
        Rate of the plot channel [Hz] (``D = round(fs / rate_hz)``).
    """

    def __init__(self, sink: Sink, *, rig: str, sample_rate_hz: float, rate_hz: float):
        self.sink, self.rig = sink, rig
        self.factor = decimation(sample_rate_hz, rate_hz)
        self.plot_rate_hz = sample_rate_hz / self.factor
        self.lock = threading.Lock()
        self.tracker = BatchTracker()
        self.status: dict | None = None
        self.status_at: float | None = None
        self.present = False
        self.no_daemon_at = -np.inf
        self.run_id: int | None = None
        self.decimate = Decimator(self.factor)
        self.last_state = -1
        self.latched = 0
        self.bad_payloads = self.plot_messages = self.events = 0

    # ----------------------------------------------------------------- callbacks
    def on_batch(self, payload: bytes) -> None:
        """One ``nsbc/<rig>/telemetry`` batch: the plot messages of its sent samples."""
        try:
            header = decode_header(payload)
            data = decode_batch(payload)
        except TelemetryError:
            with self.lock:
                self.bad_payloads += 1
            return
        rows = np.column_stack([data[name] for name in SAMPLE_FIELDS])
        offset_ns = time.time_ns() - time.monotonic_ns()  # CLOCK_MONOTONIC -> wall clock
        with self.lock:
            self.tracker.feed(header)
            if header.run_id != self.run_id:
                self.run_id, self.latched = header.run_id, 0
                self.decimate = Decimator(self.factor)
            if header.n_samples == 0:
                return
            latched = self._latch(data["state"], data["fault_flags"])
            s_t, s_f = self._metrics(header.run_id)
            for i, maxes, flags in self.decimate(rows):
                message = live_plot_message(plot_message(rows[i], maxes, flags),
                                            latched=int(latched[i]), s_t=s_t, s_f=s_f)
                start = float(rows[i, _START])
                stamp = (round(start * 1e9) + offset_ns if np.isfinite(start) and start > 0
                         else time.time_ns())
                self.sink.plot(message, stamp)
                self.plot_messages += 1

    def on_status(self, payload: bytes) -> None:
        """One ``nsbc/<rig>/status`` message: forwarded with the live view's fields."""
        try:
            status = decode_status(payload)
        except TelemetryError:
            with self.lock:
                self.bad_payloads += 1
            return
        with self.lock:
            self.status, self.status_at = status, time.monotonic()
            self._presence(True)
            self.sink.status(status_message(status, rig=self.rig, age_s=0.0, stale_s=STALE_S,
                                            extra=self._extra()), time.time_ns())

    def on_event(self, payload: bytes) -> None:
        """One ``nsbc/<rig>/events`` envelope: a ``foxglove.Log``."""
        try:
            envelope = decode_event(payload)
        except TelemetryError:
            with self.lock:
                self.bad_payloads += 1
            return
        level, name, text = log_fields(envelope)
        with self.lock:
            self.events += 1
            self.sink.event(level, name, text, time.time_ns())

    def tick(self, now: float | None = None) -> None:
        """While no status has arrived for :data:`STALE_S`: ``"no daemon"`` once a second."""
        now = time.monotonic() if now is None else now
        with self.lock:
            age = None if self.status_at is None else now - self.status_at
            if age is not None and age <= STALE_S:
                return
            self._presence(False)
            if now - self.no_daemon_at < NO_DAEMON_PERIOD_S:
                return
            self.no_daemon_at = now
            self.sink.status(status_message(None, rig=self.rig, age_s=age,
                                            stale_s=STALE_S, extra=self._extra()),
                             time.time_ns())

    # ----------------------------------------------------------------- helpers
    def _presence(self, present: bool) -> None:
        if present != self.present:
            self.present = present
            self.sink.daemon(present)

    def _latch(self, states: np.ndarray, flags: np.ndarray) -> np.ndarray:
        """The latched flags at each row: OR since the run began, reset by a clear.

        A clear is a row that is not FAULT after a FAULT row.
        """
        codes = np.nan_to_num(states, nan=-1.0).astype(np.int64)
        bits = np.nan_to_num(flags).astype(np.int64)
        previous = np.r_[self.last_state, codes[:-1]]
        cuts = np.flatnonzero((previous == _FAULT) & (codes != _FAULT))
        out = np.empty(codes.size, dtype=np.int64)
        start, acc = 0, self.latched
        for cut in (*cuts.tolist(), codes.size):
            if cut > start:
                out[start:cut] = np.bitwise_or.accumulate(bits[start:cut]) | acc
                acc = int(out[cut - 1])
            if cut < codes.size:
                acc = 0
            start = cut
        if codes.size:
            self.last_state, self.latched = int(codes[-1]), acc
        return out

    def _metrics(self, run_id: int) -> tuple[float | None, float | None]:
        """S_t and S_f [%] of the last status, if it is about ``run_id``."""
        status = self.status
        if not status or status.get("run_id") != run_id:
            return None, None
        return status.get("S_t"), status.get("S_f")

    def _extra(self) -> dict[str, Any]:
        tracker = self.tracker
        return {"latched_faults": self.latched, "latched_fault_names": fault_names(self.latched),
                "bridge_batches": tracker.batches, "bridge_lost_batches": tracker.lost_batches,
                "bridge_lost_samples": tracker.lost_samples,
                "bridge_bad_payloads": self.bad_payloads,
                "bridge_plot_messages": self.plot_messages, "plot_rate_hz": self.plot_rate_hz}


# --------------------------------------------------------------------------- the server
class FoxgloveSink:
    """The three channels on a foxglove-sdk context, and its WebSocket server."""

    DAEMON_STATUS_ID = "nsbc-daemon"

    def __init__(self, rig: str, keys: dict[str, str]):
        import foxglove
        from foxglove.channels import LogChannel
        from foxglove.messages import Log, LogLevel, Timestamp

        self._log, self._timestamp = Log, Timestamp
        self._levels = {1: LogLevel.Debug, 2: LogLevel.Info, 3: LogLevel.Warning,
                        4: LogLevel.Error, 5: LogLevel.Fatal}
        self.rig, self.keys = rig, keys
        self.context = foxglove.Context()
        self.server: Any = None

        def channel(topic: str, name: str, schema: dict, source: str) -> Any:
            return foxglove.Channel(
                topic, message_encoding="json", context=self.context,
                schema=foxglove.Schema(name=name, encoding="jsonschema",
                                       data=json.dumps(schema).encode()),
                metadata={"rig": rig, "source": source})

        self.plot_channel = channel(PLOT_TOPIC, plot_schema_name(), plot_schema(),
                                    keys["telemetry"])
        self.status_channel = channel(STATUS_TOPIC, STATUS_SCHEMA_NAME, status_schema(),
                                      keys["status"])
        self.events_channel = LogChannel(LOG_TOPIC, context=self.context,
                                         metadata={"rig": rig, "source": keys["events"]})

    def start(self, settings: FoxgloveConfig) -> int:
        """Start the WebSocket server; return its port.

        Raises
        ------
        FoxgloveServeError
            If the address cannot be bound.
        """
        import foxglove

        try:
            self.server = foxglove.start_server(
                name=f"nsbc-rt {self.rig}", host=settings.host, port=settings.port,
                context=self.context, message_backlog_size=settings.backlog)
        except RuntimeError as exc:
            reason = str(exc).removeprefix("FoxgloveError: ")
            raise FoxgloveServeError(f"cannot serve on {settings.host}:{settings.port}: "
                                     f"{reason} (another nsbc-rt foxglove? choose --port)"
                                     ) from exc
        return int(self.server.port)

    def stop(self) -> None:
        """Stop the server (the viewers see the connection close)."""
        if self.server is not None:
            self.server.stop()
            self.server = None

    def plot(self, message: bytes, log_time_ns: int) -> None:
        self.plot_channel.log(message, log_time=log_time_ns)

    def status(self, message: dict, log_time_ns: int) -> None:
        self.status_channel.log(_json(message), log_time=log_time_ns)

    def event(self, level: int, name: str, text: str, log_time_ns: int) -> None:
        stamp = self._timestamp(log_time_ns // 1_000_000_000, log_time_ns % 1_000_000_000)
        self.events_channel.log(self._log(timestamp=stamp, level=self._levels[level],
                                          message=text, name=name),
                                log_time=log_time_ns)

    def daemon(self, present: bool) -> None:
        """Show or withdraw the viewer's "no daemon" warning."""
        if self.server is None:
            return
        from foxglove import StatusLevel

        if present:
            self.server.remove_status([self.DAEMON_STATUS_ID])
        else:
            self.server.publish_status(
                f"no daemon: no status on {self.keys['status']} for {STALE_S:g} s",
                StatusLevel.Warning, id=self.DAEMON_STATUS_ID)


def _json(message: dict) -> bytes:
    return json.dumps(message, separators=(",", ":")).encode()


# --------------------------------------------------------------------------- the command
def settings_for(base: FoxgloveConfig, *, host: str | None = None, port: int | None = None,
                 rate_hz: float | None = None) -> FoxgloveConfig:
    """``base`` with the command line's overrides, checked as the config's are.

    Raises
    ------
    ConfigError
        For a host beyond loopback without ``allow_remote``, a port outside 0-65535
        or a rate that is not positive.
    """
    settings = replace(base, **{k: v for k, v in (("host", host), ("port", port),
                                                  ("rate_hz", rate_hz)) if v is not None})
    if not settings.allow_remote and not is_loopback(settings.host):
        raise ConfigError(f"--host {settings.host} is not a loopback address; set "
                          "[foxglove] allow_remote = true to serve beyond this machine")
    if not 0 <= settings.port <= 65535:
        raise ConfigError(f"--port must be 0-65535, not {settings.port}")
    if not 0 < settings.rate_hz <= MAX_RATE_HZ:
        raise ConfigError(f"--rate must be > 0 and <= {MAX_RATE_HZ:g} Hz, not "
                          f"{settings.rate_hz:g}")
    return settings


def run_bridge(config: Any, settings: FoxgloveConfig, *, stream: TextIO = sys.stderr,
               stop: threading.Event | None = None,
               on_ready: Callable[[int], None] | None = None) -> int:
    """Serve ``config``'s rig to Foxglove until SIGINT/SIGTERM (or ``stop``); return 0.

    Parameters
    ----------
    config
        The whole config (:class:`~nsbc_rt.config.Config`): its ``daemon`` section
        (rig, Zenoh endpoint) and ``sample_rate_hz``.
    settings
        The server's settings (:func:`settings_for`).
    stream
        Where the start and stop lines go.
    stop
        Set it to stop (the signal handlers set it too, in the main thread).
    on_ready
        Called with the server's port once it listens.

    Raises
    ------
    ConfigError
        For a rig name or a Zenoh config that is not acceptable.
    FoxgloveServeError
        If the server's address cannot be bound.
    """
    import zenoh

    from nsbc_rt.service import zenoh_config as zc
    from nsbc_rt.service.zenoh_session import close_session, run_until_stopped

    daemon = config.daemon
    keys = key_expressions(daemon.rig)
    zenoh_config = zc.client_config_for(daemon)
    endpoint = ", ".join(zc.endpoints(zenoh_config, "connect"))
    sink = FoxgloveSink(daemon.rig, keys)
    port = sink.start(settings)
    stop = stop if stop is not None else threading.Event()
    restore = stop_on_signals(stop)
    view = LiveView(sink, rig=daemon.rig, sample_rate_hz=config.sample_rate_hz,
                    rate_hz=settings.rate_hz)
    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    print(f"nsbc-rt foxglove: serving rig {daemon.rig} on ws://{host}:{port} (plot "
          f"{view.plot_rate_hz:g} Hz: one sample in {view.factor}); daemon at {endpoint}",
          file=stream, flush=True)
    if on_ready is not None:
        on_ready(port)

    def work() -> None:
        session, subscribers, waiting = None, [], False
        try:
            while session is None and not stop.is_set():
                view.tick()
                try:
                    session = zenoh.open(zenoh_config)
                except zenoh.ZError:
                    if not waiting:
                        print(f"nsbc-rt foxglove: no daemon at {endpoint} yet; waiting",
                              file=stream, flush=True)
                        waiting = True
                    stop.wait(RETRY_S)
            if session is None:
                return
            subscribers = [
                session.declare_subscriber(keys["telemetry"],
                                           lambda s: view.on_batch(s.payload.to_bytes())),
                session.declare_subscriber(keys["status"],
                                           lambda s: view.on_status(s.payload.to_bytes())),
                session.declare_subscriber(keys["events"],
                                           lambda s: view.on_event(s.payload.to_bytes())),
            ]
            while not stop.is_set():
                view.tick()
                stop.wait(TICK_S)
        finally:
            if session is not None:
                close_session(session, undeclare=subscribers)

    try:
        run_until_stopped(work, stop, name="nsbc-rt foxglove")
    finally:
        restore()
        sink.stop()
    print(f"nsbc-rt foxglove: stopped ({view.plot_messages} plot messages, {view.events} "
          f"events sent)", file=stream, flush=True)
    return 0


