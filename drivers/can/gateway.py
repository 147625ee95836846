"""The table's side of the CAN protocol: a gateway around the simulated plant.

:class:`Gateway` is what ``nsbc-rt plant`` runs once per sample period, paced by its
own clock, like the DAQ/amplifier gateway of a real rig:

1. take every frame received since the last tick: the newest valid ``DRIVE_CMD``
   is the command (older ones are ``stale_drives``), a valid drive or controller
   heartbeat feeds the watchdog, and the controller heartbeat's ``NodeState``
   enables the amplifier (1, the controller's driver is ACTIVE: armed) or
   disables it (0, idle).  Disabled, the gateway holds its output at zero,
   ramping there at ``gateway_ramp_mps`` if it was moving, and does not follow
   the drive frames (``drives_ignored``); it starts disabled;
2. watchdog, while enabled: with no valid drive frame or heartbeat for
   ``gateway_watchdog_s`` it latches, sends ``GATEWAY_FAULT`` and ramps its output
   to zero at ``gateway_ramp_mps``, as an amplifier interlock would.  It unlatches
   when drive frames come back commanding zero (the controller is idle again);
3. if the drive answering the last sample is not in yet (enabled), wait for it up to
   ``gateway_drive_wait_s`` past the tick (the sample and its sensor frames are then
   that much late; the plant's time is not stretched, only the frames' timing);
   then advance the plant over the period with the held output (``drive_late``
   counts ticks where the drive for the last sample had still not arrived);
4. send the new sample's ``SENSOR_ACCEL`` and ``SENSOR_DISP``: the two
   accelerometers read the plant's (noisy) acceleration plus and minus an
   independent noise, so their mean is exactly what the in-process simulator
   reads; a heartbeat every ``heartbeat_s``.

:class:`GatewayFaults` injects transport faults on the frames the gateway sends
(dropped, corrupt, delayed, stale counters, silence); the plant itself is never
touched.  Real-time apart from what python-can allocates per frame; with latency
injected, each delayed frame is a new ``can.Message``.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass
from typing import Any

import can as pycan
import numpy as np

from nsbc_rt.drivers.can.protocol import (
    FAULT_WATCHDOG,
    GW_STATUS_DISABLED,
    GW_STATUS_DRIVE_LATE,
    GW_STATUS_STROKE_LIMIT,
    GW_STATUS_WATCHDOG,
    NODE_ENABLED,
    NODE_OK,
    NODE_WATCHDOG,
    Protocol,
)
from nsbc_rt.drivers.can.settings import CanSettings
from nsbc_rt.errors import ConfigError
from nsbc_rt.hardware.driver import (
    MEAS_STATUS,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    STATUS_STROKE_LIMIT,
)

#: counters of :meth:`Gateway.statistics`
GATEWAY_COUNTERS = ("ticks", "drive_frames", "drive_late", "stale_drives", "crc_errors",
                    "bad_length", "unknown_ids", "controller_heartbeats", "watchdog_trips",
                    "sensor_frames_sent", "frames_dropped", "frames_corrupted",
                    "frames_delayed", "stale_counters_sent", "silent_ticks", "tx_errors",
                    "drives_ignored", "enables")
(G_TICKS, G_DRIVES, G_LATE, G_STALE, G_CRC, G_LENGTH, G_UNKNOWN, G_HB, G_TRIPS, G_SENT,
 G_DROPPED, G_CORRUPTED, G_DELAYED, G_STALE_SENT, G_SILENT, G_TX_ERRORS, G_IGNORED,
 G_ENABLES) = range(len(GATEWAY_COUNTERS))
#: a commanded drive this small counts as "zero" when unlatching the watchdog [m]
UNLATCH_DRIVE_M = 1e-6
_NOISE_BLOCK = 4096


@dataclass(frozen=True)
class GatewayFaults:
    """Transport faults the gateway injects on what it sends (all off by default).

    Times count from the run start (``time_base = "run"``: the first non-zero drive
    frame) or from the node's start (``"node"``), in the plant's time (samples / fs)
    [s].

    Attributes
    ----------
    drop_fraction
        Probability that each sensor frame is not sent [-].
    corrupt_fraction
        Probability that each sensor frame goes out with a wrong CRC [-].
    latency_s, jitter_s
        Sensor frames leave this late, plus a uniform random 0..jitter [s].
    silent_at_s, silent_for_s
        The gateway sends nothing (sensors, heartbeats) in this window [s].
    stale_at_s, stale_samples
        For this many samples [-] from ``stale_at_s`` the sensor frames carry the
        counter of the sample before (new data, stale counter).
    accel2_offset_mps2
        Offset of accelerometer 2 [m/s^2] (a disagreeing sensor).
    seed
        Seed of the random choices and of the accelerometer split noise.
    """

    drop_fraction: float = 0.0
    corrupt_fraction: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    silent_at_s: float = math.inf
    silent_for_s: float = math.inf
    stale_at_s: float = math.inf
    stale_samples: int = 0
    accel2_offset_mps2: float = 0.0
    time_base: str = "run"
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop_fraction", "corrupt_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must lie in [0, 1], not {getattr(self, name)!r}")
        for name in ("latency_s", "jitter_s", "silent_at_s", "stale_at_s"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"{name} must be >= 0 s, not {getattr(self, name)!r}")
        if not self.silent_for_s > 0.0 or self.stale_samples < 0:
            raise ConfigError("silent_for_s must be > 0 s and stale_samples >= 0")
        if self.time_base not in ("run", "node"):
            raise ConfigError(f"time_base must be run or node, not {self.time_base!r}")

    @property
    def delaying(self) -> bool:
        """True if frames are sent later than their tick."""
        return self.latency_s > 0.0 or self.jitter_s > 0.0


class Gateway:
    """The gateway around a :class:`nsbc_rt.drivers.sim.plant.Plant` on a python-can bus.

    Parameters
    ----------
    plant
        The simulated table (at rest at sample 0).
    protocol
        Packers from the DBC.
    settings
        ``[driver.can]``: heartbeat period, watchdog time, ramp speed, drive wait.
    bus
        An open python-can bus.
    faults
        Transport faults to inject.
    accel_noise_rms_mps2
        rms of the noise that splits the reading between the two accelerometers.
    """

    def __init__(self, plant: Any, protocol: Protocol, settings: CanSettings,
                 bus: pycan.BusABC, faults: GatewayFaults | None = None,
                 accel_noise_rms_mps2: float = 0.02):
        self.plant = plant
        self.fs = plant.sample_rate_hz
        self.bus = bus
        self.faults = faults or GatewayFaults()
        p = protocol
        self._accel, self._disp, self._drive = p["SENSOR_ACCEL"], p["SENSOR_DISP"], p["DRIVE_CMD"]
        self._hb_ctl, self._hb, self._fault = (p["HEARTBEAT_CONTROLLER"],
                                               p["HEARTBEAT_GATEWAY"], p["GATEWAY_FAULT"])
        self._drive_id, self._hb_ctl_id = self._drive.frame_id, self._hb_ctl.frame_id
        self._own = frozenset(x.frame_id for x in (self._accel, self._disp, self._hb,
                                                   self._fault))
        self._drive_scale = self._drive.scale[0]

        def message(packer) -> pycan.Message:
            return pycan.Message(arbitration_id=packer.frame_id, is_extended_id=False,
                                 data=bytearray(packer.length))

        self._accel_msg, self._disp_msg = message(self._accel), message(self._disp)
        self._hb_msg, self._fault_msg = message(self._hb), message(self._fault)
        self.counters = np.zeros(len(GATEWAY_COUNTERS), dtype=np.int64)
        self._period_ns = round(1e9 / self.fs)
        self._watchdog_ns = round(settings.gateway_watchdog_s * 1e9)
        self._wait_ns = round(settings.gateway_drive_wait_s * 1e9)
        self._ramp_step = settings.gateway_ramp_mps / self.fs
        self._hb_every = max(1, round(settings.heartbeat_s * self.fs))
        self._rng = np.random.default_rng(self.faults.seed)
        self._split_rms = float(accel_noise_rms_mps2)
        self._split = np.zeros(_NOISE_BLOCK)
        self._split_i = _NOISE_BLOCK
        self._pending: list = []  # heap of (due_ns, seq, message) when delaying
        self._seq = 0
        self.output_m = 0.0             # what the amplifier drives the table with [m]
        self.command_m = 0.0            # the newest valid command [m]
        self._command_counter = -1      # its SampleCounter (unwrapped against k)
        self._answered = False          # the drive for the last sample has arrived
        #: the amplifier follows the drive frames (the controller heartbeat says enabled)
        self.enabled = False
        self.latched = False
        self._fault_count = 0
        self._alive = 0
        self._last_valid_ns = time.monotonic_ns()
        self.started_ns = self._last_valid_ns
        self.run_started_sample: int | None = None
        self.sample = 0
        self._late = False
        self._send_sample()

    # ------------------------------------------------------------------ per tick
    def tick(self) -> None:
        """One sample period: receive, watchdog, advance the plant, send.  Real-time."""
        now = time.monotonic_ns()
        c = self.counters
        c[G_TICKS] += 1
        self._receive(now)
        following = self.enabled and not self.latched
        if following and not self._answered and self._wait_ns:
            self._wait_for_drive(now + self._wait_ns)
        if following and now - self._last_valid_ns > self._watchdog_ns:
            self._trip()
        if self.latched or not self.enabled:  # hold zero: ramp there first
            out = self.output_m
            step = self._ramp_step
            self.output_m = 0.0 if -step <= out <= step else out - step if out > 0 else (
                out + step)
        else:
            if not self._answered:
                c[G_LATE] += 1
            self.output_m = self.command_m
        self._late = not self._answered
        self._answered = False
        self.plant.advance(self.output_m)
        self.sample += 1
        self._send_sample()
        if self.sample % self._hb_every == 0 and not self._silent(now):
            self._heartbeat()

    def _receive(self, now: int) -> None:
        recv = self.bus.recv
        k16 = self.sample & 0xFFFF
        while True:
            msg = recv(0.0)
            if msg is None:
                return
            self._take(msg, now, k16)

    def _take(self, msg: pycan.Message, now: int, k16: int) -> None:
        """Check one received frame; keep the newest valid drive.  Real-time."""
        c = self.counters
        can_id = msg.arbitration_id
        data = msg.data
        if can_id == self._drive_id:
            packer = self._drive
        elif can_id == self._hb_ctl_id:
            packer = self._hb_ctl
        elif can_id in self._own:
            return
        else:
            c[G_UNKNOWN] += 1
            return
        if len(data) != packer.length:
            c[G_LENGTH] += 1
            return
        if not packer.crc_ok(data):
            c[G_CRC] += 1
            return
        self._last_valid_ns = now
        if can_id == self._hb_ctl_id:
            c[G_HB] += 1
            enabled = data[0] == NODE_ENABLED
            if enabled and not self.enabled:
                c[G_ENABLES] += 1
                self.command_m = 0.0  # nothing followed from before the enable
            self.enabled = enabled
            return
        c[G_DRIVES] += 1
        raw, counter, _ = packer.unpack(data)
        behind = (k16 - counter) & 0xFFFF  # 0: answers the last sample sent
        if behind >= 0x8000:  # ahead of us: the controller bridged samples we did send late
            behind = 0
        answered = self.sample - behind
        if answered <= self._command_counter:
            c[G_STALE] += 1
            return
        self._command_counter = answered
        if behind == 0:
            self._answered = True
        drive = raw * self._drive_scale
        if self.enabled:
            self.command_m = drive
            if self.run_started_sample is None and raw != 0:
                self.run_started_sample = self.sample
        else:
            c[G_IGNORED] += 1
        if self.latched and -UNLATCH_DRIVE_M < drive < UNLATCH_DRIVE_M:
            self.latched = False  # the controller is back and commands zero

    def _wait_for_drive(self, until_ns: int) -> None:
        """The drive for the last sample is not in yet: wait for it until ``until_ns``."""
        while not self._answered:
            remaining = until_ns - time.monotonic_ns()
            if remaining <= 0:
                return
            msg = self.bus.recv(remaining * 1e-9)
            if msg is None:
                return
            self._take(msg, time.monotonic_ns(), self.sample & 0xFFFF)

    def _trip(self) -> None:
        self.latched = True
        self.counters[G_TRIPS] += 1
        self._fault_count = (self._fault_count + 1) & 0xFFFF
        self._fault.pack_into(self._fault_msg.data, FAULT_WATCHDOG, self._fault_count)
        self._send(self._fault_msg)

    def _heartbeat(self) -> None:
        self._alive = (self._alive + 1) & 0xFF
        self._hb.pack_into(self._hb_msg.data, NODE_WATCHDOG if self.latched else NODE_OK,
                           self._alive)
        self._send(self._hb_msg)
        if self.latched:  # repeat the fault while latched
            self._send(self._fault_msg)

    def _fault_time(self, now: int) -> float:  # noqa: ARG002 - same signature as _silent
        """Plant time since the fault time base [s] (-inf before the run started).

        Counted in samples, not wall time: the table's time is what the faults
        are scheduled in, however the host stalls the process.
        """
        if self.faults.time_base == "node":
            return self.sample / self.fs
        if self.run_started_sample is None:
            return -math.inf
        return (self.sample - self.run_started_sample) / self.fs

    def _silent(self, now: int) -> bool:
        f = self.faults
        if not math.isfinite(f.silent_at_s):
            return False
        t = self._fault_time(now)
        return f.silent_at_s <= t < f.silent_at_s + f.silent_for_s

    def _next_split(self) -> float:
        if self._split_i >= _NOISE_BLOCK:
            self._rng.standard_normal(out=self._split)
            self._split *= self._split_rms
            self._split_i = 0
        value = self._split[self._split_i]
        self._split_i += 1
        return value

    def _send_sample(self) -> None:
        """Send the sensor frames of the plant's current sample.  Real-time."""
        m = self.plant.measurement
        f = self.faults
        now = time.monotonic_ns()
        counter = self.sample
        if math.isfinite(f.stale_at_s) and f.stale_samples:
            t = self._fault_time(now)
            if f.stale_at_s <= t < f.stale_at_s + f.stale_samples / self.fs:
                counter -= 1
                self.counters[G_STALE_SENT] += 1
        status = 0
        if int(m[MEAS_STATUS]) & STATUS_STROKE_LIMIT:
            status |= GW_STATUS_STROKE_LIMIT
        if self.latched:
            status |= GW_STATUS_WATCHDOG
        if not self.enabled:
            status |= GW_STATUS_DISABLED
        if self._late:
            status |= GW_STATUS_DRIVE_LATE
        accel = m[MEAS_TABLE_ACCEL]
        split = self._next_split()
        self._accel.pack_into(self._accel_msg.data, accel + split,
                              accel - split + f.accel2_offset_mps2, counter & 0xFFFF, status)
        self._disp.pack_into(self._disp_msg.data, m[MEAS_TABLE_DISP], counter & 0xFFFF)
        if self._silent(now):
            self.counters[G_SILENT] += 1
            return
        self._send_sensor(self._accel_msg, now)
        self._send_sensor(self._disp_msg, now)

    def _send_sensor(self, msg: pycan.Message, now: int) -> None:
        f = self.faults
        c = self.counters
        if f.drop_fraction and self._rng.random() < f.drop_fraction:
            c[G_DROPPED] += 1
            return
        if f.corrupt_fraction and self._rng.random() < f.corrupt_fraction:
            c[G_CORRUPTED] += 1
            msg = pycan.Message(arbitration_id=msg.arbitration_id, is_extended_id=False,
                                data=bytearray(msg.data))
            msg.data[-1] ^= 0xFF
        if f.delaying:
            due = now + round((f.latency_s + f.jitter_s * self._rng.random()) * 1e9)
            copy = pycan.Message(arbitration_id=msg.arbitration_id, is_extended_id=False,
                                 data=bytearray(msg.data))
            self._seq += 1
            heapq.heappush(self._pending, (due, self._seq, copy))
            c[G_DELAYED] += 1
            return
        c[G_SENT] += 1
        self._send(msg)

    def _send(self, msg: pycan.Message) -> None:
        try:
            self.bus.send(msg)
        except pycan.CanError:
            self.counters[G_TX_ERRORS] += 1

    # ------------------------------------------------------------------ delayed frames
    def next_due_ns(self) -> int | None:
        """When the next delayed frame is due (monotonic ns), or None."""
        return self._pending[0][0] if self._pending else None

    def flush(self, now_ns: int) -> None:
        """Send the delayed frames that are due by ``now_ns``."""
        pending = self._pending
        while pending and pending[0][0] <= now_ns:
            _, _, msg = heapq.heappop(pending)
            self.counters[G_SENT] += 1
            self._send(msg)

    def statistics(self) -> dict[str, Any]:
        """Counters (:data:`GATEWAY_COUNTERS`), the sample, the output, the watchdog,
        the amplifier enable."""
        stats: dict[str, Any] = {n: int(self.counters[i])
                                 for i, n in enumerate(GATEWAY_COUNTERS)}
        stats.update(sample=self.sample, output_m=self.output_m, latched=self.latched,
                     enabled=self.enabled)
        return stats
