"""Benchmark: the CAN path of the hardware-in-the-loop setup, at 1 kHz.

All in one run, one after the other:

1. **Codec cost per sample**: cantools ``decode`` of the two sensor frames plus
   ``encode`` of the drive frame, against the packers :mod:`nsbc_rt.drivers.can.protocol`
   precomputes from the same DBC (what the driver uses).
2. **One-way bus latency**: a sender process sends an 8-byte frame every 1 ms with
   its ``CLOCK_MONOTONIC`` send time in the data; this process receives it and
   takes the difference.  On the cross-process ``nsbc_ipc`` bus (broker paced at
   1 Mbit/s, and unpaced), and, as the baseline, python-can's in-process
   ``virtual`` interface (sender thread in this process).
3. **Bus load** of classic CAN at 1 Mbit/s from the DBC's frames and rates
   (worst-case stuffing and nominal), and the load the paced broker measured.

The loop round trip (sensor sample complete -> drive frame sent, in the daemon's
hard loop with the NSBC step) is measured by the driver on every sample of a real
HIL run and logged in the run's ``run_end`` event; ``tests/test_hil_can.py``
prints it (``pytest -s``).

Run::

    python benchmarks/bench_can.py [--duration 20] [--priority 80] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from nsbc_rt.drivers.can.protocol import DEFAULT_DBC, load_protocol  # noqa: E402
from nsbc_rt.drivers.canbus.wire import frame_bits  # noqa: E402


def percentiles(values_us: np.ndarray) -> dict:
    v = np.asarray(values_us, dtype=float)
    return {"n": int(v.size), "p50": float(np.percentile(v, 50)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def codec_cost(n: int = 20000) -> dict:
    import cantools

    db = cantools.database.load_file(str(DEFAULT_DBC))
    accel, disp, drive = (db.get_message_by_name(x) for x in ("SENSOR_ACCEL", "SENSOR_DISP",
                                                              "DRIVE_CMD"))
    a_data = accel.encode({"Accel1": 1.0, "Accel2": 1.0, "SampleCounter": 5, "Status": 0,
                           "Crc": 0})
    d_data = disp.encode({"Disp": 0.01, "SampleCounter": 5, "Crc": 0})
    t0 = time.perf_counter_ns()
    for k in range(n):
        accel.decode(a_data)
        disp.decode(d_data)
        drive.encode({"Drive": 0.001 * (k % 7), "SampleCounter": k & 0xFFFF, "Crc": 0})
    cantools_us = (time.perf_counter_ns() - t0) / n / 1e3
    p = load_protocol()
    pa, pd, pdr = p["SENSOR_ACCEL"], p["SENSOR_DISP"], p["DRIVE_CMD"]
    a_buf, d_buf, out = bytearray(a_data), bytearray(d_data), bytearray(8)
    t0 = time.perf_counter_ns()
    for k in range(n):
        pa.crc_ok(a_buf)
        pa.unpack(a_buf)
        pd.crc_ok(d_buf)
        pd.unpack(d_buf)
        pdr.pack_into(out, 0.001 * (k % 7), k & 0xFFFF)
    packer_us = (time.perf_counter_ns() - t0) / n / 1e3
    return {"cantools_us_per_sample": cantools_us, "packers_us_per_sample": packer_us,
            "note": "packers include the CRC-8 checks and computation; cantools does not"}


_SENDER = """
import can, sys, time
bus = can.Bus(interface='nsbc_ipc', channel=sys.argv[1])
n = int(sys.argv[2])
next_t = time.monotonic_ns()
for k in range(n):
    next_t += 1_000_000
    while time.monotonic_ns() < next_t - 50_000:
        time.sleep(0.0002)
    bus.send(can.Message(arbitration_id=0x123, is_extended_id=False,
                         data=time.monotonic_ns().to_bytes(8, 'little')))
time.sleep(0.2)
bus.shutdown()
"""


def one_way(bus_rx: can.BusABC, n: int, start_sender) -> dict:
    start_sender()
    lat = []
    while len(lat) < n:
        msg = bus_rx.recv(timeout=5)
        if msg is None:
            break
        if msg.arbitration_id == 0x123:
            lat.append((time.monotonic_ns() - int.from_bytes(msg.data, "little")) / 1e3)
    return percentiles(np.array(lat))


def start_broker(channel: str, bitrate: int, priority: int) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "nsbc_rt.drivers.canbus.broker", "--channel",
                             channel, "--bitrate", str(bitrate), "--priority", str(priority)],
                            stdout=subprocess.PIPE, text=True, cwd=REPO)
    assert "listening" in proc.stdout.readline()
    return proc


def stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    out, _ = proc.communicate(timeout=30)
    return out


def bus_load() -> dict:
    p = load_protocol()
    per_second = {"SENSOR_ACCEL": 1000, "SENSOR_DISP": 1000, "DRIVE_CMD": 1000,
                  "HEARTBEAT_CONTROLLER": 10, "HEARTBEAT_GATEWAY": 10}
    worst = sum(r * frame_bits(p[n].length, False) for n, r in per_second.items())
    nominal = sum(r * frame_bits(p[n].length, False, stuffed=False)
                  for n, r in per_second.items())
    return {"worst_case_percent_at_1Mbit": worst / 1e4, "nominal_percent_at_1Mbit": nominal / 1e4,
            "bits_per_second_worst": worst}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--priority", type=int, default=80)
    parser.add_argument("--json")
    args = parser.parse_args()
    n = int(args.duration * 1000)
    result: dict = {"load_average": os.getloadavg(), "codec": codec_cost(), "bus_load": bus_load()}
    with tempfile.TemporaryDirectory() as folder:
        for label, bitrate in (("nsbc_ipc_paced_1Mbit", 1_000_000), ("nsbc_ipc_unpaced", 0)):
            channel = f"{folder}/{label}"
            broker = start_broker(channel, bitrate, args.priority + 5 if args.priority else 0)
            rx = can.Bus(interface="nsbc_ipc", channel=channel)
            if args.priority:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
            result[f"one_way_{label}_us"] = one_way(rx, n, lambda ch=channel: subprocess.Popen(
                [sys.executable, "-c", _SENDER, ch, str(n)], cwd=REPO))
            if args.priority:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            rx.shutdown()
            stop(broker)
        virtual_rx = can.Bus(interface="virtual", channel="bench")
        virtual_tx = can.Bus(interface="virtual", channel="bench")

        def sender():
            next_t = time.monotonic_ns()
            for _ in range(n):
                next_t += 1_000_000
                while time.monotonic_ns() < next_t - 50_000:
                    time.sleep(0.0002)
                virtual_tx.send(can.Message(arbitration_id=0x123, is_extended_id=False,
                                            data=time.monotonic_ns().to_bytes(8, "little")))

        result["one_way_virtual_in_process_us"] = one_way(
            virtual_rx, n, lambda: threading.Thread(target=sender, daemon=True).start())
        virtual_rx.shutdown()
        virtual_tx.shutdown()
    result["load_average_after"] = os.getloadavg()
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
