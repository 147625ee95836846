"""The ``nsbc-rt foxglove`` subcommand: the live view for Foxglove and Lichtblick."""

from __future__ import annotations

import argparse


def _rate(text: str) -> float:
    from nsbc_rt.config.foxglove import MAX_RATE_HZ

    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rate must be a number in Hz, not {text!r}"
                                         ) from None
    if not 0 < rate <= MAX_RATE_HZ:  # NaN fails too
        raise argparse.ArgumentTypeError(f"--rate must be > 0 and <= {MAX_RATE_HZ:g} Hz, not "
                                         f"{text!r}")
    return rate


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--port must be an integer, not {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"--port must be 0-65535 (0: any free port), not "
                                         f"{text!r}")
    return port


def add_parser(sub, default_config: str) -> argparse.ArgumentParser:
    """Add ``foxglove`` to the subparsers ``sub`` of ``nsbc-rt``."""
    fox = sub.add_parser(
        "foxglove", help="serve the live telemetry to Foxglove/Lichtblick (WebSocket)",
        description="Subscribe to the rig's telemetry, status and events (Zenoh) and serve "
        "them as a Foxglove WebSocket server: /nsbc/samples_decimated (one sample in D, "
        "scalar fields), "
        "/nsbc/status and /nsbc/log (foxglove.Log). In Foxglove or Lichtblick: Open "
        "connection, ws://127.0.0.1:8765, then load configs/foxglove/nsbc-rt.json "
        "(docs/FOXGLOVE.md). Without a daemon it waits and shows state 'no daemon'; "
        "Ctrl-C or SIGTERM stops it.")
    fox.add_argument("--config", default=default_config, help="TOML config file")
    fox.add_argument("--host", help="address to bind (default: [foxglove] host, 127.0.0.1)")
    fox.add_argument("--port", type=_port,
                     help="TCP port (default: [foxglove] port, 8765; 0: any free port)")
    fox.add_argument("--rate", type=_rate, metavar="HZ",
                     help="plot messages per second (default: [foxglove] rate_hz, 100)")
    fox.set_defaults(func=run_foxglove)
    return fox


def run_foxglove(args: argparse.Namespace) -> int:
    """Body of ``nsbc-rt foxglove``: serve until SIGINT or SIGTERM."""
    from nsbc_rt.config import load_config
    from nsbc_rt.service.foxglove_bridge import run_bridge, settings_for

    config = load_config(args.config)
    settings = settings_for(config.foxglove, host=args.host, port=args.port,
                            rate_hz=args.rate)
    return run_bridge(config, settings)
