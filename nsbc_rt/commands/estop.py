"""``nsbc-rt estop``: abort through the control block when the daemon's command path is stuck.

For the rig PC.  It attaches the rig's control block
(``<shm_dir>/nsbc-<rig>-control`` of the config's ``[daemon]`` table; mode 0600,
owned by the daemon's user) and requests an abort through its priority channel
(:meth:`~nsbc_rt.rt.halt.HaltChannel.request_halt`), which the hard loop checks
every cycle ahead of the command mailbox; then it waits up to ``--timeout`` for the
loop to have served it.  Neither Zenoh nor the daemon process is involved: it works
with the daemon hung or stopped, as long as the hard loop runs.  numpy is not
imported (:mod:`nsbc_rt.rt.halt`).

It prints one line and exits 0 only if the loop served the abort: served (how soon,
and the state the table is in), not served within the time, no control block for
the rig (is the daemon running?), or permission denied (run it as the service user
or root).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from nsbc_rt.errors import NsbcError

#: how long estop waits for the hard loop to serve the abort by default [s]
DEFAULT_TIMEOUT_S = 1.0


class EstopNotServedError(NsbcError, TimeoutError):
    """The abort was requested but the hard loop did not serve it in time."""


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--timeout must be a number, not {text!r}") from None
    if not 0 <= value <= 60:
        raise argparse.ArgumentTypeError(f"--timeout must lie in [0, 60] s, not {text!r}")
    return value


def add_parser(sub, default_config: str | None,
               config_help: str = "TOML config file (only its [daemon] table is read)"
               ) -> argparse.ArgumentParser:
    """Register ``estop`` on the CLI's subparsers (``default_config`` None: the CLI's search)."""
    text = "abort through the rig's control block, bypassing the daemon (on the rig PC)"
    cmd = sub.add_parser("estop", help=text, description=(
        "Abort through the rig's control block in shared memory, bypassing the daemon "
        "and Zenoh: for when the daemon's command path is stuck. Run it on the rig PC as "
        "the service user or root; it exits 0 only if the hard loop served the abort."))
    cmd.add_argument("--config", default=default_config, help=config_help)
    cmd.add_argument("--timeout", type=_seconds, default=DEFAULT_TIMEOUT_S, metavar="S",
                     help="how long to wait for the hard loop to serve the abort [s] "
                          f"(default {DEFAULT_TIMEOUT_S:g})")
    cmd.set_defaults(func=run)
    return cmd


def estop(path: str | Path, timeout_s: float = DEFAULT_TIMEOUT_S, rig: str = ""
          ) -> tuple[float, str]:
    """Request an abort through the control block at ``path``; wait for the loop to serve it.

    Parameters
    ----------
    path
        The rig's control block.
    timeout_s
        Longest wait for the hard loop [s].
    rig
        The rig's name, for the messages.

    Returns
    -------
    waited_s, state
        How long the loop took to serve it [s] and the state it reports after.

    Raises
    ------
    NoControlBlockError, ControlBlockAccessError, NotAControlBlockError
        From :class:`~nsbc_rt.rt.halt.HaltChannel` (the messages say what to do).
    EstopNotServedError
        If the loop did not serve the abort within ``timeout_s``.
    """
    from nsbc_rt.rt.halt import ControlBlockAccessError, HaltChannel, NoControlBlockError
    from nsbc_rt.rt.states import State

    rig_text = f" for rig {rig}" if rig else ""
    try:
        channel = HaltChannel(path)
    except NoControlBlockError:
        raise NoControlBlockError(f"no control block{rig_text} at {path}: is the daemon "
                                  "running?") from None
    except ControlBlockAccessError:
        raise ControlBlockAccessError(f"permission denied on the control block{rig_text} at "
                                      f"{path}: run estop as the service user or root"
                                      ) from None
    with channel:
        heartbeat = channel.get("heartbeat")
        seq = channel.request_halt(abort=True)
        waited = channel.wait_served(seq, timeout_s, abort=True)
        if waited is None:
            stalled = channel.get("heartbeat") == heartbeat
            raise EstopNotServedError(
                f"abort requested at {path} but the hard loop did not serve it within "
                f"{timeout_s:g} s" + (" (its heartbeat did not advance: is the hard loop "
                                      "running?)" if stalled else ""))
        code = channel.get("state")
    try:
        state = State(code).name
    except ValueError:  # a newer loop's state: its code
        state = f"in state {code}"
    return waited, state


def run(args: argparse.Namespace) -> int:
    """``nsbc-rt estop``: abort the rig of ``args.config`` through its control block."""
    from nsbc_rt.config.daemon import read_daemon_config
    from nsbc_rt.rt.halt import control_block_path

    daemon = read_daemon_config(args.config)
    path = control_block_path(daemon.shm_dir, daemon.rig)
    waited, state = estop(path, args.timeout, daemon.rig)
    print(f"estop: abort served by the hard loop of rig {daemon.rig} in "
          f"{1000 * waited:.0f} ms: the table is {state}")
    return 0
