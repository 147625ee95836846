"""``nsbc-rt monitor``: a live terminal view of a rig's status and main signals.

The monitor is a Zenoh client of the daemon, like any other subscriber. It connects with
:func:`~nsbc_rt.service.zenoh_config.client_config_for`, which means loopback only and
no scouting unless the config says otherwise. It subscribes to

* ``nsbc/<rig>/status``: state, progress, running S_t/S_f, counters and loop latency;
* ``nsbc/<rig>/telemetry``: every sample. The monitor keeps the last second of it and
  shows, for the reference and table accelerations, the drive and sigma, the latest
  value, the rms over that second and a sparkline;
* ``nsbc/<rig>/events``: the last event, such as a state change or a fault with what
  tripped.

It redraws about 5 times a second. On a terminal it redraws in place. When the output
is not a terminal it appends one block a second. ``once=True`` prints one snapshot and
returns, for scripts and tests. It waits for a status and up to a second of samples
first. Ctrl-C leaves cleanly. Nothing here runs in the real-time loop. The monitor only
reads.

The layouts are described in docs/TELEMETRY.md. The decoders are in
:mod:`nsbc_rt.service.telemetry_codec`.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np

from nsbc_rt.service import zenoh_config as zc
from nsbc_rt.service.telemetry_codec import (
    BatchTracker,
    TelemetryError,
    decode_batch,
    decode_event,
    decode_header,
    decode_status,
    key_expressions,
)
from nsbc_rt.service.zenoh_session import close_session

REFRESH_HZ = 5.0        #: redraws per second on a terminal
PIPE_REFRESH_S = 1.0    #: one block per this many seconds when not a terminal [s]
WINDOW_S = 1.0          #: signal window of the rms and the sparkline [s]
STALE_S = 2.0           #: status older than this is flagged [s]
SPARK_WIDTH = 32        #: characters of a sparkline
BAR_WIDTH = 30          #: characters of the progress bar

#: (field, label, unit) of the signal rows, in display order
SIGNALS = (
    ("reference_accel", "reference accel", "m/s^2"),
    ("table_accel", "table accel", "m/s^2"),
    ("drive", "drive", "m"),
    ("sigma", "sigma", "m/s^2"),
)
_KEPT = ("time_s", *(name for name, _, _ in SIGNALS))
_SPARK_UNICODE = "▁▂▃▄▅▆▇█"
_SPARK_ASCII = "_.-~=*#@"


# --------------------------------------------------------------------------- received state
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
        block = {name: np.array(data[name], dtype=np.float64) for name in _KEPT}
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
            return {name: np.empty(0) for name in _KEPT}
        joined = {name: np.concatenate([b[name] for b in self.blocks]) for name in _KEPT}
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

    def on_status(self, payload: bytes) -> None:
        try:
            status = decode_status(payload)
        except TelemetryError:
            with self.lock:
                self.bad_payloads += 1
            return
        with self.lock:
            self.status, self.status_at = status, time.monotonic()
            self.n_status += 1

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
                last_event=self.last_event)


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


# --------------------------------------------------------------------------- rendering
def sparkline(values: np.ndarray, width: int = SPARK_WIDTH, ascii_only: bool = False) -> str:
    """``values`` as ``width`` characters: the mean of each bin, scaled from min to max."""
    levels = _SPARK_ASCII if ascii_only else _SPARK_UNICODE
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return ""
    bins = np.array([chunk.mean() for chunk in np.array_split(values, min(width, values.size))])
    low, high = float(bins.min()), float(bins.max())
    if high - low <= 1e-12 * max(1.0, abs(high)):
        return levels[len(levels) // 2 - 1] * bins.size
    index = np.clip(((bins - low) / (high - low) * (len(levels) - 1)).round(), 0,
                    len(levels) - 1).astype(int)
    return "".join(levels[i] for i in index)


def _num(value: Any, fmt: str = "{:.1f}", missing: str = "-") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return missing
    try:
        return fmt.format(value)
    except (TypeError, ValueError):
        return str(value)


def _bar(fraction: float | None, width: int = BAR_WIDTH, ascii_only: bool = False) -> str:
    if fraction is None:
        return "[" + " " * width + "]    -"
    fraction = min(1.0, max(0.0, float(fraction)))
    full = int(round(fraction * width))
    fill, empty = ("#", "-") if ascii_only else ("█", "·")
    return f"[{fill * full}{empty * (width - full)}] {100 * fraction:5.1f} %"


def _faults(flags: Any) -> str:
    if not flags:
        return "none"
    try:
        from nsbc_rt.rt.supervisor import describe_flags

        names = describe_flags(int(flags))
    except (ImportError, ValueError, TypeError):  # pragma: no cover - supervisor always there
        names = []
    return f"{', '.join(names) or 'flags'} (0x{int(flags):x})"


def _stats(block: Any) -> str:
    block = block if isinstance(block, Mapping) else {}
    return (f"p50 {_num(block.get('p50'))}  p99 {_num(block.get('p99'))}  "
            f"max {_num(block.get('max'))} us")


def _event_line(envelope: dict | None) -> str:
    if not envelope:
        return "-"
    event = envelope.get("event")
    if not isinstance(event, Mapping):
        return str(envelope.get("raw", "?"))[:70]
    kind = event.get("type", "?")
    parts = [str(kind)]
    if kind == "state":
        parts.append(f"{event.get('previous', '?')} -> {event.get('state', '?')}")
    elif kind == "fault":
        parts.append(", ".join(event.get("faults", [])) or str(event.get("flags")))
    for key in ("reason", "run_id", "sample"):
        if key in event and event[key] not in (None, ""):
            parts.append(f"{key} {event[key]}")
    return "  ".join(parts)[:76]


def render(snapshot: Snapshot, *, rig: str = "?", endpoint: str = "",
           ascii_only: bool = False) -> str:
    """The monitor's text block for ``snapshot`` (no terminal control codes)."""
    s = snapshot.status or {}
    lines = [f"nsbc-rt monitor   rig {rig}   {endpoint}   "
             f"{time.strftime('%Y-%m-%d %H:%M:%S')}"]
    if snapshot.status is None:
        lines.append("waiting for status on " + key_expressions(rig)["status"] + " ...")
    else:
        age = snapshot.status_age_s or 0.0
        stale = f"   (no status for {age:.0f} s: daemon down?)" if age > STALE_S else ""
        lines.append(f"state {s.get('state') or '?':<10} run {_num(s.get('run_id'), '{}')}   "
                     f"sample {_num(s.get('run_samples'), '{}')} / "
                     f"{_num(s.get('reference_samples'), '{}')}   "
                     f"t {_num(s.get('time_s'), '{:.2f}')} s   "
                     f"{_num(s.get('sample_rate_hz'), '{:.0f}')} Hz{stale}")
        lines.append("progress " + _bar(s.get("progress"), ascii_only=ascii_only))
        lines.append(f"S_t {_num(s.get('S_t'), '{:.2f}')} %   S_f {_num(s.get('S_f'), '{:.2f}')} %"
                     f" (on {_num(s.get('S_f_samples'), '{}')} samples)")
        lines.append(f"overruns {_num(s.get('overruns'), '{}')}   missed deadlines "
                     f"{_num(s.get('missed_deadlines'), '{}')}   dropped "
                     f"{_num(s.get('dropped_samples'), '{}')} (total "
                     f"{_num(s.get('dropped_samples_total'), '{}')})   faults "
                     f"{_faults(s.get('fault_flags'))}")
        lines.append(f"latency {_stats(s.get('latency_us'))}   (run max "
                     f"{_num(s.get('latency_max_run_us'))} us)")
        lines.append(f"compute {_stats(s.get('compute_us'))}")
    lines.append(f"telemetry {snapshot.batch_rate_hz:.0f} batches/s   {snapshot.batches} "
                 f"received   lost {snapshot.lost_batches} batches / {snapshot.lost_samples} "
                 f"samples" + (f"   undecodable {snapshot.bad_payloads}"
                               if snapshot.bad_payloads else ""))
    signals = snapshot.signals
    t = signals.get("time_s", np.empty(0))
    span = float(t[-1] - t[0]) if t.size >= 2 else 0.0
    lines.append("")
    lines.append(f"{'signal':<16} {'unit':<6} {'latest':>11} {'rms ' + f'{span:.1f} s':>11}  "
                 "last second")
    for name, label, unit in SIGNALS:
        values = signals.get(name, np.empty(0))
        finite = values[np.isfinite(values)] if values.size else values
        latest = _num(float(values[-1]) if values.size else None, "{:+.4g}")
        rms = _num(float(np.sqrt(np.mean(finite ** 2))) if finite.size else None, "{:.4g}")
        lines.append(f"{label:<16} {unit:<6} {latest:>11} {rms:>11}  "
                     f"{sparkline(values, ascii_only=ascii_only)}")
    lines.append("")
    lines.append(f"last event: {_event_line(snapshot.last_event)}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- the command
def _open_session(config, timeout_s: float):
    """A Zenoh client session, retried until ``timeout_s`` has passed (then the ZError)."""
    import zenoh

    deadline = time.monotonic() + max(0.0, timeout_s)
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.25)


