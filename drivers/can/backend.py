"""The ``can`` driver backend: the table's CAN gateway through any python-can interface.

Cycle, for sample k (hardware paced: the gateway's sensor frames set the pace)::

    measurement = driver.read()   # waits for SENSOR_ACCEL + SENSOR_DISP of sample k
    driver.write(u)               # DRIVE_CMD u[k], SampleCounter = k mod 65536

The driver only speaks python-can (``can.Bus(**[driver.can])``): it does not know
whether the bus is SocketCAN, PCAN, Kvaser, ``virtual`` or the cross-process
``nsbc_ipc`` bus.  The frames come from the DBC (:mod:`nsbc_rt.drivers.can.protocol`).

Checks, each counted (:meth:`CanDriver.statistics`):

- a frame with a wrong CRC or length is dropped (``crc_errors``, ``bad_length``);
- a frame with an unknown identifier is ignored (``unknown_ids``);
- a sensor frame of a sample already delivered is a ``duplicate`` (same counter) or
  ``stale`` (older: late or out of order); a part of an older sample arriving after a
  part of a newer one is ``out_of_order``; a sample whose two frames do not both
  arrive is ``incomplete``;
- a sample that is not there ``timeout_periods`` sample periods after the previous
  one (and a quarter period after ``read`` was called, longer if the process itself
  was stalled past the deadline) is bridged (``bridged``): the reading is held or
  extrapolated, its counter advances and ``STATUS_BRIDGED`` is set; at most
  ``bridge_samples`` in a row.  A sample lost while the next one arrives is bridged
  the same way, one read per lost sample, before the next is delivered (counted
  ``missing`` and ``bridged``).  After that the reading stops advancing
  (``no_reading``) and the supervisor's sensor-timeout check ramps the table down;
- the accelerometers' mean is the table acceleration; if they differ by more than
  ``accel_disagree_mps2`` the reading has ``STATUS_SENSOR_DISAGREE`` (``disagree``);
- a gateway fault (watchdog latched, fault frame) sets ``STATUS_GATEWAY_FAULT``.

Lifecycle (:mod:`nsbc_rt.hardware.driver`):

- ``configure`` loads the DBC and opens the bus (the gateway's sensor frames
  are read and drive frames written from then on: zero while not ACTIVE);
- ``activate`` (ARM) refuses, with the reason, when the gateway has not sent a
  valid heartbeat within :data:`ACTIVATE_HEARTBEAT_PERIODS` heartbeat periods
  or reports a fault (watchdog latched, a fault frame); otherwise it sends the
  controller heartbeat with ``NodeState`` = enabled at once, which enables the
  gateway's amplifier: from then on it follows the drive frames;
- ``deactivate`` sends a zero drive frame and the heartbeat with ``NodeState``
  = idle: the gateway holds its output at zero (ramping there if needed) and
  ignores drive frames until the next activation;
- ``close`` deactivates and shuts the bus down (unless it was passed in).

Every controller heartbeat carries the lifecycle's ``NodeState``: enabled while
ACTIVE, idle otherwise (see docs/CAN.md).
"""

from __future__ import annotations

import time
from typing import Any

import can as pycan
import numpy as np

from nsbc_rt.drivers.can.protocol import (
    GW_STATUS_STROKE_LIMIT,
    GW_STATUS_WATCHDOG,
    NODE_ENABLED,
    NODE_IDLE,
    NODE_OK,
    NODE_WATCHDOG,
    describe_gateway_faults,
    load_protocol,
)
from nsbc_rt.drivers.can.settings import CanSettings
from nsbc_rt.errors import DriverError
from nsbc_rt.hardware.driver import (
    MEAS_SAMPLE,
    MEAS_STATUS,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    MEASUREMENT_SIZE,
    STATUS_BRIDGED,
    STATUS_GATEWAY_FAULT,
    STATUS_SENSOR_DISAGREE,
    STATUS_STROKE_LIMIT,
    Driver,
)

