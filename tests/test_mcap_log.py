"""The MCAP logger (nsbc_rt.service.mcap_log) and its reader (nsbc_rt.service.mcap_read),
against rings fed by a producer in the test.

Rings live in tmp_path (the ring accepts any path) and are unlinked by their creator; every
logger subprocess is killed in teardown.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.reader import NonSeekingReader, make_reader

from nsbc_rt.rt.ring import FIELD_INDEX, N_FIELDS, SAMPLE_FIELDS, EventRing, SampleRing
from nsbc_rt.service import mcap_encode
from nsbc_rt.service import mcap_log as ml
from nsbc_rt.service import mcap_read as mr

#: CLOCK_MONOTONIC when the test producer's sample 0 "started" [s]
MONO0 = round(time.monotonic(), 3)


def row_of(k: int, fs: float) -> np.ndarray:
    """The deterministic row the test producer pushes for sample ``k``."""
    row = np.sin(0.001 * k * np.arange(1, N_FIELDS + 1)) + np.arange(N_FIELDS)
    row[FIELD_INDEX["sample"]] = k
    row[FIELD_INDEX["time_s"]] = k / fs
    row[FIELD_INDEX["wake_latency_us"]] = k % 37
    row[FIELD_INDEX["state"]] = 3.0  # RUNNING: the rows of a run
    row[FIELD_INDEX["fault_flags"]] = 1 << 7 if k % 97 == 5 else 0
    row[FIELD_INDEX["cycle_start_s"]] = MONO0 + k / fs + 1e-4 * (k % 3)  # a little jitter
    return row


def rows_of(samples: np.ndarray, fs: float) -> np.ndarray:
    return np.array([row_of(int(k), fs) for k in samples]).reshape(-1, N_FIELDS)


class Producer:
    """Stands in for the hard loop: owns the rings, pushes rows and events."""

    def __init__(self, tmp: Path, capacity: int, fs: float, event_capacity: int = 256):
        self.samples = SampleRing(tmp / "samples", capacity, create=True)
        self.events = EventRing(tmp / "events", event_capacity, create=True)
        self.fs, self.k, self.run_id = fs, 0, 0
        self.manifest = {
            "version": 1, "rig": "test-rig", "run_id": 0, "sample_rate_hz": fs,
            "config_path": "configs/test.toml", "config_toml": "[loop]\nsample_rate_hz = 1\n",
            "controller": "nsbc",
            "model": {"name": "LM1", "num": [1.0, 2.0], "den": [1.0, 0.5, 0.1], "delay_s": 1e-3},
            "design": {"K_r": [[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]]},
            "record": {"name": "synthetic", "scale": 0.2},
            "reference": {"reference_accel": [0.0, 0.1, 0.0], "reference_vel": [0.0, 1e-3, 0.0],
                          "reference_disp": [0.0, 0.0, 1e-6]},
        }
        self.tmp = tmp

    def event(self, kind: str, **fields) -> None:
        fields.update(type=kind, sample=self.samples.write_count, run_id=self.run_id)
        self.events.push(json.dumps(fields).encode())

    def start_run(self, run_id: int) -> Path:
        self.run_id, self.k = run_id, 0
        self.manifest["run_id"] = run_id
        path = self.tmp / f"run-{run_id}.manifest.json"
        path.write_text(json.dumps(self.manifest))
        info = {"run_id": run_id, "manifest": str(path)}
        Path(f"{self.samples.path}.run.json").write_text(json.dumps(info))
        self.samples.reset(run_id)
        # sample 0's wall clock, as the loop's wall_time says it: MONO0 on the wall clock
        t0 = time.time_ns() - round((time.monotonic() - MONO0) * 1e9)
        self.event("run_start", sample_rate_hz=self.fs, t0_unix_ns=t0, **info)
        return path

    def push(self, n: int) -> None:
        for _ in range(n):
            self.samples.push(row_of(self.k, self.fs))
            self.k += 1

    def push_realtime(self, seconds: float, batch: int = 50) -> None:
        """Push at ``fs`` in batches, on absolute deadlines."""
        t0, n0 = time.monotonic(), self.k
        while self.k - n0 < round(seconds * self.fs):
            self.push(batch)
            deadline = t0 + (self.k - n0) / self.fs
            time.sleep(max(0.0, deadline - time.monotonic()))

    def end_run(self) -> None:
        self.event("run_end", samples=self.k, state="IDLE")

    def close(self) -> None:
        self.samples.close()
        self.events.close()


@pytest.fixture
def producer(tmp_path):
    made: list[Producer] = []

    def make(capacity: int = 20000, fs: float = 1000.0, event_capacity: int = 256) -> Producer:
        made.append(Producer(tmp_path, capacity, fs, event_capacity))
        return made[-1]

    yield make
    for p in made:
        p.close()
    assert not (tmp_path / "samples").exists() and not (tmp_path / "events").exists()


@pytest.fixture
def logger_proc(tmp_path):
    """``start(out, *args)``: the logger as a subprocess, ready (attached) on return."""
    procs: list[subprocess.Popen] = []

    def start(out: Path, *args: str) -> subprocess.Popen:
        err = open(tmp_path / f"logger{len(procs)}.err", "w+")  # noqa: SIM115
        proc = subprocess.Popen(
            [sys.executable, "-m", "nsbc_rt.service.mcap_log", "--samples",
             str(tmp_path / "samples"), "--events", str(tmp_path / "events"), "--out", str(out),
             *args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        proc.err = err
        procs.append(proc)
        deadline = time.monotonic() + 30
        while "attached to" not in Path(err.name).read_text():
            assert proc.poll() is None, Path(err.name).read_text()
            assert time.monotonic() < deadline, "logger did not attach"
            time.sleep(0.05)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        proc.err.close()


def wait_complete(path: Path, timeout: float = 20.0) -> dict:
    """read_run of the run of ``path`` once its run_end is there and its footer written."""
    deadline = time.monotonic() + timeout
    while True:
        if path.exists():
            part = mr.read_part(path)
            if part.ended and not part.truncated:
                return mr.read_run(path)
        assert time.monotonic() < deadline, f"{path} not complete"
        time.sleep(0.05)


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0, Path(proc.err.name).read_text()


# ------------------------------------------------------------------------- encoding


def test_block_codec_round_trip_and_layout():
    rows = rows_of(np.arange(100, 137), 1000.0)
    data = ml.encode_block(rows)
    assert len(data) == 4 + N_FIELDS * 8 * (37 + 1)
    np.testing.assert_array_equal(mr.decode_block(data), rows)
    # raw little-endian columns: field j's values start at 4 + j*8*(n+1) + 8
    j = FIELD_INDEX["sigma"]
    col = np.frombuffer(data, "<f8", count=37, offset=4 + j * 8 * 38 + 8)
    np.testing.assert_array_equal(col, rows[:, j])
    with pytest.raises(mr.LogReadError):
        mr.decode_block(data[:-8])


def test_cdr_blocks_decode_with_foxglove_ros2_decoder(tmp_path):
    import mcap_ros2.decoder as mcap_ros2  # mcap-ros2-support, in the [test] extra
    from mcap.writer import Writer

    rows = rows_of(np.arange(50), 500.0)
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    sid = w.register_schema("nsbc_rt/msg/SampleBlock", "ros2msg",
                            ml.sample_block_msgdef().encode())
    cid = w.register_channel(mr.SAMPLES_TOPIC, "cdr", sid)
    w.add_message(cid, 1, ml.encode_block(rows), 1)
    w.finish()
    buf.seek(0)
    reader = make_reader(buf, decoder_factories=[mcap_ros2.DecoderFactory()])
    (_, _, _, msg), = reader.iter_decoded_messages()
    for j, name in enumerate(SAMPLE_FIELDS):
        np.testing.assert_array_equal(getattr(msg, name), rows[:, j])


def test_schema_files_match_the_ring_layout():
    assert ml.sample_block_msgdef().count("float64[]") == N_FIELDS
    for path in mr.SCHEMA_DIR.glob("*.json"):
        json.loads(path.read_text())
    props = json.loads((mr.SCHEMA_DIR / "samples_decimated.schema.json").read_text())["properties"]
    assert list(props) == [*SAMPLE_FIELDS, *mcap_encode.PLOT_EXTRA_FIELDS]
    assert mcap_encode.plot_fields() == list(props)


def test_decimator_keeps_one_in_d_with_window_maxima_and_flags():
    fs, d = 1000.0, 10
    rows = rows_of(np.arange(95), fs)
    dec = ml._Decimator(d)
    out = []
    for lo, hi in ((0, 33), (33, 61), (61, 95)):
        out += [(lo + i, maxes, flags) for i, maxes, flags in dec(rows[lo:hi])]
    kept = [int(rows[i, 0]) for i, _, _ in out]
    assert kept == list(range(0, 95, d))
    lat = rows[:, FIELD_INDEX["wake_latency_us"]]
    flags = rows[:, FIELD_INDEX["fault_flags"]].astype(int)
    for i, maxes, ored in out:
        k = int(rows[i, 0])
        window = slice(max(0, k - d + 1), k + 1)
        assert maxes[0] == lat[window].max()
        assert ored == np.bitwise_or.reduce(flags[window])
    assert any(ored for _, _, ored in out)  # sample 5's flag shows at sample 10


def test_plot_message_leaves_out_what_json_cannot_carry():
    row = row_of(20, 1000.0)
    row[FIELD_INDEX["sigma"]] = np.nan
    row[FIELD_INDEX["table_accel"]] = np.inf
    msg = json.loads(mcap_encode.plot_message(row, np.array([3.0, np.nan]), 1 << 7 | 1))
    assert "sigma" not in msg and "table_accel" not in msg and "compute_us_max" not in msg
    assert msg["sample"] == 20 and isinstance(msg["sample"], int)
    assert msg["state_name"] == "RUNNING" and msg["faults"] == "DRIVE_STROKE,DIVERGENCE"
    assert msg["fault_flags_any"] == 129 and msg["wake_latency_us_max"] == 3.0


def test_a_format_1_file_is_still_read(tmp_path):
    """Format 1: the manifest attached uncompressed as manifest.json, no clock offset."""
    from mcap.writer import Writer

    manifest = json.dumps({"sample_rate_hz": 500.0, "rig": "old"}).encode()
    path = tmp_path / "run_000001.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("nsbc_run", {"format": "nsbc-rt-log/1", "run_id": "1",
                                    "run_key": "1/m", "sample_rate_hz": "500.0",
                                    "t0_unix_ns": "123"})
        w.add_attachment(0, 0, "manifest.json", "application/json", manifest)
        sid = w.register_schema("nsbc_rt/msg/SampleBlock", "ros2msg",
                                ml.sample_block_msgdef().encode())
        cid = w.register_channel(mr.SAMPLES_TOPIC, "cdr", sid)
        w.add_message(cid, 1, ml.encode_block(rows_of(np.arange(30), 500.0)), 1)
        w.finish()
    run = mr.read_run(path)
    assert run["manifest"] == {"sample_rate_hz": 500.0, "rig": "old"}
    assert run["monotonic_to_unix_ns"] is None and run["t0_unix_ns"] == 123
    np.testing.assert_array_equal(run["sample"], np.arange(30))


# ------------------------------------------------------------------------- runs


def read_blocks(paths) -> np.ndarray:
    """Sample numbers of every block of every part, as stored (duplicates kept)."""
    return np.concatenate([b[:, 0] for p in paths for b in mr.read_part(p).blocks])


def test_full_run_every_sample_manifest_and_events(producer, logger_proc, tmp_path):
    out = tmp_path / "logs"
    prod = producer(fs=1000.0)
    proc = logger_proc(out)
    manifest_path = prod.start_run(42)
    prod.push_realtime(1.0)
    prod.event("fault", flags=3, value=float("nan"))
    prod.push(2345)
    prod.end_run()
    run = wait_complete(out / "run_000042.mcap")
    stop(proc)
    n = prod.k
    assert sorted(p.name for p in out.glob("*.mcap")) == ["run_000042.mcap"]
    np.testing.assert_array_equal(run["sample"], np.arange(n))
    np.testing.assert_array_equal(np.column_stack([run[f] for f in SAMPLE_FIELDS]),
                                  rows_of(np.arange(n), prod.fs))
    assert run["dropped"] == run["dropped_reported"] == run["duplicates"] == 0
    assert run["manifest"] == json.loads(manifest_path.read_text()) == prod.manifest
    kinds = [ev["type"] for ev in run["events"]]
    assert kinds == ["run_start", "fault", "run_end", "logger_summary"]
    assert run["events"][1]["value"] is None  # NaN is not JSON: stored as null
    assert run["run_id"] == 42 and run["sample_rate_hz"] == 1000.0

    with open(out / "run_000042.mcap", "rb") as f:  # the mcap library, with its summary
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        topics = {c.id: c.topic for c in reader.get_summary().channels.values()}
        counts = {topics[i]: c for i, c in stats.channel_message_counts.items()}
        blocks = mr.read_part(out / "run_000042.mcap").blocks
        assert counts[mr.SAMPLES_TOPIC] == len(blocks) >= n // 50
        assert sum(len(b) for b in blocks) == n and max(len(b) for b in blocks) == 50
        assert counts[mr.DECIMATED_TOPIC] == len(range(0, n, 10))
        assert stats.chunk_count >= 2
        attachments = {a.name: a for a in reader.iter_attachments()}
        assert list(attachments) == ["manifest.json.zst"]  # the reference and config once
        manifest = attachments["manifest.json.zst"]
        assert manifest.media_type == "application/zstd"
        assert zstandard.decompress(manifest.data) == manifest_path.read_bytes()
        assert len(manifest.data) < len(manifest_path.read_bytes())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert metadata["nsbc_summary"]["samples_written"] == str(n)
        assert metadata["nsbc_summary"]["ended"] == "true"
        assert metadata["nsbc_manifest"]["rig"] == "test-rig"
        dec = [json.loads(m.data) for _, _, m in reader.iter_messages(mr.DECIMATED_TOPIC)]
        assert [d["sample"] for d in dec] == list(range(0, n, 10))
        times = [m.log_time for _, _, m in reader.iter_messages(mr.SAMPLES_TOPIC)]
        assert times == sorted(times)
        # wall clock: the row's cycle_start_s through one offset, taken when the part opened
        offset = int(metadata["nsbc_run"]["monotonic_to_unix_ns"])
        starts = [b[0, FIELD_INDEX["cycle_start_s"]] for b in blocks]
        assert times == [offset + round(c * 1e9) for c in starts]
        assert abs(offset - (time.time_ns() - time.monotonic_ns())) < 5e9
        logs = [json.loads(m.data) for _, _, m in reader.iter_messages(mr.LOG_TOPIC)]
        assert [lg["level"] for lg in logs] == [2, 4, 2, 1]  # start, fault, end, summary
        assert "fault" in logs[1]["message"] and logs[1]["name"] == "nsbc-rt/loop"


def test_rows_after_the_run_are_not_logged(producer, logger_proc, tmp_path):
    """The loop keeps pushing (IDLE) rows after a run; they are not part of it, even
    when the logger reads them before it sees run_end."""
    out = tmp_path / "logs"
    prod = producer(fs=1000.0)
    proc = logger_proc(out)
    prod.start_run(7)
    prod.push(1234)
    idle = row_of(0, prod.fs)
    for k in range(1234, 1500):  # back at rest: state IDLE
        idle[FIELD_INDEX["sample"]] = k
        idle[FIELD_INDEX["state"]] = 0.0
        prod.samples.push(idle)
    time.sleep(0.3)  # the logger polls these idle rows before run_end arrives
    prod.k = 1234
    prod.end_run()
    run = wait_complete(out / "run_000007.mcap")
    stop(proc)
    np.testing.assert_array_equal(run["sample"], np.arange(1234))
    assert run["dropped"] == 0


def salvage_with_mcap_library(path: Path) -> int:
    """Sample blocks that the mcap library's linear reader yields before the file ends."""
    count = 0
    with open(path, "rb") as f:
        try:
            for _, channel, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                count += channel.topic == mr.SAMPLES_TOPIC
        except Exception:  # noqa: BLE001 - the file has no footer: the reader stops at its end
            pass
    return count