def _ascii_only(stream: TextIO) -> bool:
    encoding = (getattr(stream, "encoding", None) or "").lower().replace("-", "")
    return bool(encoding) and encoding not in ("utf8", "utf_8")


def run_monitor(daemon_config: Any, *, duration_s: float | None = None, once: bool = False,
                stream: TextIO = sys.stdout, timeout_s: float = 10.0,
                refresh_hz: float = REFRESH_HZ, window_s: float = WINDOW_S) -> int:
    """Show the live status and signals of ``daemon_config.rig``; return the exit code.

    Parameters
    ----------
    daemon_config
        The ``[daemon]`` section (``rig``, ``port``, ``zenoh``, ``allow_remote``), such as
        ``load_config(path).daemon``.
    duration_s
        Leave after this long [s]. None runs until Ctrl-C.
    once
        Print one snapshot and return. The monitor first waits for a status and up to
        ``window_s`` of samples, at most ``timeout_s`` in all.
    stream
        Where to print. On a terminal the view is redrawn in place. Otherwise a block
        is appended every second.
    timeout_s
        How long to retry the connection, and how long ``once`` waits for a status [s].
    refresh_hz, window_s
        Redraw rate [Hz] and the signal window [s].

    Returns
    -------
    int
        0 on success, including Ctrl-C. 1 if the daemon cannot be reached, or if
        ``once`` got no status in time. 2 for a config that is not acceptable, such as
        a non-local Zenoh config without ``allow_remote``.
    """
    import zenoh

    from nsbc_rt.errors import ConfigError

    rig = getattr(daemon_config, "rig", "?")
    restore = _no_restore
    try:
        keys = key_expressions(rig)
        config = zc.client_config_for(daemon_config)
    except ConfigError as exc:
        print(f"nsbc-rt monitor: {exc}", file=sys.stderr)
        return 2
    endpoint = ", ".join(zc.endpoints(config, "connect"))
    try:
        session = _open_session(config, timeout_s)
    except zenoh.ZError as exc:
        print(f"nsbc-rt monitor: cannot reach the daemon at {endpoint} ({exc}); is "
              "`nsbc-rt daemon` running?", file=sys.stderr)
        return 1
    state = MonitorState(window_s)
    subscribers = []
    tty = bool(getattr(stream, "isatty", lambda: False)())
    ascii_only = _ascii_only(stream)
    drawn = False
    try:
        subscribers = [
            session.declare_subscriber(keys["status"],
                                       lambda s: state.on_status(s.payload.to_bytes())),
            session.declare_subscriber(keys["telemetry"],
                                       lambda s: state.on_batch(s.payload.to_bytes())),
            session.declare_subscriber(keys["events"],
                                       lambda s: state.on_event(s.payload.to_bytes())),
        ]
        start = time.monotonic()
        if once:
            return _once(state, stream, rig, endpoint, ascii_only, start, timeout_s, window_s)
        period = 1.0 / refresh_hz if tty else PIPE_REFRESH_S
        next_draw = start
        stop = threading.Event()
        restore = _stop_on_signals(stop)
        if tty:
            stream.write("\x1b[?25l")  # hide the cursor while redrawing
        while (duration_s is None or time.monotonic() - start < duration_s) and not stop.is_set():
            now = time.monotonic()
            if now >= next_draw:
                text = render(state.snapshot(), rig=rig, endpoint=endpoint,
                              ascii_only=ascii_only)
                if tty:
                    stream.write("\x1b[H\x1b[J" + text.replace("\n", "\x1b[K\n") + "\n")
                else:
                    stream.write(("\n" if drawn else "") + text + "\n")
                stream.flush()
                drawn = True
                next_draw = max(next_draw + period, now)
            wait = next_draw - time.monotonic()
            if duration_s is not None:
                wait = min(wait, duration_s - (time.monotonic() - start))
            stop.wait(max(0.0, min(wait, 0.1)))
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        restore()
        if tty and not once:
            stream.write("\x1b[?25h")
            stream.flush()
        close_session(session, undeclare=subscribers)  # bounded, even if zenoh blocks


