"""Bounded Zenoh shutdown (nsbc_rt.service.zenoh_session): a stop never waits on zenoh for long."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from helpers import free_port

from nsbc_rt.service import zenoh_config as zc
from nsbc_rt.service.zenoh_session import close_session, run_until_stopped


class BlockingClose:
    """A session whose close() blocks until released (as zenoh's can for ~10 s)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.closed = False

    def close(self) -> None:
        self.release.wait(30.0)
        self.closed = True


def test_close_session_closes_a_real_session():
    port = free_port()
    session = zenoh.open(zc.listen_config(port))
    assert close_session(session, timeout_s=5.0) is True
    assert session.is_closed()


def test_close_session_gives_up_after_its_timeout():
    session = BlockingClose()
    started = time.monotonic()
    assert close_session(session, timeout_s=0.3) is False
    waited = time.monotonic() - started
    assert 0.25 <= waited < 2.0, waited
    session.release.set()  # the abandoned close still completes on its thread
    deadline = time.monotonic() + 5.0
    while not session.closed and time.monotonic() < deadline:
        time.sleep(0.01)
    assert session.closed


def test_run_until_stopped_returns_what_the_work_returns():
    stop = threading.Event()
    assert run_until_stopped(lambda: 42, stop, grace_s=1.0) == 42
    assert stop.is_set()  # work that ends on its own stops the waiting


def test_run_until_stopped_reraises_the_works_error():
    def work():
        raise ValueError("bad rig name")

    with pytest.raises(ValueError, match="bad rig name"):
        run_until_stopped(work, threading.Event(), grace_s=1.0)


def test_run_until_stopped_abandons_a_blocked_worker_after_the_grace(capsys):
    stop = threading.Event()
    release = threading.Event()
    threading.Timer(0.2, stop.set).start()  # the signal handler, in effect
    started = time.monotonic()
    result = run_until_stopped(lambda: release.wait(30.0), stop, grace_s=0.5, name="unit")
    waited = time.monotonic() - started
    release.set()
    assert result is None
    assert 0.6 <= waited < 3.0, waited
    assert "unit: still blocked in zenoh" in capsys.readouterr().err


@pytest.mark.slow
def test_telemetry_process_stops_promptly_while_zenoh_open_is_stuck():
    """SIGTERM while ``zenoh.open`` waits on an endpoint that never answers the handshake.

    Before the worker-thread structure, the signal took effect only when
    zenoh's open timeout (10 s) returned: 7.5 s after SIGTERM, measured here.
    """
    with socket.socket() as silent:  # accepts TCP (backlog), never speaks zenoh
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        port = silent.getsockname()[1]
        proc = subprocess.Popen(
            [sys.executable, "-m", "nsbc_rt.service.telemetry", "--samples",
             "/dev/shm/nsbc-test-absent-ring", "--rig", "stuck", "--zenoh", str(port)],
            stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            time.sleep(2.0)  # inside zenoh.open by now (imports take ~1 s)
            started = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=20.0)
            waited = time.monotonic() - started
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err
    # the grace period is CLOSE_TIMEOUT_S + 2 = 5 s; zenoh's own open timeout is 10 s
    assert waited < 6.5, (waited, err)
