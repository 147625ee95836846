"""The log survives a full disk, a killed logger and a power cut (issue 12).

The logger runs against rings a test producer feeds (tests/test_mcap_log.py's
``Producer``), writing onto a 3 MiB tmpfs that the test fills mid-run; ``nsbc-rt log
recover`` (nsbc_rt.service.log_recover) turns the parts it leaves into files the standard
``mcap`` reader reads with CRC validation; retention (nsbc_rt.service.retention) and the
free-space check before ARM (nsbc_rt.service.diskspace).

Every tmpfs is unmounted, every logger process killed and every ring and control block
unlinked in the fixtures' teardown.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zstandard
from helpers import tmpfs
from mcap.reader import make_reader
from test_mcap_log import Producer, rows_of

from nsbc_rt import cli
from nsbc_rt.config import load_config
from nsbc_rt.errors import ConfigError, NsbcError
from nsbc_rt.rt.control_block import ControlBlock
from nsbc_rt.rt.ring import F_SAMPLE, FIELD_INDEX, N_FIELDS
from nsbc_rt.service import diskspace, log_recover, mcap_logger, retention
from nsbc_rt.service import mcap_log as ml
from nsbc_rt.service import mcap_read as mr
from nsbc_rt.service.mcap_records import parse_records

MIB = 1024 * 1024
REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------ fixtures

@pytest.fixture
def producer(tmp_path):
    made: list[Producer] = []

    def make(capacity: int = 20000, fs: float = 1000.0) -> Producer:
        made.append(Producer(tmp_path, capacity, fs))
        return made[-1]

    yield make
    for p in made:
        p.close()
    assert not (tmp_path / "samples").exists() and not (tmp_path / "events").exists()


@pytest.fixture
def control(tmp_path):
    block = ControlBlock(tmp_path / "control", create=True)
    yield block
    block.close()
    assert not (tmp_path / "control").exists()


@pytest.fixture
def logger_proc(tmp_path):
    """``start(out, *args)``: the logger as a subprocess, attached on return; killed in
    teardown.  ``proc.err_text()`` is its stderr so far."""
    procs: list[subprocess.Popen] = []

    def start(out: Path, *args: str) -> subprocess.Popen:
        err_path = tmp_path / f"logger{len(procs)}.err"
        err = open(err_path, "w+")  # noqa: SIM115 - closed in teardown
        proc = subprocess.Popen(
            [sys.executable, "-m", "nsbc_rt.service.mcap_log", "--samples",
             str(tmp_path / "samples"), "--events", str(tmp_path / "events"), "--out", str(out),
             *args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        proc.err = err
        proc.err_text = err_path.read_text
        procs.append(proc)
        deadline = time.monotonic() + 30
        while "attached to" not in err_path.read_text():
            assert proc.poll() is None, err_path.read_text()
            assert time.monotonic() < deadline, "logger did not attach"
            time.sleep(0.05)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        proc.err.close()


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MiB tmpfs mounted at ``tmp_path / "disk"``; unmounted in teardown."""
    with tmpfs(tmp_path / "disk", "3m") as mnt:
        yield mnt


def fill(folder: Path) -> Path:
    """Write ``folder / "filler"`` until the file system is full."""
    path = folder / "filler"
    block = os.urandom(64 * 1024)
    with open(path, "wb", buffering=0) as f:
        try:
            while True:
                f.write(block)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
        for size in (4096, 512, 64, 8, 1):  # what is left in the last pages
            try:
                while True:
                    f.write(block[:size])
            except OSError:
                pass
    return path


def run_in_thread(prod: Producer, out: Path, **options):
    stop_event = threading.Event()
    thread = threading.Thread(target=ml.run_logger, args=(
        prod.samples.path, prod.events.path, out, stop_event), kwargs=options)
    thread.start()
    return stop_event, thread