#: counters of :meth:`CanDriver.statistics`, in the order of the counter array
COUNTERS = ("frames", "samples", "bridged", "no_reading", "missing", "crc_errors",
            "bad_length", "unknown_ids", "duplicate", "stale", "out_of_order", "incomplete",
            "disagree", "gateway_faults", "gateway_heartbeats", "tx_errors")
_C = {name: i for i, name in enumerate(COUNTERS)}
(C_FRAMES, C_SAMPLES, C_BRIDGED, C_NO_READING, C_MISSING, C_CRC, C_LENGTH, C_UNKNOWN,
 C_DUPLICATE, C_STALE, C_OUT_OF_ORDER, C_INCOMPLETE, C_DISAGREE, C_GW_FAULTS, C_GW_HB,
 C_TX_ERRORS) = range(len(COUNTERS))

#: read() waits at least this fraction of a sample period for a frame before it bridges
MIN_WAIT_PERIODS = 0.25
#: activate() refuses unless a gateway heartbeat came within this many heartbeat periods
ACTIVATE_HEARTBEAT_PERIODS = 3.0


def open_bus(config: CanSettings) -> pycan.BusABC:
    """``can.Bus`` for the settings; one clear error naming interface and channel.

    Not real-time.

    Raises
    ------
    DriverError
        If python-can cannot open the bus.
    """
    try:
        return pycan.Bus(**config.bus_kwargs())
    except Exception as exc:  # CanError, OSError, ImportError of a vendor library...
        raise DriverError(f"cannot open the CAN bus ({config.bus_description()}): "
                          f"{exc}") from exc