def test_sigkill_then_restart_holds_every_sample_once(producer, logger_proc, tmp_path):
    out = tmp_path / "logs"
    prod = producer(capacity=20000, fs=2000.0, event_capacity=16)  # the ring holds 10 s
    first = logger_proc(out)
    prod.start_run(7)
    prod.push_realtime(2.5)
    prod.event("state", state="RUNNING")
    prod.push_realtime(0.5)
    first.kill()
    first.wait(10)
    part1 = out / "run_000007.mcap"
    killed = mr.read_run(part1, siblings=False)
    assert killed["truncated"] == [True] and not killed["complete"]
    m = len(killed["sample"])
    assert m > 0
    np.testing.assert_array_equal(killed["sample"], np.arange(m))  # a prefix, no gap
    assert salvage_with_mcap_library(part1) == len(mr.read_part(part1).blocks)

    prod.push_realtime(1.0)  # while no logger runs
    for i in range(20):  # overruns the event ring: the run_start is gone, run.json remains
        prod.event("state", state="RUNNING", i=i)
    second = logger_proc(out)
    prod.push_realtime(1.0)
    prod.end_run()
    part2 = out / "run_000007_part2.mcap"
    run = wait_complete(part2)
    stop(second)
    assert mr.run_parts(part1) == [part1, part2]
    stored = read_blocks([part1, part2])
    assert len(stored) == prod.k  # every sample exactly once over the two parts
    np.testing.assert_array_equal(np.sort(stored), np.arange(prod.k))
    np.testing.assert_array_equal(run["sample"], np.arange(prod.k))
    assert run["dropped"] == 0 and run["duplicates"] == 0 and run["complete"]
    assert run["manifest"] == prod.manifest
    kinds = [ev["type"] for ev in run["events"]]
    assert kinds[0] == "run_start" and "logger_part" in kinds and kinds[-2:] == [
        "run_end", "logger_summary"]
    assert "logger_events_dropped" in kinds  # events overwritten while no logger ran
    meta1, meta2 = (mr.read_part(p).run for p in (part1, part2))
    assert meta1["run_key"] == meta2["run_key"] and meta1["t0_unix_ns"] == meta2["t0_unix_ns"]
    assert meta1["monotonic_to_unix_ns"] == meta2["monotonic_to_unix_ns"]  # one clock
    assert int(meta2["first_sample"]) == m  # starts right after the last sample on disk
    said = Path(second.err.name).read_text()
    assert f"run 7: resuming after run_000007.mcap from sample {m}" in said, said