def recovered_rows(path: Path) -> tuple[np.ndarray, list[dict], dict]:
    """Sample rows, events and attachments of ``path`` as the standard mcap reader gives
    them, CRCs checked."""
    blocks, events = [], []
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None
        for _, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic == mr.SAMPLES_TOPIC:
                blocks.append(mr.decode_block(message.data))
            elif channel.topic == mr.EVENTS_TOPIC:
                events.append(json.loads(message.data))
        attachments = {a.name: zstandard.decompress(a.data) if a.name.endswith(".zst")
                       else a.data for a in reader.iter_attachments()}
    rows = np.concatenate(blocks) if blocks else np.empty((0, N_FIELDS))
    return rows, events, attachments


def assert_prefix_as_pushed(rows: np.ndarray, fs: float) -> int:
    """The rows are samples 0..n-1, each once, with the values the producer pushed."""
    n = rows.shape[0]
    np.testing.assert_array_equal(rows[:, F_SAMPLE], np.arange(n))
    np.testing.assert_array_equal(rows, rows_of(np.arange(n), fs))
    return n


def chunk_samples(path: Path) -> list[tuple[int, int]]:
    """``(end offset, samples)`` of each chunk of a finished file, by the mcap library."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        samples = {c.id for c in summary.channels.values() if c.topic == mr.SAMPLES_TOPIC}
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset)
            records = parse_records(f.read(ci.chunk_length))
            n = sum(mr.decode_block(r.data).shape[0] for r in records
                    if getattr(r, "channel_id", None) in samples)
            out.append((ci.chunk_start_offset + ci.chunk_length, n))
    return out


def standard_reader_samples(path: Path) -> int:
    """Sample rows the standard mcap reader yields from ``path`` before it gives up."""
    n = 0
    try:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f, validate_crcs=True).iter_messages():
                if channel.topic == mr.SAMPLES_TOPIC:
                    n += mr.decode_block(message.data).shape[0]
    except Exception:  # noqa: BLE001 - no footer, no summary: the reader stops
        pass
    return n


def wait_complete(path: Path, timeout: float = 20.0) -> dict:
    """read_run of the run of ``path`` once it holds its run_end and its footer (a file
    the logger has just created, still empty, is waited for too)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            part = mr.read_part(path)
            if part.ended and not part.truncated:
                return mr.read_run(path)
        except (FileNotFoundError, mr.LogReadError):
            pass
        assert time.monotonic() < deadline, f"{path} not complete"
        time.sleep(0.05)


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if "ERROR" in line]


# ------------------------------------------------------------------ disk full