def _no_restore() -> None:
    """Nothing to restore (no signal handler was installed)."""


def _stop_on_signals(stop: threading.Event):
    """Set ``stop`` on SIGINT and SIGTERM (main thread only); return a restorer.

    The view then leaves its loop by itself, rather than by a
    KeyboardInterrupt raised wherever the main thread happens to be (or
    never, if a library has taken SIGINT over).
    """
    import signal

    if threading.current_thread() is not threading.main_thread():
        return _no_restore
    previous = {sig: signal.signal(sig, lambda signum, frame: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore


def _once(state: MonitorState, stream: TextIO, rig: str, endpoint: str, ascii_only: bool,
          start: float, timeout_s: float, window_s: float) -> int:
    """Wait for a status and up to a window of samples, print one block."""
    first_status: float | None = None
    while True:
        now = time.monotonic()
        with state.lock:
            have_status = state.status is not None
            span = state.window.span_s
        if have_status and first_status is None:
            first_status = now
        if have_status and (span >= 0.98 * window_s or now - first_status > window_s + 1.0):
            break
        if now - start > timeout_s:
            break
        time.sleep(0.05)
    snapshot = state.snapshot()
    stream.write(render(snapshot, rig=rig, endpoint=endpoint, ascii_only=ascii_only) + "\n")
    stream.flush()
    if snapshot.status is None:
        print(f"nsbc-rt monitor: no status on {key_expressions(rig)['status']} within "
              f"{timeout_s:g} s (is the daemon running?)", file=sys.stderr)
        return 1
    return 0