def test_a_logger_started_during_a_run_writes_it_from_sample_0(producer, logger_proc,
                                                                tmp_path):
    """Nothing to resume (no part on disk): the logger says it writes the run."""
    out = tmp_path / "logs"
    prod = producer(fs=1000.0)
    prod.start_run(9)
    prod.push(500)
    proc = logger_proc(out)
    prod.push(500)
    prod.end_run()
    run = wait_complete(out / "run_000009.mcap")
    stop(proc)
    np.testing.assert_array_equal(run["sample"], np.arange(1000))
    said = Path(proc.err.name).read_text()
    assert "run 9: writing" in said and "resuming" not in said, said


def test_overrun_while_logger_is_stopped_counts_dropped(producer, logger_proc, tmp_path):
    out = tmp_path / "logs"
    prod = producer(capacity=1000, fs=1000.0)
    proc = logger_proc(out)
    prod.start_run(3)
    prod.push_realtime(0.5)
    time.sleep(0.2)
    proc.send_signal(signal.SIGSTOP)
    try:
        prod.push(3500)  # 3.5 x the capacity
    finally:
        proc.send_signal(signal.SIGCONT)
    prod.push_realtime(0.5)
    prod.end_run()
    run = wait_complete(out / "run_000003.mcap")
    stop(proc)
    missing = prod.k - len(run["sample"])
    assert missing >= 2500
    assert run["dropped"] == run["dropped_reported"] == missing
    summary = mr.read_part(out / "run_000003.mcap").metadata["nsbc_summary"]
    assert summary["dropped_samples"] == str(missing)
    gap = np.flatnonzero(np.diff(run["sample"]) != 1)
    assert len(gap) == 1  # one hole, rows on both sides intact
    np.testing.assert_array_equal(np.column_stack([run[f] for f in SAMPLE_FIELDS]),
                                  rows_of(run["sample"], prod.fs))