@pytest.mark.slow
def test_disk_full_mid_run_sets_log_fault_and_the_logger_lives_on(
        producer, logger_proc, control, small_disk, tmp_path):
    out = small_disk / "runs"
    prod = producer(fs=1000.0)
    proc = logger_proc(out, "--control", str(control.path))
    pid = proc.pid
    prod.start_run(1)
    part1 = out / "run_000001.mcap"
    deadline = time.monotonic() + 10
    while not (part1.exists() and len(mr.read_part(part1).blocks) >= 10):  # 2 chunks
        assert time.monotonic() < deadline, proc.err_text()
        prod.push_realtime(0.1)
    assert control.get("log_fault") == 0
    on_disk = sum(b.shape[0] for b in mr.read_part(part1).blocks)

    filler = fill(small_disk)
    t_full = time.monotonic()
    while control.get("log_fault") == 0 and time.monotonic() - t_full < 3.0:
        prod.push_realtime(0.02, batch=20)
    latency = time.monotonic() - t_full
    assert control.get("log_fault") == errno.ENOSPC, proc.err_text()
    print(f"\nlog_fault = {control.get('log_fault')} {latency:.2f} s after the disk filled")
    assert latency < 1.0, f"log_fault after {latency:.2f} s"
    prod.push(25000)  # more than the ring holds (20 s): the skipped run is consumed anyway
    prod.push_realtime(0.5)
    prod.end_run()
    time.sleep(0.3)
    assert proc.poll() is None and proc.pid == pid
    text = proc.err_text()
    assert "Traceback" not in text
    (line,) = error_lines(text)
    assert "run 1" in line and "No space left on device" in line and "log_fault = 28" in line

    # the next run_start tries again: the disk is still full, one more line, no crash
    prod.start_run(2)
    prod.push_realtime(0.5)
    prod.end_run()
    time.sleep(0.3)
    assert control.get("log_fault") == errno.ENOSPC and proc.poll() is None
    assert len(error_lines(proc.err_text())) == 2

    # space again: the next run is logged whole and log_fault goes back to 0
    filler.unlink()
    prod.start_run(3)
    deadline = time.monotonic() + 5
    while control.get("log_fault") != 0:
        assert time.monotonic() < deadline, proc.err_text()
        prod.push_realtime(0.02, batch=20)
    prod.push_realtime(1.0)
    prod.end_run()
    run3 = wait_complete(out / "run_000003.mcap")
    np.testing.assert_array_equal(run3["sample"], np.arange(prod.k))
    assert run3["dropped"] == 0 and run3["complete"]
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0
    text = proc.err_text()
    assert "Traceback" not in text and len(error_lines(text)) == 2

    # the part the full disk cut: the standard reader finds nothing in it ...
    assert standard_reader_samples(part1) == 0
    # ... and everything up to the last complete chunk once recovered
    rec = log_recover.recover_part(part1, tmp_path / "run1.mcap")
    rows, events, attachments = recovered_rows(tmp_path / "run1.mcap")
    n = assert_prefix_as_pushed(rows, prod.fs)
    assert n == rec.samples >= sum(b.shape[0] for b in mr.read_part(part1).blocks) >= on_disk
    assert events[0]["type"] == "run_start"
    assert attachments["manifest.json.zst"] == (tmp_path / "run-1.manifest.json").read_bytes()