class CanDriver(Driver):
    """Driver backend for a shake table behind a CAN gateway.

    Parameters
    ----------
    sample_rate_hz
        fs [Hz]; the gateway sends one sensor sample per period T = 1/fs.
    settings
        ``[driver.can]`` (python-can bus, DBC, bridging, heartbeat); None: the
        defaults of :class:`~nsbc_rt.drivers.can.settings.CanSettings`.
    bus
        An already open python-can bus to use instead of opening one (tests);
        it is not shut down by :meth:`close`.
    latency_capacity
        Round trips (sensor frame received -> drive frame sent) kept [samples].

    Nothing is opened here: :meth:`configure` loads the DBC and opens the bus.
    """

    hardware_paced = True

    def __init__(self, sample_rate_hz: float, settings: CanSettings | None = None, *,
                 bus: pycan.BusABC | None = None, latency_capacity: int = 1 << 20) -> None:
        super().__init__(sample_rate_hz)
        self.settings = settings = settings if settings is not None else CanSettings()
        self.protocol: Any = None
        self._own_bus = bus is None
        self.bus: pycan.BusABC | None = bus
        self._measurement = np.zeros(MEASUREMENT_SIZE)
        self.counters = np.zeros(len(COUNTERS), dtype=np.int64)
        self._period_ns = round(1e9 / self.sample_rate_hz)
        self._timeout_ns = round(settings.timeout_periods * self._period_ns)
        self._min_wait_ns = round(MIN_WAIT_PERIODS * self._period_ns)
        self._oversleep_ns = self._period_ns // 2
        self._hb_every = max(1, round(settings.heartbeat_s * self.sample_rate_hz))
        self._hb_fresh_ns = round(ACTIVATE_HEARTBEAT_PERIODS * settings.heartbeat_s * 1e9)
        self._round_trip = np.zeros(max(1, int(latency_capacity)), dtype=np.int64)
        self._n_round_trip = 0
        self._run_round_trip = 0
        self._run_base = np.zeros_like(self.counters)
        #: the controller heartbeat's NodeState: NODE_ENABLED while ACTIVE, else NODE_IDLE
        self.node_state = NODE_IDLE
        self._reset_state()

    def _on_configure(self) -> None:
        """Load the DBC, build the frames, open the bus (unless one was passed in).

        Not real-time.

        Raises
        ------
        DriverError
            If the bus cannot be opened (naming interface and channel), or
            :class:`~nsbc_rt.drivers.can.protocol.ProtocolError` if the DBC does
            not match the protocol.
        """
        settings = self.settings
        self.protocol = p = load_protocol(settings.dbc or None)
        self._accel, self._disp = p["SENSOR_ACCEL"], p["SENSOR_DISP"]
        self._drive, self._hb = p["DRIVE_CMD"], p["HEARTBEAT_CONTROLLER"]
        self._hb_gw, self._fault = p["HEARTBEAT_GATEWAY"], p["GATEWAY_FAULT"]
        self._accel_id, self._disp_id = self._accel.frame_id, self._disp.frame_id
        self._hb_gw_id, self._fault_id = self._hb_gw.frame_id, self._fault.frame_id
        self._own_ids = frozenset((self._drive.frame_id, self._hb.frame_id))
        self._accel_scale = self._accel.scale[0]
        self._disp_scale = self._disp.scale[0]
        self._disagree_raw = settings.accel_disagree_mps2 / self._accel_scale
        self._drive_msg = pycan.Message(arbitration_id=self._drive.frame_id,
                                        is_extended_id=False,
                                        data=bytearray(self._drive.length))
        self._hb_msg = pycan.Message(arbitration_id=self._hb.frame_id, is_extended_id=False,
                                     data=bytearray(self._hb.length))
        if self.bus is None:
            self.bus = open_bus(settings)
        self._reset_state()

    def _reset_state(self) -> None:
        self._synced = False
        self._lost = False
        self._last16 = 0
        self._sample = 0
        self._deadline_ns = time.monotonic_ns() + self._timeout_ns
        self._bridged_run = 0
        self._pend_valid = False
        self._stashed = False
        self._pend_counter = 0
        self._pend_have = 0
        self._pend_a1 = self._pend_a2 = self._pend_status = self._pend_disp = 0
        self._slope_accel = self._slope_disp = 0.0
        self._rx_ns = 0
        self._fresh = False
        self._gateway_fault = False
        self._gateway_fault_code = 0
        self._gateway_state = -1
        self._gateway_hb_ns = 0
        self._writes = 0
        self._alive = 0

    # ------------------------------------------------------------------ per sample
    def read(self) -> np.ndarray:
        """The next sample's measurement (layout ``MEAS_*``), waiting for its frames.

        Real-time: waits on the bus until the sensor frames of the next sample
        are complete, or until ``timeout_periods`` sample periods after the last
        sample (at least a quarter period from the call); then bridges or, past
        ``bridge_samples``, returns the last reading unchanged.  Allocates only
        what python-can does per received frame (one ``pycan.Message``) and Python
        numbers.  Never raises for a missing frame.
        """
        if self._stashed:  # a newer sample is in: first bridge the ones it skipped
            return self._next_after_gap()
        now = time.monotonic_ns()
        deadline = self._deadline_ns
        if deadline < now + self._min_wait_ns:
            deadline = now + self._min_wait_ns
        recv = self.bus.recv
        overslept = False
        while True:
            remaining = deadline - time.monotonic_ns()
            msg = recv(remaining * 1e-9 if remaining > 0 else 0.0)
            if msg is None:
                now = time.monotonic_ns()
                if now - deadline > self._oversleep_ns and not overslept:
                    # we were not running (the machine stalled us, not the gateway):
                    # give the frames that queued meanwhile a moment before bridging
                    overslept = True
                    deadline = now + self._min_wait_ns
                    continue
                return self._gap()
            if self._take(msg):
                return self._measurement

    def _take(self, msg: pycan.Message) -> bool:
        """Check one frame; True when it completed the next sample.  Real-time."""
        c = self.counters
        c[C_FRAMES] += 1
        can_id = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            c[C_UNKNOWN] += 1
            return False
        data = msg.data
        if can_id == self._accel_id:
            packer, part = self._accel, 1
        elif can_id == self._disp_id:
            packer, part = self._disp, 2
        elif can_id == self._hb_gw_id or can_id == self._fault_id:
            packer = self._hb_gw if can_id == self._hb_gw_id else self._fault
            if len(data) != packer.length:
                c[C_LENGTH] += 1
            elif not packer.crc_ok(data):
                c[C_CRC] += 1
            elif can_id == self._hb_gw_id:
                c[C_GW_HB] += 1
                self._gateway_state = data[0]
                self._gateway_fault = data[0] != 0
                if not self._gateway_fault:
                    self._gateway_fault_code = 0
                self._gateway_hb_ns = time.monotonic_ns()
            else:
                c[C_GW_FAULTS] += 1
                self._gateway_fault = True
                self._gateway_fault_code = data[0] | data[1] << 8
            return False
        elif can_id in self._own_ids:
            return False  # our own frames (receive_own_messages) or another controller's
        else:
            c[C_UNKNOWN] += 1
            return False
        if len(data) != packer.length:
            c[C_LENGTH] += 1
            return False
        if not packer.crc_ok(data):
            c[C_CRC] += 1
            return False
        fields = packer.unpack(data)
        counter = fields[2] if part == 1 else fields[1]
        if self._synced and not self._lost:
            ahead = (counter - self._last16) & 0xFFFF
            if ahead == 0:
                c[C_STALE if self._bridged_run else C_DUPLICATE] += 1  # late for a bridge
                return False
            if ahead >= 0x8000:
                c[C_STALE] += 1
                return False
        if self._pend_valid and counter != self._pend_counter:
            if ((counter - self._pend_counter) & 0xFFFF) >= 0x8000:
                c[C_OUT_OF_ORDER] += 1  # older than the half sample we hold
                return False
            c[C_INCOMPLETE] += 1
            self._pend_have = 0
        if not self._pend_valid or counter != self._pend_counter:
            self._pend_valid = True
            self._pend_counter = counter
            self._pend_have = 0
        if part & self._pend_have:
            c[C_DUPLICATE] += 1
            return False
        self._pend_have |= part
        if part == 1:
            self._pend_a1, self._pend_a2, self._pend_status = fields[0], fields[1], fields[3]
        else:
            self._pend_disp = fields[0]
        if self._pend_have != 3:
            return False
        if self._synced and not self._lost:
            self._stashed = True  # complete; delivered now or after bridging a gap
            self._next_after_gap()
        else:
            self._deliver(counter)
        return True

    def _next_after_gap(self) -> np.ndarray:
        """The complete sample waiting in the pending slot, or a bridge before it.

        Samples lost in between (the next one arrived first) are bridged one per
        read, up to ``bridge_samples``; then the waiting sample is delivered (and
        the rest counted ``missing``).  Real-time.
        """
        ahead = (self._pend_counter - self._last16) & 0xFFFF
        if ahead > 1 and self._bridged_run < self.settings.bridge_samples:
            self.counters[C_MISSING] += 1
            self._bridge()
            self._deadline_ns = time.monotonic_ns() + self._timeout_ns
            return self._measurement
        self._stashed = False
        self._deliver(self._pend_counter)
        return self._measurement

    def _deliver(self, counter: int) -> None:
        """Both frames of sample ``counter`` are in: fill the measurement.  Real-time."""
        c = self.counters
        m = self._measurement
        if self._synced:
            ahead = (counter - self._last16) & 0xFFFF
            if ahead > 1 and not self._lost:
                c[C_MISSING] += ahead - 1  # beyond the bridge limit
            self._sample += ahead
        else:
            self._sample = counter
            self._synced = True
        self._last16 = counter
        self._lost = False
        self._pend_valid = False
        a1, a2 = self._pend_a1, self._pend_a2
        accel = 0.5 * (a1 + a2) * self._accel_scale
        disp = self._pend_disp * self._disp_scale
        status = 0
        difference = a1 - a2
        if difference > self._disagree_raw or -difference > self._disagree_raw:
            status |= STATUS_SENSOR_DISAGREE
            c[C_DISAGREE] += 1
        gw_status = self._pend_status
        if gw_status & GW_STATUS_STROKE_LIMIT:
            status |= STATUS_STROKE_LIMIT
        if gw_status & GW_STATUS_WATCHDOG or self._gateway_fault:
            status |= STATUS_GATEWAY_FAULT
        self._slope_accel = accel - m[MEAS_TABLE_ACCEL]
        self._slope_disp = disp - m[MEAS_TABLE_DISP]
        m[MEAS_TABLE_ACCEL] = accel
        m[MEAS_TABLE_DISP] = disp
        m[MEAS_SAMPLE] = self._sample
        m[MEAS_STATUS] = status
        self._bridged_run = 0
        c[C_SAMPLES] += 1
        now = time.monotonic_ns()
        self._rx_ns = now
        self._fresh = True
        self._deadline_ns = now + self._timeout_ns

    def _gap(self) -> np.ndarray:
        """No sample in time: bridge it, or (past the limit) repeat the reading.  Real-time."""
        m = self._measurement
        self._deadline_ns = time.monotonic_ns() + self._period_ns
        self._fresh = False
        if not self._synced:
            return m
        if self._bridged_run < self.settings.bridge_samples and not self._lost:
            self._bridge()
        else:
            self._lost = True
            self._pend_valid = False  # whatever comes next resynchronises (a restarted gateway)
            self.counters[C_NO_READING] += 1
        return m

    def _bridge(self) -> None:
        """Predict the next sample (hold or extrapolate); its counter advances.  Real-time."""
        m = self._measurement
        self._bridged_run += 1
        self._fresh = False
        self.counters[C_BRIDGED] += 1
        if self.settings.bridge == "extrapolate":
            m[MEAS_TABLE_ACCEL] += self._slope_accel
            m[MEAS_TABLE_DISP] += self._slope_disp
        self._sample += 1
        self._last16 = (self._last16 + 1) & 0xFFFF
        m[MEAS_SAMPLE] = self._sample
        m[MEAS_STATUS] = int(m[MEAS_STATUS]) | STATUS_BRIDGED

    def write(self, drive_m: float) -> None:
        """Send DRIVE_CMD u[k] = ``drive_m`` [m] answering the last sample; heartbeat.

        Every ``heartbeat_s`` the controller heartbeat goes out with the
        lifecycle's ``NodeState`` (:attr:`node_state`).  Real-time: packs into
        the preallocated frame; one bus ``send`` (two on heartbeat samples); a
        send error is counted, never raised.
        """
        msg = self._drive_msg
        self._drive.pack_into(msg.data, drive_m, self._last16)
        try:
            self.bus.send(msg)
        except pycan.CanError:
            self.counters[C_TX_ERRORS] += 1
        if self._fresh:
            self._round_trip[self._n_round_trip % self._round_trip.size] = (
                time.monotonic_ns() - self._rx_ns)
            self._n_round_trip += 1
            self._fresh = False
        self._writes += 1
        if self._writes >= self._hb_every:
            self._heartbeat()

    def _heartbeat(self) -> bool:
        """Send the controller heartbeat with :attr:`node_state`; False if the send failed.

        Real-time: packs into the preallocated frame, one bus ``send``; a send
        error is counted, never raised.
        """
        self._writes = 0
        self._alive = (self._alive + 1) & 0xFF
        hb = self._hb_msg
        self._hb.pack_into(hb.data, self.node_state, self._alive)
        try:
            self.bus.send(hb)
        except pycan.CanError:
            self.counters[C_TX_ERRORS] += 1
            return False
        return True

    # ------------------------------------------------------------------ lifecycle
    def _on_activate(self) -> None:
        """Enable the gateway: check it is alive and healthy, send the enable heartbeat.

        Judged from the frames :meth:`read` has taken (it does not wait for
        new ones): the gateway's last valid heartbeat must be younger than
        :data:`ACTIVATE_HEARTBEAT_PERIODS` heartbeat periods and report no
        fault, and no ``GATEWAY_FAULT`` frame may have come since.  Then one
        heartbeat with ``NodeState`` = enabled goes out at once.  Not per
        sample; one bus ``send``, no waiting.

        Raises
        ------
        DriverError
            Refusing the arm, with the reason: the gateway is silent, its
            heartbeat is too old, it reports a fault, or the enable heartbeat
            cannot be sent.
        """
        where = f"interface {self.settings.interface!r}, channel {self.settings.channel!r}"
        if self._gateway_hb_ns == 0:
            raise DriverError(f"the table's CAN gateway is silent: no gateway heartbeat on "
                              f"the bus ({where}) since the driver opened; is the gateway "
                              "powered and connected (for the simulated table: is "
                              "`nsbc-rt plant` running on this bus)?")
        age_s = (time.monotonic_ns() - self._gateway_hb_ns) * 1e-9
        if age_s * 1e9 > self._hb_fresh_ns:
            raise DriverError(f"the table's CAN gateway went silent: its last heartbeat is "
                              f"{age_s:.2f} s old (expected every "
                              f"{self.settings.heartbeat_s:g} s; {where})")
        if self._gateway_fault or self._gateway_state != NODE_OK:
            if self._gateway_fault_code:
                what = ", ".join(describe_gateway_faults(self._gateway_fault_code))
            elif self._gateway_state == NODE_WATCHDOG:
                what = "watchdog latched"
            else:
                what = f"heartbeat NodeState {self._gateway_state}"
            raise DriverError(f"the table's CAN gateway reports a fault ({what}); it ramps its "
                              "output to zero and clears once it receives zero drive frames "
                              "again: arm again in a moment")
        self.node_state = NODE_ENABLED
        if not self._heartbeat():
            self.node_state = NODE_IDLE
            raise DriverError(f"cannot send the enable heartbeat to the table's CAN gateway "
                              f"({where}): the bus refuses to transmit")

    def _on_deactivate(self) -> None:
        """Disable the gateway: a zero drive frame, then the idle heartbeat.

        The gateway then holds its output at zero and ignores drive frames
        until the next activation.  Not per sample; two frames sent, no
        waiting; send errors are counted (``tx_errors``), never raised.
        """
        self.node_state = NODE_IDLE
        msg = self._drive_msg
        self._drive.pack_into(msg.data, 0.0, self._last16)
        try:
            self.bus.send(msg)
        except pycan.CanError:
            self.counters[C_TX_ERRORS] += 1
        self._heartbeat()

    def mark_run_start(self) -> None:
        """A run starts: :meth:`statistics` counts from here.  Not per sample."""
        self._run_base = self.counters.copy()
        self._run_round_trip = self._n_round_trip

    # ------------------------------------------------------------------ not per sample
    def statistics(self) -> dict[str, Any]:
        """Counters since the run start (see :data:`COUNTERS`; before any run: since
        the driver opened), the gateway's state, round-trip percentiles [us]."""
        counts = self.counters - self._run_base
        stats: dict[str, Any] = {name: int(counts[i]) for i, name in enumerate(COUNTERS)}
        stats.update(super().statistics(), gateway_state=int(self._gateway_state),
                     node_state=int(self.node_state))
        trips = self.round_trips_us(since_run_start=True)
        if trips.size:
            stats["round_trip_us"] = {"p50": float(np.percentile(trips, 50)),
                                      "p99": float(np.percentile(trips, 99)),
                                      "max": float(trips.max()), "n": int(trips.size)}
        return stats

    def round_trips_us(self, since_run_start: bool = False) -> np.ndarray:
        """The kept round trips, sensor sample complete -> drive frame sent [us] (a copy),
        oldest first."""
        size = self._round_trip.size
        first = self._run_round_trip if since_run_start else 0
        first = max(first, self._n_round_trip - size)
        index = np.arange(first, self._n_round_trip) % size
        return self._round_trip[index] * 1e-3

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> CanDriver:
        """The CAN backend of a loaded config (``[driver.can]``, ``[loop]``; not configured).

        ``overrides`` are the keyword options of :class:`CanDriver` (``bus``,
        ``latency_capacity``).  Not real-time.
        """
        return cls(config.sample_rate_hz, config.driver.settings_of("can"), **overrides)

    def _on_close(self) -> None:
        """Shut the bus down if the driver opened it.  Not real-time."""
        if self._own_bus and self.bus is not None:
            self.bus.shutdown()