def run_in_thread(prod: Producer, out: Path, **options):
    stop_event = threading.Event()
    files: list = []
    thread = threading.Thread(target=lambda: files.extend(ml.run_logger(
        prod.samples.path, prod.events.path, out, stop_event, **options)))
    thread.start()
    return stop_event, thread, files


def test_truncated_files_read_to_their_last_complete_chunk(producer, tmp_path):
    out = tmp_path / "logs"
    prod = producer(fs=1000.0)
    stop_event, thread, _ = run_in_thread(prod, out, chunk_size=16 * 1024)
    prod.start_run(5)
    prod.push(6000)
    prod.end_run()
    full = wait_complete(out / "run_000005.mcap")
    stop_event.set()
    thread.join(10)
    data = (out / "run_000005.mcap").read_bytes()
    previous = -1
    for cut in np.linspace(len(data) * 0.2, len(data) - 1, 25).astype(int):
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        run = mr.read_run(path, siblings=False)
        n = len(run["sample"])
        np.testing.assert_array_equal(run["sample"], np.arange(n))
        assert previous <= n <= 6000 and run["manifest"] == full["manifest"]
        assert run["truncated"] == [True]
        tail = mr.read_part(path, tail=True)
        assert ml._resume_point(tail)[0] == n  # what a restarted logger would continue from
        previous = n
    header_only = tmp_path / "header_only.mcap"
    header_only.write_bytes(data[:40])  # cut before the nsbc_run metadata
    with pytest.raises(mr.LogReadError):
        mr.read_run(header_only, siblings=False)


