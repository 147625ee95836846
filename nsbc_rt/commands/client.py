"""The client commands: ``arm``, ``disarm``, ``unload``, ``start``, ``stop``, ``abort``,
``clear``, ``status`` (and the sending half of ``load``), and ``estop``'s registration.

Each reads only the config's ``[daemon]`` table
(:func:`~nsbc_rt.service.client.read_daemon_config`), opens a Zenoh session to
the daemon, sends one request and prints the reply.  Nothing on that path
imports numpy, scipy or numba (``tests/test_cli_fast.py`` checks it), and
:func:`nsbc_rt.cli.main` builds the parser of these commands alone
(:data:`NAMES`) when one of them is the first word, so ``nsbc-rt abort`` reaches
the daemon a fraction of a second after it is typed.
"""

from __future__ import annotations

import argparse
import json

#: the client commands and their help, in the order ``nsbc-rt --help`` lists them
COMMANDS = (
    ("arm", "arm the loaded run"),
    ("disarm", "disarm"),
    ("unload", "drop the loaded reference"),
    ("start", "start the run"),
    ("stop", "stop: ramp the table down"),
    ("abort", "abort: ramp the table down now"),
    ("clear", "clear a FAULT"),
    ("status", "state and counters"),
)
#: every subcommand whose parser :func:`add_parsers` builds (the CLI's fast path)
NAMES = (*(name for name, _ in COMMANDS), "estop")


def add_request_parser(sub, name: str, text: str, default_config: str,
                       config_help: str = "TOML config file (only its [daemon] table is read)"
                       ) -> argparse.ArgumentParser:
    """Subcommand ``name`` of a daemon request: ``--config``, ``--json``, ``--wait``."""
    cmd = sub.add_parser(name, help=text, description=text)
    cmd.add_argument("--config", default=default_config, help=config_help)
    cmd.add_argument("--json", action="store_true", help="print the reply as JSON")
    cmd.add_argument("--wait", type=float, default=0.0, metavar="S",
                     help="wait up to S seconds for the daemon to come up")
    return cmd


def add_parsers(sub, default_config: str) -> None:
    """Register the client commands and ``estop`` on the CLI's subparsers."""
    from nsbc_rt.commands.estop import add_parser as add_estop

    for name, text in COMMANDS:
        add_request_parser(sub, name, text, default_config).set_defaults(func=run)
    add_estop(sub, default_config)


def send(args: argparse.Namespace, daemon, payload: bytes = b"") -> int:
    """Send request ``args.command`` (with ``payload``) to ``daemon``; print the reply.

    Parameters
    ----------
    args
        The parsed command line (``command``, ``json``, ``wait``).
    daemon
        The :class:`~nsbc_rt.config.DaemonConfig` of the daemon to ask.

    Raises
    ------
    DaemonUnreachableError, CommandRefusedError
        From :class:`~nsbc_rt.service.client.DaemonClient` (one line in the CLI).
    """
    from nsbc_rt.service.client import DaemonClient

    with DaemonClient(daemon, wait_s=args.wait) as client:
        reply = client.request(args.command, payload)
    if args.json:
        print(json.dumps(reply))
    else:
        message = reply.get("message")
        print(f"{args.command}: {message} (state {reply.get('state')})" if message
              else json.dumps(reply, indent=2))
    return 0


def run(args: argparse.Namespace) -> int:
    """``nsbc-rt <command>``: read ``[daemon]`` of ``args.config``, send, print the reply."""
    from nsbc_rt.service.client import read_daemon_config

    return send(args, read_daemon_config(args.config))
