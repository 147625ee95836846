"""What ``nsbc-rt monitor`` has received: the signal window, the statuses, the latched faults.

:class:`MonitorState` is updated from Zenoh callbacks (the telemetry's batches,
status and events) and from the daemon's status replies, under one lock, and
hands :func:`~nsbc_rt.service.monitor.render` a consistent :class:`Snapshot`.
The latched faults (:class:`Faults`) are the newer of the daemon's reply
(``fault_names``, ``fault_sample``) and of what the fault events said since
the run started (:class:`Latched`); without either, the latest sample's flags.
Nothing here runs in the real-time loop.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from nsbc_rt.service.telemetry_codec import (
    BatchTracker,
    TelemetryError,
    decode_batch,
    decode_event,
    decode_header,
    decode_status,
)

WINDOW_S = 1.0          #: signal window of the rms and the sparkline [s]
#: (field, label, unit) of the signal rows, in display order
SIGNALS = (
    ("reference_accel", "reference accel", "m/s^2"),
    ("table_accel", "table accel", "m/s^2"),
    ("drive", "drive", "m"),
    ("sigma", "sigma", "m/s^2"),
)
#: the fields the window keeps
KEPT = ("time_s", "state", *(name for name, _, _ in SIGNALS))


class SignalWindow:
    """The last ``window_s`` seconds of the monitored fields (by ``time_s``)."""

    def __init__(self, window_s: float = WINDOW_S):
        self.window_s = window_s
        self.blocks: deque[dict[str, np.ndarray]] = deque()
        self.run_id: int | None = None

    def add(self, run_id: int, data: Mapping[str, np.ndarray]) -> None:
        """Append one batch (field -> values). A new run or a time jump clears the window."""
        if data["time_s"].size == 0:
            return
        block = {name: np.array(data[name], dtype=np.float64) for name in KEPT}
        if run_id != self.run_id or (self.blocks and
                                     block["time_s"][0] < self.blocks[-1]["time_s"][-1]):
            self.blocks.clear()
            self.run_id = run_id
        self.blocks.append(block)
        latest = block["time_s"][-1]
        while self.blocks and self.blocks[0]["time_s"][-1] <= latest - self.window_s:
            self.blocks.popleft()

    def arrays(self) -> dict[str, np.ndarray]:
        """Field -> values of the window (the oldest batch trimmed to the window)."""
        if not self.blocks:
            return {name: np.empty(0) for name in KEPT}
        joined = {name: np.concatenate([b[name] for b in self.blocks]) for name in KEPT}
        keep = joined["time_s"] > joined["time_s"][-1] - self.window_s
        return {name: values[keep] for name, values in joined.items()}

    @property
    def span_s(self) -> float:
        """Time covered by the window [s] (0 with fewer than two samples)."""
        t = self.arrays()["time_s"]
        return float(t[-1] - t[0]) if t.size >= 2 else 0.0


class MonitorState:
    """Everything the monitor received, updated from Zenoh callbacks (thread-safe)."""

    def __init__(self, window_s: float = WINDOW_S):
        self.lock = threading.Lock()
        self.status: dict | None = None
        self.status_at: float | None = None
        self.n_status = 0
        self.window = SignalWindow(window_s)
        self.tracker = BatchTracker()
        self.batch_times: deque[float] = deque(maxlen=1000)
        self.first_batch_at: float | None = None
        self.bad_payloads = 0
        self.last_event: dict | None = None
        self.n_events = 0
        self.daemon: dict | None = None         # the daemon's last status reply
        self.daemon_at: float | None = None
        self.latched = Latched()                # faults as the events tell them
        self.wake = threading.Event()           # ask the daemon now (a state changed)

    def on_status(self, payload: bytes) -> None:
        try:
            status = decode_status(payload)
        except TelemetryError:
            with self.lock:
                self.bad_payloads += 1
            return
        with self.lock:
            if self.status is not None and status.get("state") != self.status.get("state"):
                self.wake.set()
            self.status, self.status_at = status, time.monotonic()
            self.n_status += 1

    def on_daemon_status(self, payload: bytes) -> None:
        """A reply of the daemon's ``cmd/status`` queryable (JSON)."""
        try:
            reply = json.loads(payload)
        except (ValueError, UnicodeDecodeError):
            reply = None
        with self.lock:
            if not isinstance(reply, dict) or not reply.get("ok"):
                self.bad_payloads += 1
                return
            self.daemon, self.daemon_at = reply, time.monotonic()

    def on_batch(self, payload: bytes) -> None:
        try:
            header = decode_header(payload)
            data = decode_batch(payload)
        except TelemetryError:
            with self.lock:
                self.bad_payloads += 1
            return
        with self.lock:
            self.tracker.feed(header)
            now = time.monotonic()
            self.batch_times.append(now)
            if self.first_batch_at is None:
                self.first_batch_at = now
            self.window.add(header.run_id, data)

    def on_event(self, payload: bytes) -> None:
        try:
            envelope = decode_event(payload)
        except TelemetryError:
            with self.lock:
                self.bad_payloads += 1
            return
        with self.lock:
            self.last_event = envelope
            self.n_events += 1
            event = envelope.get("event")
            if isinstance(event, Mapping):
                self.latched.feed(event, time.monotonic())
                if event.get("type") in ("state", "fault", "run_end"):
                    self.wake.set()

    def snapshot(self) -> Snapshot:
        """A consistent copy for rendering."""
        now = time.monotonic()
        with self.lock:
            times = [t for t in self.batch_times if t > now - 2.0]
            span = min(2.0, now - self.first_batch_at) if self.first_batch_at else 0.0
            return Snapshot(
                status=dict(self.status) if self.status else None,
                status_age_s=None if self.status_at is None else now - self.status_at,
                signals=self.window.arrays(),
                batches=self.tracker.batches, lost_batches=self.tracker.lost_batches,
                lost_samples=self.tracker.lost_samples,
                batch_rate_hz=len(times) / span if span > 0.1 else 0.0,
                bad_payloads=self.bad_payloads,
                last_event=self.last_event,
                daemon=dict(self.daemon) if self.daemon else None,
                daemon_age_s=None if self.daemon_at is None else now - self.daemon_at,
                faults=self._faults())

    def _faults(self) -> Faults:
        """The latched faults: the newer of the daemon's reply and the events (lock held)."""
        latched = self.latched
        daemon = self.daemon
        if daemon is not None and (latched.at is None or self.daemon_at >= latched.at):
            names = daemon.get("fault_names", daemon.get("faults")) or []
            flags = daemon.get("fault_flags")
            return Faults(tuple(str(n) for n in names), int(flags) if flags else 0,
                          daemon.get("fault_sample"), daemon.get("fault_time_s"), "daemon")
        if latched.at is not None:
            fs = latched.sample_rate_hz
            sample = latched.sample
            return Faults(tuple(latched.names), latched.flags, sample,
                          sample / fs if sample is not None and fs else None, "events")
        flags = (self.status or {}).get("fault_flags") or 0
        return Faults(tuple(fault_names(flags)), int(flags), None, None, "telemetry")