def test_reused_run_id_and_ring_reset_never_overwrite(producer, tmp_path):
    out = tmp_path / "logs"
    prod = producer(fs=500.0)
    stop_event, thread, files = run_in_thread(prod, out)
    prod.start_run(9)
    prod.push(700)
    prod.end_run()
    wait_complete(out / "run_000009.mcap")
    prod.start_run(9)  # same id again: a new file
    prod.push(300)
    time.sleep(0.3)  # let the logger read them before the ring is reset
    prod.start_run(10)  # no run_end for the second run 9
    prod.push(200)
    prod.end_run()
    wait_complete(out / "run_000010.mcap")
    stop_event.set()
    thread.join(10)
    assert [f.name for f in files] == ["run_000009.mcap", "run_000009-2.mcap", "run_000010.mcap"]
    assert len(mr.read_run(out / "run_000009.mcap")["sample"]) == 700
    second = mr.read_run(out / "run_000009-2.mcap")
    assert not second["complete"] and len(second["sample"]) == 300
    assert mr.read_part(out / "run_000009-2.mcap").metadata["nsbc_summary"]["reason"].startswith(
        "new run_start")


def test_mcap_cli_accepts_the_file(producer, tmp_path):
    """The Go ``mcap`` CLI where it is installed, else ``pymcap-cli`` (the [test] extra)."""
    cli = shutil.which("mcap") or str(Path(sys.executable).with_name("pymcap-cli"))
    if not Path(cli).exists():
        pytest.skip("neither the mcap CLI nor pymcap-cli is installed")
    out = tmp_path / "logs"
    prod = producer(fs=1000.0)
    stop_event, thread, _ = run_in_thread(prod, out)
    prod.start_run(1)
    prod.push(3000)
    prod.end_run()
    wait_complete(out / "run_000001.mcap")
    stop_event.set()
    thread.join(10)
    path = str(out / "run_000001.mcap")
    subprocess.run([cli, "doctor", path], check=True, capture_output=True)
    info = subprocess.run([cli, "info", path], check=True, capture_output=True, text=True)
    assert mr.SAMPLES_TOPIC in info.stdout and mr.LOG_TOPIC in info.stdout


