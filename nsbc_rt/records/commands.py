"""Command-line pieces for records: ``nsbc-rt record inspect|convert`` and the options
``--format/--units/--channel/--dt/--window/--bandpass/--target-pga`` of every command that
reads a record.

``nsbc_rt/cli.py`` only wires these in (:func:`add_record_parser`,
:func:`add_read_options`, :func:`load_record`, :func:`reference_config`,
:func:`check_table`); the bodies live here.  Design time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

from nsbc_rt.errors import RecordError


def _window(text: str) -> tuple[float, float | None]:
    parts = [p.strip() for p in text.split(",")]
    try:
        start = float(parts[0])
        end = float(parts[1]) if len(parts) > 1 and parts[1] else None
    except (ValueError, IndexError):
        raise argparse.ArgumentTypeError(
            f"--window must be START,END in seconds (END may be empty), not {text!r}") from None
    if len(parts) > 2 or not (math.isfinite(start) and start >= 0) or (
            end is not None and not (math.isfinite(end) and end > start)):
        raise argparse.ArgumentTypeError(f"--window needs 0 <= START < END, not {text!r}")
    return start, end


def _corners(text: str) -> tuple[float, float]:
    parts = [p.strip() for p in text.split(",")]
    try:
        low, high = (float(p) if p else 0.0 for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--bandpass must be LOW,HIGH in Hz (0 or empty = open), not {text!r}") from None
    if not (math.isfinite(low) and math.isfinite(high) and low >= 0 and high >= 0
            and (low > 0 or high > 0) and (high == 0 or low < high)):
        raise argparse.ArgumentTypeError(f"--bandpass needs 0 <= LOW < HIGH, not {text!r}")
    return low, high


def _units(text: str) -> str:
    from nsbc_rt.records.textio import canonical_units

    if canonical_units(text) is None:
        raise argparse.ArgumentTypeError(f"--units must be g, gal or m/s2, not {text!r}")
    return text


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, not {text!r}")
    return value


def add_read_options(parser: argparse.ArgumentParser, *, with_format: bool = True,
                     with_window: bool = True) -> None:
    """Add ``--format --units --channel --dt [--window --bandpass --target-pga]``."""
    from nsbc_rt.records import record_formats

    if with_format:
        parser.add_argument("--format", help="force the record format (default: detect from "
                            f"the content): {', '.join(record_formats())}")
    parser.add_argument("--units", type=_units,
                        help="acceleration units where the file does not say: g, gal, m/s2")
    parser.add_argument("--channel", help="channel of a multi-channel file: a name (NS, EW, "
                        "UD, 180 ...) or a 1-based number (default: the first horizontal, "
                        "NS where there is one)")
    parser.add_argument("--dt", type=_positive, metavar="S",
                        help="sampling step [s] where the file does not say (one-column text)")
    if with_window:
        parser.add_argument("--window", type=_window, metavar="START,END",
                            help="record time window [s] (default: the config's "
                            "[reference] window_s)")
        parser.add_argument("--bandpass", type=_corners, metavar="LOW,HIGH",
                            help="zero-phase Butterworth band-pass [Hz] before the table "
                            "(0 = open side, e.g. 0.1,0 high-pass; default: the config's "
                            "[reference] bandpass_hz)")
        parser.add_argument("--target-pga", type=_positive, metavar="MPS2",
                            help="scale 1.0 means this PGA [m/s^2]; --scale multiplies on "
                            "top (default: the config's [reference] target_pga_mps2)")


def load_record(args: argparse.Namespace):
    """The record named by ``args.record`` (or the built-in SYNTHETIC one)."""
    from nsbc_rt.records import read_record
    from nsbc_rt.records.synthetic import synthetic_record

    if getattr(args, "record", None) is None:
        return synthetic_record()
    return read_record(args.record, format=getattr(args, "format", None),
                       channel=getattr(args, "channel", None),
                       units=getattr(args, "units", None), dt_s=getattr(args, "dt", None))


def reference_config(args: argparse.Namespace, config):
    """The config's ``[reference]``, with ``--window/--bandpass/--target-pga`` applied."""
    changes = {}
    if getattr(args, "window", None) is not None:
        changes["window_s"] = args.window
    if getattr(args, "bandpass", None) is not None:
        changes["bandpass_hz"] = args.bandpass
    if getattr(args, "target_pga", None) is not None:
        changes["target_pga_mps2"] = args.target_pga
    return dataclasses.replace(config.reference, **changes) if changes else config.reference


