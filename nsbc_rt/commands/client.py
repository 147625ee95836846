"""The client commands: ``arm``, ``disarm``, ``unload``, ``start``, ``stop``, ``abort``,
``clear``, ``status`` (and the sending half of ``load``), and ``estop``'s registration.

Each reads only the config's ``[daemon]`` table
(:func:`~nsbc_rt.config.daemon.read_daemon_config`), opens a Zenoh session to
the daemon, sends one request and prints the reply: one line for a command
(``arm: armed (state ARMED)``), a short summary for ``status`` (:func:`status_text`),
the reply itself with ``--json``.  Nothing on that path imports numpy, scipy or
numba, nor the whole config loader, tomllib, dataclasses or typing
(``tests/test_cli_fast.py`` checks it), and :func:`nsbc_rt.cli.main` builds the
parser of the command alone when it is one of :data:`NAMES`, then ends the process
with :func:`leave`, so ``nsbc-rt abort`` reaches the daemon a fraction of a second
after it is typed (docs/BENCHMARKS.md (f)).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (about 3 ms at start-up)
if TYPE_CHECKING:
    from typing import Any

#: the client commands: name, help (``nsbc-rt --help``'s list) and what it does
#: (``nsbc-rt NAME --help``), in the order ``nsbc-rt --help`` lists them
COMMANDS = (
    ("arm", "arm the loaded run",
     "Arm the loaded run: LOADED -> ARMED. The driver is activated (a backend may "
     "refuse, with its reason) and, with a [preflight] plant, the model's margins are "
     "checked first; the drive stays zero until start."),
    ("disarm", "disarm: back to LOADED",
     "Disarm: ARMED -> LOADED. The driver is deactivated; the reference stays loaded, "
     "so arm can follow again."),
    ("unload", "drop the loaded reference: back to IDLE",
     "Drop the loaded reference: LOADED or ARMED -> IDLE (from ARMED the driver is "
     "deactivated first). Not needed before a new load, which replaces the loaded "
     "reference."),
    ("start", "start the armed run",
     "Start the armed run: ARMED -> RUNNING. The table plays the loaded reference; "
     "the run's MCAP log is written in the daemon's run folder."),
    ("stop", "ramp the table down to rest",
     "Stop: in every state, never refused. RUNNING ramps the table down to rest with "
     "the [safety] ramp limits (the run ends in IDLE unless a fault trips); ARMED "
     "disarms; elsewhere the table is at rest already."),
    ("abort", "ramp the table down now (faster abort limits)",
     "Abort: as stop, with the faster [safety] abort_* ramp limits (and it switches "
     "a stop's ramp in progress to them). For a daemon whose command path is stuck, "
     "nsbc-rt estop on the rig PC."),
    ("clear", "clear a FAULT: back to IDLE",
     "Clear a FAULT: FAULT -> IDLE (a run that trips ramps the table to rest before "
     "the state is FAULT). The latched fault flags and the last run's outcome are "
     "cleared."),
    ("status", "state, run, progress, faults and counters",
     "The daemon's state, run, progress, latched faults (names and sample), the last "
     "run's outcome, a log fault and the loop's counters, as a short summary "
     "(--json: the whole reply)."),
)
#: every subcommand whose parser :func:`add_parsers` builds (the CLI's fast path)
NAMES = (*(name for name, _, _ in COMMANDS), "estop")


def add_request_parser(sub, name: str, text: str, default_config: str | None,
                       config_help: str = "TOML config file (only its [daemon] table is read)",
                       description: str | None = None) -> argparse.ArgumentParser:
    """Subcommand ``name`` of a daemon request: ``--config``, ``--json``, ``--wait``.

    ``default_config`` is the ``--config`` default (None: the CLI's search,
    :mod:`nsbc_rt.config.locate`).
    """
    cmd = sub.add_parser(name, help=text, description=description or text)
    cmd.add_argument("--config", default=default_config, help=config_help)
    cmd.add_argument("--json", action="store_true", help="print the reply as JSON")
    cmd.add_argument("--wait", type=float, default=0.0, metavar="S",
                     help="wait up to S seconds for the daemon to come up")
    return cmd


def add_parsers(sub, default_config: str | None, config_help: str | None = None,
                only: str | None = None) -> None:
    """Register the client commands and ``estop`` on the CLI's subparsers.

    Parameters
    ----------
    sub
        The CLI's subparsers.
    default_config, config_help
        The ``--config`` default and help.
    only
        Register this command alone (the CLI's fast path parses one command).
    """
    extra = {} if config_help is None else {"config_help": config_help}
    for name, text, description in COMMANDS:
        if only in (None, name):
            add_request_parser(sub, name, text, default_config, description=description,
                               **extra).set_defaults(func=run)
    if only in (None, "estop"):
        from nsbc_rt.commands.estop import add_parser as add_estop

        add_estop(sub, default_config, **extra)


def reply_line(command: str, reply: Mapping[str, Any]) -> str:
    """The one line a command's reply is printed as.

    ``command: message (state STATE)``; a message that starts with the command's
    name (``stop served: the table is RAMP_DOWN``) is not prefixed again, and the
    state is not repeated when the message names it.
    """
    message = str(reply.get("message") or "done")
    state = reply.get("state")
    first = message.split(maxsplit=1)[0].rstrip(":,") if message.strip() else ""
    line = message if first == command else f"{command}: {message}"
    if state and str(state) not in message:
        line += f" (state {state})"
    return line


def status_text(reply: Mapping[str, Any]) -> str:
    """A short summary of a ``status`` reply, a few lines.

    The state, the run and its progress; the latched faults by name and the
    sample (and time) of the first (the reply's ``fault_names``/``fault_sample``,
    else its ``faults``, else the flags in hex); the last run's outcome; a log
    fault; the loop's counters and restarts.  Fields the reply does not have
    are left out.
    """
    state = reply.get("state", "UNKNOWN")
    rig = reply.get("rig")
    head = f"{rig}: {state}" if rig else str(state)
    run_id = int(reply.get("run_id") or 0)
    sample = int(reply.get("sample") or 0)
    total = int(reply.get("samples_total") or 0)
    if run_id:
        head += f", run {run_id}"
    if total:
        head += f", sample {sample} of {total} ({100.0 * min(sample, total) / total:.1f} %)"
    elif not run_id:
        head += ", nothing loaded"
    lines = [head]
    flags = int(reply.get("fault_flags") or 0)
    names = reply.get("fault_names") or reply.get("faults") or []
    if names or flags or state == "FAULT":
        text = ", ".join(map(str, names)) if names else (f"flags 0x{flags:x}" if flags
                                                          else "none latched")
        where = reply.get("fault_sample")
        if where is not None:
            text += f" at sample {where}"
            if reply.get("fault_time_s") is not None:
                text += f" (t = {float(reply['fault_time_s']):.3f} s)"
        lines.append(f"faults: {text}" + ("; `nsbc-rt clear` clears them"
                                          if state == "FAULT" else ""))
    if reply.get("outcome_text"):
        lines.append(f"last run: {reply['outcome_text']}")
    if reply.get("log_fault"):
        errno = reply["log_fault"]
        lines.append(f"log fault: {reply.get('log_fault_text') or 'error'} (errno {errno})")
    counters = [f"overruns {reply.get('overruns', 0)}",
                f"missed deadlines {reply.get('missed_deadlines', 0)}"]
    if reply.get("longest_stall_ms"):
        counters.append(f"longest stall {float(reply['longest_stall_ms']):.1f} ms")
    restarts = {k: v for k, v in (reply.get("restarts") or {}).items() if v}
    if restarts:
        counters.append("restarts " + ", ".join(f"{k} {v}" for k, v in restarts.items()))
    lines.append(", ".join(counters))
    if reply.get("run_dir"):
        lines.append(f"runs in {reply['run_dir']}")
    return "\n".join(lines)


def send(args: argparse.Namespace, daemon, payload: bytes = b"") -> int:
    """Send request ``args.command`` (with ``payload``) to ``daemon``; print the reply.

    Parameters
    ----------
    args
        The parsed command line (``command``, ``json``, ``wait`` and ``config``,
        the file ``daemon`` was read from, named in the messages).
    daemon
        The :class:`~nsbc_rt.config.daemon.DaemonConfig` of the daemon to ask.

    Raises
    ------
    DaemonUnreachableError, CommandRefusedError, DaemonFailedError
        From :class:`~nsbc_rt.service.client.DaemonClient` (one line in the CLI).
    """
    from nsbc_rt.service.client import DaemonClient

    with DaemonClient(daemon, wait_s=args.wait,
                      config_file=getattr(args, "config", None)) as client:
        reply = client.request(args.command, payload)
    if args.json:
        print(json.dumps(reply))
    elif args.command == "status":
        print(status_text(reply))
    else:
        print(reply_line(args.command, reply))
    return 0


def run(args: argparse.Namespace) -> int:
    """``nsbc-rt <command>``: read ``[daemon]`` of ``args.config``, send, print the reply."""
    from nsbc_rt.config.daemon import read_daemon_config

    return send(args, read_daemon_config(args.config))


def leave(code: int) -> None:
    """End the process now with exit code ``code``, without the interpreter's teardown.

    For a client command that has finished (:func:`nsbc_rt.cli.main` calls it when it
    runs as the program): the command has printed its output, flushed here, and
    closed its Zenoh session (:class:`~nsbc_rt.service.client.DaemonClient` closes
    it, or abandons it after a bounded wait, before the command returns); it has no
    file open for writing and no thread that must finish.  What the teardown would
    do (run :mod:`atexit` handlers, free every module, stop zenoh's runtime) the
    operating system does as the process ends.  A reader that has gone away (a
    closed pipe) does not change the exit code.
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can be said
            pass
    os._exit(code)