@pytest.mark.slow
def test_logger_cpu_at_5khz(producer, logger_proc, tmp_path):
    """Logger CPU time / wall time while the producer pushes 5000 rows/s for 10 s."""
    out = tmp_path / "logs"
    prod = producer(capacity=50000, fs=5000.0)
    proc = logger_proc(out)
    prod.start_run(11)
    prod.push_realtime(1.0)  # warm-up

    def cpu_s() -> float:
        fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    c0, t0 = cpu_s(), time.monotonic()
    prod.push_realtime(10.0)
    share = (cpu_s() - c0) / (time.monotonic() - t0)
    prod.end_run()
    run = wait_complete(out / "run_000011.mcap", timeout=60)
    stop(proc)
    size = (out / "run_000011.mcap").stat().st_size
    print(f"\nlogger CPU at 5 kHz: {100 * share:.1f} % of a core; "
          f"{size / 1e6 / (prod.k / prod.fs) * 60:.1f} MB/min")
    assert run["dropped"] == 0 and len(run["sample"]) == prod.k
    assert share < 0.15


def test_sigterm_mid_run_then_restart_continues_in_part2(producer, tmp_path):
    out = tmp_path / "logs"
    prod = producer(fs=1000.0)
    stop_event, thread, _ = run_in_thread(prod, out)
    prod.start_run(21)
    prod.push(1500)
    time.sleep(0.3)
    stop_event.set()  # what SIGTERM does in the process
    thread.join(10)
    part1 = mr.read_part(out / "run_000021.mcap")
    assert not part1.truncated and not part1.ended  # footer written, run still open
    assert part1.metadata["nsbc_summary"]["reason"] == "logger stopped"
    prod.push(700)
    stop_event, thread, files = run_in_thread(prod, out)
    time.sleep(0.3)
    prod.push(800)
    prod.end_run()
    run = wait_complete(out / "run_000021_part2.mcap")
    stop_event.set()
    thread.join(10)
    assert [f.name for f in files] == ["run_000021_part2.mcap"]
    assert len(read_blocks(mr.run_parts(out / "run_000021.mcap"))) == prod.k == 3000
    np.testing.assert_array_equal(run["sample"], np.arange(3000))
    assert run["complete"] and run["dropped"] == 0