def check_table(reference, config, source: str | None):
    """Refuse (RecordError, with the numbers) a reference the table cannot play."""
    from nsbc_rt.records.capability import require_capability, table_limits

    return require_capability(reference, table_limits(config), source)


# --------------------------------------------------------------------------- nsbc-rt record
def add_record_parser(sub, default_config: str) -> None:
    """Add ``record inspect`` and ``record convert`` to the CLI's subparsers."""
    rec = sub.add_parser("record", help="inspect or convert a ground-motion record",
                         description="Read a record in any supported format and show or "
                         "convert it.")
    rec_sub = rec.add_subparsers(dest="record_command", required=True)

    ins = rec_sub.add_parser("inspect", help="PGA/PGV/PGD, Arias, D5-95, metadata, table fit",
                             description="Summarise a record and check it against the "
                             "table limits of the config at --scale.")
    ins.add_argument("file", help="the record")
    ins.add_argument("--config", default=default_config, help="TOML config file")
    add_read_options(ins)
    ins.add_argument("--scale", type=_positive, default=1.0, help="scale of the table check")
    ins.add_argument("--json", action="store_true", help="one JSON object")
    ins.add_argument("--plot", metavar="PNG", help="write accel/vel/disp, Fourier and "
                     "response spectra to this PNG")
    ins.add_argument("--all-channels", action="store_true",
                     help="one summary per channel")
    ins.set_defaults(func=cmd_inspect)

    con = rec_sub.add_parser("convert", help="write a record as CSV or NPZ at a rate",
                             description="Write a record (as read, or --prepared as the "
                             "table's reference) to CSV/NPZ in SI units.")
    con.add_argument("file", help="the record")
    con.add_argument("out", help="output .csv, .txt or .npz")
    con.add_argument("--config", default=default_config, help="TOML config file")
    add_read_options(con)
    con.add_argument("--rate", type=_positive, metavar="HZ",
                     help="output rate [Hz] (default: the record's; with --prepared the "
                     "config's loop rate)")
    con.add_argument("--scale", type=_positive, default=1.0, help="scale factor")
    con.add_argument("--prepared", action="store_true",
                     help="write the prepared reference (time, accel, vel, disp)")
    con.add_argument("--json", action="store_true", help="print the result as JSON")
    con.set_defaults(func=cmd_convert)


def _config(args: argparse.Namespace):
    from nsbc_rt.config import load_config

    config = load_config(args.config)
    return dataclasses.replace(config, reference=reference_config(args, config))


def cmd_inspect(args: argparse.Namespace) -> int:
    """``nsbc-rt record inspect FILE``."""
    from nsbc_rt.records import read_channels, select_channel
    from nsbc_rt.records.inspect import format_inspection, inspect_record, plot_record
    from nsbc_rt.records.prepare import prepare_reference

    config = _config(args)
    records = read_channels(args.file, args.format, units=args.units, dt_s=args.dt)
    chosen = records if args.all_channels else [select_channel(records, args.channel,
                                                               args.file)]
    source = None
    if args.window is not None:
        start, end = args.window
        source = f"--window {start:g},{'' if end is None else f'{end:g}'}"
    summaries = [inspect_record(r, config, args.scale, window_source=source) for r in chosen]
    if args.plot:
        for record, summary in zip(chosen, summaries, strict=True):
            path = args.plot
            if len(chosen) > 1:
                path = f"{args.plot.removesuffix('.png')}_{summary['channel']}.png"
            reference = prepare_reference(record, config.sample_rate_hz, args.scale,
                                          config.reference)
            summary["plot"] = str(plot_record(record, reference, path))
    for summary in summaries:
        if args.json:
            print(json.dumps(summary))
        else:
            print(format_inspection(summary))
            if "plot" in summary:
                print(f"  plot: {summary['plot']}")
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    """``nsbc-rt record convert FILE OUT``."""
    from nsbc_rt.records.inspect import convert_record

    config = _config(args)
    record = load_record(argparse.Namespace(record=args.file, format=args.format,
                                            channel=args.channel, units=args.units,
                                            dt=args.dt))
    try:
        result = convert_record(record, args.out, rate_hz=args.rate, config=config,
                                scale=args.scale, prepared=args.prepared)
    except ValueError as exc:
        if isinstance(exc, RecordError):
            raise
        raise RecordError(str(exc), file=args.file) from exc
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {result['path']}: {result['samples']} samples at {result['rate_hz']:g} "
              f"Hz ({', '.join(result['columns'])})")
    return 0