class Latched:
    """The faults of the current run as the events tell them (until a clear or a start)."""

    def __init__(self) -> None:
        self.sample_rate_hz: float | None = None
        self.at: float | None = None   # when the events last changed it [monotonic s]
        self._clear()

    def _clear(self) -> None:
        self.names: list[str] = []
        self.flags = 0
        self.sample: int | None = None

    def feed(self, event: Mapping, now: float) -> None:
        """Take one hard-loop event received at ``now``."""
        kind = event.get("type")
        if kind == "run_start":
            self._clear()
            rate = event.get("sample_rate_hz")
            self.sample_rate_hz = float(rate) if isinstance(rate, (int, float)) else None
            self.at = now
        elif kind == "fault":
            for name in event.get("faults") or ():
                if name not in self.names:
                    self.names.append(str(name))
            self.flags |= int(event.get("flags") or 0)
            if self.sample is None and isinstance(event.get("sample"), int):
                self.sample = event["sample"]
            self.at = now
        elif kind == "state" and event.get("previous") == "FAULT":  # cleared
            self._clear()
            self.at = now


@dataclass(frozen=True)
class Faults:
    """The latched faults one redraw shows, and where they come from."""

    names: tuple[str, ...]
    flags: int
    sample: int | None
    time_s: float | None
    source: str     #: ``daemon`` (its status reply), ``events`` or ``telemetry``


@dataclass
class Snapshot:
    """What one redraw shows (see :func:`render`)."""

    status: dict | None
    status_age_s: float | None
    signals: dict[str, np.ndarray]
    batches: int = 0
    lost_batches: int = 0
    lost_samples: int = 0
    batch_rate_hz: float = 0.0
    bad_payloads: int = 0
    last_event: dict | None = None
    daemon: dict | None = None
    daemon_age_s: float | None = None
    faults: Faults | None = None


def fault_names(flags: Any) -> list[str]:
    """Names of the fault bits in ``flags``."""
    if not flags:
        return []
    from nsbc_rt.rt.limits import describe_flags

    try:
        return describe_flags(int(flags))
    except (ValueError, TypeError):
        return []