def test_chunks_close_at_max_chunk_age_and_the_part_is_synced(producer, tmp_path,
                                                              monkeypatch):
    """Time-bounded chunks (what a killed logger or a power cut loses) and fdatasync."""
    from nsbc_rt.service import mcap_part

    synced: list[float] = []
    real_sync = os.fdatasync

    def sync(fd: int) -> None:
        synced.append(time.monotonic())
        real_sync(fd)

    monkeypatch.setattr(mcap_part.os, "fdatasync", sync)
    out = tmp_path / "logs"
    prod = producer(fs=1000.0)
    stop_event, thread, _ = run_in_thread(prod, out, max_chunk_age_s=0.2, sync_s=0.5)
    prod.start_run(31)
    prod.push_realtime(2.0)
    prod.end_run()
    wait_complete(out / "run_000031.mcap")
    stop_event.set()
    thread.join(10)
    with open(out / "run_000031.mcap", "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    # 1 kHz fills a 256 KiB chunk in 1.8 s: by size alone, 2 s would make 2 chunks
    spans = np.diff(sorted(c.message_start_time for c in chunks)) / 1e9  # sample time
    assert len(chunks) >= 5 and spans.max() < 0.8, spans
    assert 2 <= len(synced) <= 5 and np.diff(synced).min() >= 0.5 - 0.05