def test_open_failure_at_run_start_skips_the_run_without_a_traceback(
        producer, control, tmp_path, caplog, monkeypatch):
    out = tmp_path / "logs"
    out.mkdir()
    prod = producer()
    logger = ml.McapLogger(prod.samples.path, prod.events.path, out,
                           control_path=control.path)
    assert logger.attach()
    logger.start()

    def refuse(*args, **kwargs):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(mcap_logger, "_PartWriter", refuse)
    prod.start_run(4)
    prod.push(3000)
    logger.poll()
    prod.event("fault", flags=1)
    logger.poll()
    assert control.get("log_fault") == errno.EIO
    assert logger.part is None and logger.run.run_id == 4
    assert logger.cursor == 3000  # consumed, not written
    prod.end_run()
    logger.poll()
    assert logger.run is None
    monkeypatch.undo()
    prod.start_run(5)
    prod.push(100)
    logger.poll()
    assert control.get("log_fault") == 0
    prod.end_run()
    logger.poll()
    logger.close()
    errors = [r for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and errors[0].exc_info is None
    assert "run 4" in errors[0].getMessage() and "errno 5" in errors[0].getMessage()
    assert wait_complete(out / "run_000005.mcap")["complete"]


def test_restarted_logger_skips_leftover_parts_it_cannot_read(producer, logger_proc,
                                                              tmp_path):
    out = tmp_path / "logs"
    prod = producer(fs=1000.0)
    first = logger_proc(out)
    prod.start_run(7)
    prod.push_realtime(1.5)
    first.kill()
    first.wait(10)
    (out / "run_000007_part2.mcap").write_bytes(b"")  # left by a logger on a full disk
    (out / "run_000007_part3.mcap").write_bytes(b"\x89MCAP0\r\n\x01")  # cut in its header
    second = logger_proc(out)
    prod.push_realtime(1.0)
    prod.end_run()
    part4 = out / "run_000007_part4.mcap"
    run = wait_complete(part4)
    assert run["skipped_parts"] == [str(out / "run_000007_part2.mcap"),
                                    str(out / "run_000007_part3.mcap")]
    np.testing.assert_array_equal(run["sample"], np.arange(prod.k))
    second.send_signal(signal.SIGTERM)
    assert second.wait(15) == 0
    assert "Traceback" not in second.err_text() and "exists already" not in second.err_text()
    stored = np.concatenate([b[:, F_SAMPLE] for p in (out / "run_000007.mcap", part4)
                             for b in mr.read_part(p).blocks])
    np.testing.assert_array_equal(np.sort(stored), np.arange(prod.k))  # each sample once
    assert (out / "run_000007_part2.mcap").read_bytes() == b""  # never overwritten


def test_part_name_taken_meanwhile_moves_to_the_next(producer, tmp_path):
    out = tmp_path / "logs"
    out.mkdir()
    prod = producer()
    logger = ml.McapLogger(prod.samples.path, prod.events.path, out)
    assert logger.attach()
    logger.start()
    prod.start_run(8)
    prod.push(10)
    run = ml._Run.from_event({"run_id": 8, "manifest": str(tmp_path / "run-8.manifest.json"),
                              "sample_rate_hz": 1000.0})
    run.base = "run_000008"
    (out / "run_000008_part2.mcap").write_bytes(b"taken")
    logger._open(run, 2, 0, ["run_000008.mcap"])
    assert logger.part.path.name == "run_000008_part3.mcap"
    logger.close()


# ------------------------------------------------------------------ recovery

def write_part(prod: Producer, out: Path, compression: str = "zstd") -> Path:
    """A part written whole (footer) with small chunks, 6000 samples of run 5."""
    stop_event, thread = run_in_thread(prod, out, chunk_size=16 * 1024,
                                       compression=compression)
    prod.start_run(5)
    prod.event("state", state="RUNNING")
    prod.push(6000)
    prod.end_run()
    wait_complete(out / "run_000005.mcap")
    stop_event.set()
    thread.join(10)
    return out / "run_000005.mcap"


@pytest.fixture
def finished_part(producer, tmp_path):
    """``write_part`` with zstd: (path, producer)."""
    prod = producer(fs=1000.0)
    return write_part(prod, tmp_path / "logs"), prod


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_recover_a_part_truncated_at_ten_random_offsets(producer, tmp_path, compression):
    prod = producer(fs=1000.0)
    path = write_part(prod, tmp_path / "logs", compression)
    data = path.read_bytes()
    chunks = chunk_samples(path)
    assert len(chunks) >= 8
    first_chunk = min(end for end, _ in chunks)
    rng = np.random.default_rng(12)
    cuts = sorted(rng.integers(first_chunk - 2000, len(data), 10).tolist())
    salvaged_any = False
    for cut in cuts:
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        in_complete_chunks = sum(n for end, n in chunks if end <= cut)
        try:
            rec = log_recover.recover_part(cut_path, tmp_path / f"rec{cut}.mcap")
        except log_recover.RecoverError as exc:
            assert in_complete_chunks == 0 and "nothing to recover" in str(exc)
            continue
        assert standard_reader_samples(cut_path) == 0
        rows, events, attachments = recovered_rows(tmp_path / f"rec{cut}.mcap")
        n = assert_prefix_as_pushed(rows, prod.fs)
        assert in_complete_chunks <= n == rec.samples <= 6000
        salvaged_any |= n > in_complete_chunks
        assert attachments["manifest.json.zst"] == (tmp_path / "run-5.manifest.json").read_bytes()
        assert [e["type"] for e in events][:2] == ["run_start", "state"]
        part = mr.read_part(tmp_path / f"rec{cut}.mcap")  # the project's reader too
        assert part.run["run_id"] == "5" and not part.truncated
        assert part.metadata["nsbc_recovery"]["source"] == str(cut_path)
    if compression == "none":  # a zstd chunk < 128 KiB is one zstd block: all or nothing
        assert salvaged_any  # a cut chunk gave up its first messages
    # the whole file: every message, nothing salvaged
    rec = log_recover.recover_part(path, tmp_path / "whole.mcap")
    rows, events, _ = recovered_rows(tmp_path / "whole.mcap")
    assert assert_prefix_as_pushed(rows, prod.fs) == 6000
    assert rec.complete and rec.salvaged == 0 and rec.bad_chunks == 0
    assert [e["type"] for e in events] == ["run_start", "state", "run_end", "logger_summary"]
    run = mr.read_run(tmp_path / "whole.mcap", siblings=False)
    assert run["complete"] and run["dropped"] == 0


def test_recover_drops_a_damaged_chunk_and_keeps_the_rest(finished_part, tmp_path):
    path, prod = finished_part
    data = bytearray(path.read_bytes())
    chunks = chunk_samples(path)
    end, n_bad = chunks[3]
    data[end - 40] ^= 0xFF  # one byte inside chunk 3's compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rec = log_recover.recover_part(bad, tmp_path / "rec.mcap")
    rows, _, _ = recovered_rows(tmp_path / "rec.mcap")
    assert rec.bad_chunks == 1 and rec.samples == 6000 - n_bad == rows.shape[0]
    before = sum(n for _, n in chunks[:3])
    np.testing.assert_array_equal(rows[:before], rows_of(np.arange(before), prod.fs))
    assert rows[before, F_SAMPLE] == before + n_bad  # the hole is the damaged chunk


@pytest.mark.slow
def test_recover_the_part_of_a_sigkilled_logger(producer, logger_proc, tmp_path):
    out = tmp_path / "logs"
    prod = producer(fs=2000.0)
    proc = logger_proc(out)
    prod.start_run(9)
    part = out / "run_000009.mcap"
    prod.push_realtime(2.0)
    deadline = time.monotonic() + 10
    while not (part.exists() and len(mr.read_part(part).blocks) >= 20):  # 2 chunks or more
        assert time.monotonic() < deadline, proc.err_text()
        prod.push_realtime(0.1)
    before = sum(b.shape[0] for b in mr.read_part(part).blocks)
    proc.kill()
    proc.wait(10)
    assert standard_reader_samples(part) == 0
    rec = log_recover.recover_part(part)
    assert rec.out == out / "run_000009.recovered.mcap"
    rows, events, _ = recovered_rows(rec.out)
    n = assert_prefix_as_pushed(rows, prod.fs)
    assert n == rec.samples >= sum(b.shape[0] for b in mr.read_part(part).blocks) >= before
    assert events[0]["type"] == "run_start"
    # a logger restarted in that folder ignores the recovered file and writes part 2
    second = logger_proc(out)
    prod.push_realtime(0.5)
    prod.end_run()
    run = wait_complete(out / "run_000009_part2.mcap")
    second.send_signal(signal.SIGTERM)
    assert second.wait(15) == 0
    assert mr.run_parts(part) == [part, out / "run_000009_part2.mcap"]
    np.testing.assert_array_equal(run["sample"], np.arange(prod.k))


def test_log_recover_command_one_line_per_part(finished_part, tmp_path, capsys):
    path, _ = finished_part
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) * 2 // 3])
    header_only = tmp_path / "header.mcap"
    header_only.write_bytes(data[:2000])
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    out = tmp_path / "recovered"
    code = cli.main(["log", "recover", str(cut), str(header_only), str(junk),
                     str(tmp_path / "missing.mcap"), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2
    (ok,) = captured.out.splitlines()
    assert ok.startswith(f"{cut}: no footer") and str(out / "cut.recovered.mcap") in ok
    errors = captured.err.splitlines()
    assert len(errors) == 3 and "Traceback" not in captured.err
    assert "nothing to recover" in errors[0] and "not an MCAP file" in errors[1]
    assert "cannot read" in errors[2]
    assert sorted(p.name for p in out.iterdir()) == ["cut.recovered.mcap"]
    # an existing output is never overwritten
    assert cli.main(["log", "recover", str(cut), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert cli.main(["log", "recover", str(cut)]) == 0
    assert (tmp_path / "cut.recovered.mcap").exists()
    assert cli.main(["log", "recover", str(cut), "--out", f"{tmp_path / 'new'}{os.sep}"]) == 0
    assert (tmp_path / "new" / "cut.recovered.mcap").exists()


def test_recover_on_a_full_disk_leaves_no_output(finished_part, small_disk):
    path, _ = finished_part
    fill(small_disk)
    with pytest.raises(log_recover.RecoverIOError, match="No space left") as info:
        log_recover.recover_part(path, small_disk / "rec.mcap")
    assert isinstance(info.value, OSError) and isinstance(info.value, NsbcError)
    assert not (small_disk / "rec.mcap").exists()


# ------------------------------------------------------------------ retention

def make_run_files(folder: Path, run_id: int, mcap_bytes: int = 1000) -> None:
    (folder / f"run-{run_id}.plan.npz").write_bytes(b"p" * 100)
    (folder / f"run-{run_id}.manifest.json").write_bytes(b"m" * 100)
    (folder / f"run_{run_id:06d}.mcap").write_bytes(b"x" * mcap_bytes)


def test_retention_policy_oldest_first_never_the_newest_or_protected(tmp_path, caplog):
    caplog.set_level("INFO", logger="nsbc_rt.service.retention")
    for run_id in (1, 2, 3, 10, 11):
        make_run_files(tmp_path, run_id)
    (tmp_path / "run_000002_part2.mcap").write_bytes(b"x" * 500)
    (tmp_path / "run_000002-2.mcap").write_bytes(b"x" * 500)
    (tmp_path / "run_000003.recovered.mcap").write_bytes(b"x" * 500)
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / ".mcap_log.lock").write_text("")
    runs = retention.runs_in(tmp_path)
    assert [r.run_id for r in runs] == [1, 2, 3, 10, 11]
    assert len(runs[1].files) == 5 and runs[1].size == 2200
    assert retention.plan_pruning(runs, keep_runs=None, keep_bytes=None) == []
    plan = retention.plan_pruning(runs, keep_runs=2, keep_bytes=None, protect=(2,))
    assert [r.run_id for r in plan] == [1, 3, 10]  # 2 is protected: it stays with 11
    plan = retention.plan_pruning(runs, keep_runs=50, keep_bytes=1300)
    assert [r.run_id for r in plan] == [1, 2, 3, 10]  # never the newest, even over the limit
    removed = retention.prune_runs(tmp_path, keep_runs=3, keep_bytes=10**9, protect=(1,))
    assert [r.run_id for r in removed] == [2, 3]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [".mcap_log.lock", "notes.txt", "run-1.plan.npz", "run-1.manifest.json",
         "run_000001.mcap", "run-10.plan.npz", "run-10.manifest.json", "run_000010.mcap",
         "run-11.plan.npz", "run-11.manifest.json", "run_000011.mcap"])
    lines = [r.getMessage() for r in caplog.records if "pruned" in r.getMessage()]
    assert len(lines) == 2 and lines[0].startswith("retention: pruned run 2 (5 files")
    with pytest.raises(retention.RetentionError):
        retention.plan_pruning(runs, keep_runs=0, keep_bytes=None)


@pytest.mark.slow
def test_logger_prunes_after_each_run(producer, logger_proc, tmp_path):
    out = tmp_path / "logs"
    out.mkdir()
    (out / "keep.txt").write_text("not a run file")
    prod = producer(fs=1000.0)
    proc = logger_proc(out, "--keep-runs", "2", "--keep-bytes", str(10**9))
    for run_id in (1, 2, 3, 4):
        make_run_files(out, run_id, 0)  # the daemon's plan and manifest (no MCAP yet)
        (out / f"run_{run_id:06d}.mcap").unlink()
        prod.start_run(run_id)
        prod.push(500)
        prod.end_run()
        wait_complete(out / f"run_{run_id:06d}.mcap")
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0
    assert [r.run_id for r in retention.runs_in(out)] == [3, 4]
    assert (out / "keep.txt").exists()
    lines = [ln for ln in proc.err_text().splitlines() if "retention: pruned" in ln]
    assert [ln.split("pruned run ")[1].split()[0] for ln in lines] == ["1", "2"]


def test_keep_runs_and_keep_bytes_in_the_config(tmp_path):
    text = (REPO / "configs" / "paper-sim.toml").read_text()
    assert 'run_dir = "runs"' in text
    config = tmp_path / "c.toml"
    config.write_text(text.replace('run_dir = "runs"',
                                   'run_dir = "runs"\nkeep_runs = 7\nkeep_bytes = 123456789'))
    daemon = load_config(config).daemon
    assert (daemon.keep_runs, daemon.keep_bytes) == (7, 123456789)
    assert load_config(REPO / "configs" / "paper-sim.toml").daemon.keep_runs == 50
    for bad in ("keep_runs = 0", "keep_bytes = -1", 'keep_runs = "many"'):
        config.write_text(text.replace('run_dir = "runs"', f'run_dir = "runs"\n{bad}'))
        with pytest.raises(ConfigError, match=bad.split()[0]):
            load_config(config)


# ------------------------------------------------------------------ free space

def test_free_space_check_refuses_on_a_3mib_tmpfs(small_disk):
    fs = 1000.0
    with pytest.raises(diskspace.LogSpaceError) as info:
        diskspace.check_log_space(small_disk / "runs", fs, 60_000)
    exc = info.value
    assert isinstance(exc, OSError) and isinstance(exc, NsbcError) and exc.errno == errno.ENOSPC
    free = diskspace.free_bytes(small_disk)
    assert 2 * MIB < free <= 3 * MIB
    assert f"{free / MIB:.1f} MiB free" in str(exc)
    needed = diskspace.expected_log_bytes(fs, 60_000) * 1.25 + 4 * MIB
    assert f"{needed / MIB:.1f} MiB needed" in str(exc)
    # a short run fits when nothing is held in reserve; the bound grows with the run
    space = diskspace.check_log_space(small_disk, fs, 2000, manifest_bytes=200_000,
                                      reserve_bytes=0)
    assert space.free == free and space.expected < space.needed <= free
    assert diskspace.expected_log_bytes(fs, 4000) > diskspace.expected_log_bytes(fs, 2000)
    fill(small_disk)
    with pytest.raises(diskspace.LogSpaceError, match=r"0\.0 MiB free"):
        diskspace.check_log_space(small_disk, fs, 2000, manifest_bytes=200_000,
                                  reserve_bytes=0)


@pytest.mark.slow
def test_log_size_bound_holds_for_incompressible_noise(producer, tmp_path):
    """The logger's real output for random rows, paced in real time (many small chunks),
    stays under expected_log_bytes."""
    fs, seconds = 2000.0, 3.0
    out = tmp_path / "logs"
    prod = producer(fs=fs)
    stop_event, thread = run_in_thread(prod, out)
    manifest = prod.start_run(3)
    rng = np.random.default_rng(1)
    t0, k = time.monotonic(), 0
    while k < seconds * fs:
        for _ in range(40):
            row = rng.standard_normal(N_FIELDS) * 1e3
            row[F_SAMPLE], row[FIELD_INDEX["state"]] = k, 3.0
            prod.samples.push(row)
            k += 1
        time.sleep(max(0.0, t0 + k / fs - time.monotonic()))
    prod.k = k
    prod.end_run()
    wait_complete(out / "run_000003.mcap")
    stop_event.set()
    thread.join(10)
    size = (out / "run_000003.mcap").stat().st_size
    bound = diskspace.expected_log_bytes(fs, k, manifest_bytes=manifest.stat().st_size)
    print(f"\nnoise at {fs:g} Hz: {size / k:.1f} B/sample on file, bound {bound / k:.1f}")
    assert size <= bound
    assert size > 0.5 * bound - diskspace.FIXED_BYTES  # the bound is not absurdly loose
