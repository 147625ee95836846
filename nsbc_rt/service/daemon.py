"""The daemon: owns the shared memory, runs the hard loop, telemetry and logger
processes, and serves commands over Zenoh queryables.

Process layout (``nsbc-rt daemon --config FILE``)::

    daemon (this)      Zenoh queryables nsbc/<rig>/cmd/*, plans, manifests, child watch
      |- hardloop      read -> step -> supervise -> write -> push (SCHED_FIFO)
      |- telemetry     ring -> Zenoh nsbc/<rig>/{telemetry,status,events}
      '- logger        ring -> MCAP, one file per run

The hard loop is started first and must keep running; the telemetry and
logger processes are restarted if they die (they continue from the ring, which
holds ``[daemon] ring_seconds`` of samples).  Nothing here runs per sample.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nsbc_rt.config import OPEN_LOOP_MODE, Config, load_config
from nsbc_rt.control.design import DESIGN_MODES, design_from_config
from nsbc_rt.errors import ConfigError, NsbcError
from nsbc_rt.records.capability import check_capability, drive_limits, table_limits
from nsbc_rt.rt import control_block as cb
from nsbc_rt.rt.controller import pack_design
from nsbc_rt.rt.plan import save_plan
from nsbc_rt.rt.ring import EventRing, SampleRing
from nsbc_rt.rt.states import Command, State
from nsbc_rt.rt.supervisor import describe_flags
from nsbc_rt.service.systemd import notify
from nsbc_rt.service.telemetry import band_arg
from nsbc_rt.service.zenoh_session import close_session

COMMANDS = ("load", "arm", "disarm", "unload", "start", "stop", "abort", "clear", "status")


class PayloadError(NsbcError, ValueError):
    """A command payload that cannot be accepted (the reply says why)."""

    exit_code = 2


@dataclass
class Paths:
    """The shared-memory files of one rig."""

    samples: Path
    events: Path
    control: Path

    @classmethod
    def for_rig(cls, shm_dir: str | Path, rig: str) -> Paths:
        base = Path(shm_dir)
        return cls(base / f"nsbc-{rig}-samples", base / f"nsbc-{rig}-events",
                   base / f"nsbc-{rig}-control")

    @property
    def current_run(self) -> Path:
        """The "current run" file the logger reads after a restart."""
        return self.samples.with_name(self.samples.name + ".run.json")


def decode_load_payload(payload: bytes, sample_rate_hz: float) -> tuple[dict, dict]:
    """Validate a ``load`` payload: an ``.npz`` with the prepared reference.

    Arrays ``reference_accel`` [m/s^2], ``reference_vel`` [m/s],
    ``reference_disp`` [m] at the loop rate, and ``metadata`` (a JSON string:
    at least ``controller``, ``model``, ``scale``, ``sample_rate_hz``).

    Raises
    ------
    PayloadError
        With the reason, for anything malformed.
    """
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as data:
            arrays = {name: np.asarray(data[name], dtype=np.float64)
                      for name in ("reference_accel", "reference_vel", "reference_disp")}
            metadata = json.loads(str(data["metadata"]))
    except (ValueError, KeyError, OSError, TypeError, json.JSONDecodeError) as exc:
        raise PayloadError(f"load payload is not a valid reference .npz: {exc}") from exc
    if not isinstance(metadata, dict):
        raise PayloadError("load payload metadata must be a JSON object")
    lengths = {a.shape for a in arrays.values()}
    if len(lengths) != 1 or len(next(iter(lengths))) != 1 or next(iter(lengths))[0] < 2:
        raise PayloadError("reference accel, vel and disp must be 1-D arrays of one length")
    if not all(np.all(np.isfinite(a)) for a in arrays.values()):
        raise PayloadError("the reference holds NaN or infinite values")
    rate = metadata.get("sample_rate_hz")
    if not isinstance(rate, int | float) or abs(rate - sample_rate_hz) > 1e-9 * sample_rate_hz:
        raise PayloadError(f"reference is at {rate} Hz but the loop runs at {sample_rate_hz} Hz")
    for key in ("controller", "model"):
        if not isinstance(metadata.get(key), str):
            raise PayloadError(f"load metadata needs a string {key!r}")
    return arrays, metadata


class Daemon:
    """The service: see the module docstring.

    Parameters
    ----------
    config_path
        The TOML config file.
    """

    def __init__(self, config_path: str | Path):
        self.config_path = str(config_path)
        self.config: Config = load_config(config_path)
        daemon = self.config.daemon
        self.rig = daemon.rig
        self.paths = Paths.for_rig(daemon.shm_dir, self.rig)
        self.run_dir = Path(daemon.run_dir).resolve() / self.rig
        self.children: dict[str, subprocess.Popen] = {}
        self.restarts: dict[str, int] = {"telemetry": 0, "logger": 0}
        self.samples: SampleRing | None = None
        self.events: EventRing | None = None
        self.control: cb.ControlBlock | None = None
        self.session = None
        self.queryables: list = []
        self.lock = threading.Lock()
        self.run_counter = 0
        self.loaded: dict | None = None
        self.last_run: dict | None = None
        self.preflight_verdicts: dict = {}     # model name -> PreflightVerdict
        self.stopping = threading.Event()

    # ------------------------------------------------------------------ processes
    def child_command(self, name: str) -> list[str]:
        """The command line of child process ``name`` (hardloop, telemetry or logger).

        The telemetry process computes S_f in the config's ``[metrics] band_hz``.
        """
        python = sys.executable
        common = ["--samples", str(self.paths.samples), "--events", str(self.paths.events)]
        if name == "hardloop":
            args = [python, "-m", "nsbc_rt.service.hardloop", "--config", self.config_path,
                    *common, "--control", str(self.paths.control)]
        elif name == "telemetry":
            args = [python, "-m", "nsbc_rt.service.telemetry", *common, "--rig", self.rig,
                    "--control", str(self.paths.control), "--zenoh", self._zenoh_client_arg(),
                    "--band", band_arg(self.config.metrics.band_hz)]
        else:
            args = [python, "-m", "nsbc_rt.service.mcap_log", *common, "--out",
                    str(self.run_dir), "--control", str(self.paths.control)]
        return args

    def _spawn(self, name: str) -> subprocess.Popen:
        proc = subprocess.Popen(self.child_command(name), stdin=subprocess.DEVNULL)
        self.children[name] = proc
        return proc

    def _zenoh_client_arg(self) -> str:
        return self.config.daemon.zenoh or str(self.config.daemon.port)

    def _cleanup_stale(self) -> None:
        for path in (self.paths.samples, self.paths.events, self.paths.control):
            if path.exists():
                print(f"nsbc-rt daemon: removing stale {path}", file=sys.stderr)
                path.unlink()

    def start_loop(self) -> None:
        """Create the shared memory and start the hard loop (nothing else)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._cleanup_stale()
        capacity = max(2, int(self.config.daemon.ring_seconds * self.config.sample_rate_hz))
        self.samples = SampleRing(self.paths.samples, capacity, create=True)
        self.events = EventRing(self.paths.events, 4096, create=True)
        self.control = cb.ControlBlock(self.paths.control, create=True)
        self._spawn("hardloop")
        self._wait_loop_ready()

    def start(self) -> None:
        """Start the hard loop, then the logger, Zenoh, telemetry and the queryables."""
        from nsbc_rt.service.client import daemon_session

        self.start_loop()
        self._spawn("logger")
        self.session = daemon_session(self.config.daemon)
        self._spawn("telemetry")
        for name in COMMANDS:
            key = f"nsbc/{self.rig}/cmd/{name}"
            self.queryables.append(self.session.declare_queryable(
                key, lambda query, name=name: self._on_query(name, query)))
        notify("READY=1\nSTATUS=loop running, IDLE")

    def _wait_loop_ready(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.children["hardloop"].poll() is not None:
                raise NsbcError("the hard loop exited during start-up "
                                f"(code {self.children['hardloop'].returncode})")
            if self.control.get("heartbeat") > 10:
                return
            time.sleep(0.05)
        raise NsbcError(f"the hard loop did not start within {timeout_s} s")

    def serve_forever(self) -> int:
        """Watch the children until asked to stop; return the exit code."""
        watchdog = "WATCHDOG_USEC" in os.environ
        last_beat = -1
        while not self.stopping.is_set():
            loop = self.children["hardloop"]
            if loop.poll() is not None:
                print(f"nsbc-rt daemon: the hard loop died (code {loop.returncode})",
                      file=sys.stderr)
                return 1
            for name in ("telemetry", "logger"):
                proc = self.children.get(name)
                if proc is not None and proc.poll() is not None and not self.stopping.is_set():
                    self.restarts[name] += 1
                    print(f"nsbc-rt daemon: {name} exited (code {proc.returncode}); "
                          f"restart {self.restarts[name]}", file=sys.stderr)
                    self._spawn(name)
            beat = self.control.get("heartbeat")
            if watchdog and beat != last_beat:  # the loop itself proves it is alive
                notify("WATCHDOG=1")
            last_beat = beat
            self.stopping.wait(0.2)
        return 0

    def stop(self) -> None:
        """Ramp down if running, stop every process, remove the shared memory."""
        notify("STOPPING=1")
        self.stopping.set()
        if self.control is not None and self.children.get("hardloop") is not None:
            if self.children["hardloop"].poll() is None:
                try:
                    self.control.send(Command.SHUTDOWN, "", timeout_s=5.0)
                    self.children["hardloop"].wait(timeout=30)
                except (NsbcError, subprocess.TimeoutExpired):
                    self.children["hardloop"].kill()
        for name in ("telemetry", "logger"):
            proc = self.children.get(name)
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
        if self.session is not None:  # undeclares and close bounded, even if zenoh blocks
            close_session(self.session, undeclare=self.queryables)
        for shared in (self.samples, self.events, self.control):
            if shared is not None:
                shared.close()
        try:
            self.paths.current_run.unlink()
        except FileNotFoundError:
            pass

    # ------------------------------------------------------------------ commands
    def _on_query(self, name: str, query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            with self.lock:
                reply = self.handle(name, payload)
            reply = {"ok": True, **reply}
        except NsbcError as exc:
            reply = {"ok": False, "error": str(exc)}
        except Exception as exc:  # a bad payload must never crash the daemon
            reply = {"ok": False, "error": f"internal error: {type(exc).__name__}: {exc}"}
        reply["state"] = State(self.control.get("state")).name
        query.reply(query.key_expr, json.dumps(reply).encode())

    def _send(self, command: Command, argument: str = "") -> str:
        ok, message = self.control.send(int(command), argument)
        if not ok:
            raise NsbcError(message)
        return message

    def handle(self, name: str, payload: bytes) -> dict:
        """Carry out one command; return the reply fields (raises on refusal)."""
        if name == "status":
            return self.status()
        if name == "load":
            return self._load(payload)
        if name == "start":
            return self._start()
        if name == "arm":
            self._preflight()
        command = {"arm": Command.ARM, "disarm": Command.DISARM, "unload": Command.UNLOAD,
                   "stop": Command.STOP, "abort": Command.ABORT, "clear": Command.CLEAR}[name]
        return {"message": self._send(command)}

    def _preflight(self) -> None:
        """Refuse to arm NSBC with a model below the ``[preflight]`` margins (eq 19).

        The verdict per model is cached: config and FRF do not change while the
        daemon runs.  Raises PayloadError with the margins and the suggested scale.
        """
        loaded = self.loaded
        if not loaded or loaded["controller"] != "nsbc" or not self.config.preflight.enabled:
            return
        from nsbc_rt.control.sweep import preflight_check

        cache = self.preflight_verdicts
        model = loaded["model"]
        if model not in cache:
            cache[model] = preflight_check(self.config, model)   # ModelError: refused
        if not cache[model].ok:
            raise PayloadError(f"pre-flight: {cache[model].message}")

    def _load(self, payload: bytes) -> dict:
        arrays, metadata = decode_load_payload(payload, self.config.sample_rate_hz)
        config = self.config
        mode, model = metadata["controller"], metadata["model"]
        if mode not in DESIGN_MODES:  # OPEN_LOOP_MODE: identification (nsbc-rt identify)
            raise PayloadError(f"controller must be one of {', '.join(DESIGN_MODES)}, "
                               f"not {mode!r}")
        design = design_from_config(config, mode, model)  # ConfigError/ModelError: refused
        # the same check as load/simulate/run/record inspect (records/capability.py); open
        # loop, the reference is the drive itself and only the drive limits apply
        limits = drive_limits(config) if mode == OPEN_LOOP_MODE else table_limits(config)
        capability = check_capability(arrays["reference_accel"], arrays["reference_vel"],
                                      arrays["reference_disp"], limits,
                                      float(metadata.get("scale", 1.0)))
        if not capability.fits:
            raise PayloadError(capability.message())
        run_id = self._next_run_id()
        run_dir = self.run_dir
        plan = run_dir / f"run-{run_id}.plan.npz"
        manifest_path = run_dir / f"run-{run_id}.manifest.json"
        packed = pack_design(design)
        save_plan(plan, packed, arrays["reference_accel"], arrays["reference_vel"],
                  arrays["reference_disp"])
        manifest = {
            "version": 1,
            "rig": self.rig,
            "run_id": run_id,
            "sample_rate_hz": config.sample_rate_hz,
            "config_path": config.path,
            "config_toml": Path(config.path).read_text(),
            "controller": mode,
            "model": {"name": model, "num": design.model.num.tolist(),
                      "den": design.model.den.tolist(), "delay_s": design.model.delay_s},
            "design": {name: np.asarray(value).tolist() for name, value in packed.items()},
            "record": metadata,
            "reference": {name: value.tolist() for name, value in arrays.items()},
        }
        manifest_path.write_text(json.dumps(manifest))
        message = self._send(Command.LOAD, str(plan))
        self.loaded = {"run_id": run_id, "manifest": str(manifest_path), "plan": str(plan),
                       "samples": int(arrays["reference_accel"].size), "controller": mode,
                       "model": model, "scale": metadata.get("scale")}
        return {"message": message, **self.loaded}

    def _next_run_id(self) -> int:
        """One more than the largest run id on disk (or loaded since start)."""
        ids = [int(p.name.split("-")[1].split(".")[0]) for p in
               self.run_dir.glob("run-*.manifest.json") if p.name.split("-")[1].split(".")[0]
               .isdigit()]
        self.run_counter = max([self.run_counter, *ids]) + 1
        return self.run_counter

    def _start(self) -> dict:
        if self.loaded is None:  # the loop refuses it, with the state machine's reason
            return {"message": self._send(Command.START, "")}
        info = {"run_id": self.loaded["run_id"], "manifest": self.loaded["manifest"]}
        self.paths.current_run.write_text(json.dumps(info))
        message = self._send(Command.START, json.dumps(info))
        self.last_run = dict(self.loaded)
        return {"message": message, **self.loaded}

    def status(self) -> dict:
        """State, progress and counters of the hard loop."""
        words = self.control
        total = words.get("total")
        flags = words.get("fault_flags")
        return {
            "rig": self.rig,
            "run_id": words.get("run_id"),
            "sample": words.get("sample"),
            "samples_total": total,
            "progress": words.get("sample") / total if total else 0.0,
            "overruns": words.get("overruns"),
            "missed_deadlines": words.get("missed"),
            "fault_flags": flags,
            "faults": describe_flags(flags),
            "heartbeat": words.get("heartbeat"),
            "run_dir": str(self.run_dir),
            "last_run": self.last_run,
            "restarts": dict(self.restarts),
        }


def run_daemon(config_path: str) -> int:
    """``nsbc-rt daemon``: run until SIGTERM/SIGINT; return the exit code."""
    daemon = Daemon(config_path)

    def on_signal(signum, frame):
        daemon.stopping.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        daemon.start()
        code = daemon.serve_forever()
    except ConfigError:
        raise
    finally:
        daemon.stop()
    return code
