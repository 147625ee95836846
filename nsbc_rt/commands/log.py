"""The ``nsbc-rt log`` subcommand: ``log recover PART... [--out FILE_OR_DIR]``."""

from __future__ import annotations

import argparse
import sys

from nsbc_rt.errors import NsbcError


def add_parser(sub) -> argparse.ArgumentParser:
    """Add ``log`` to the subparsers ``sub`` of ``nsbc-rt``."""
    log = sub.add_parser("log", help="run logs (MCAP): recover a part cut short",
                         description="Tools for the MCAP logs of runs (docs/LOGGING.md).")
    actions = log.add_subparsers(dest="log_command", required=True)
    rec = actions.add_parser(
        "recover", help="make a cut part (disk full, killed logger, power cut) readable",
        description="Read MCAP parts left by a full disk, a killed logger or a power cut "
        "and write for each a finished MCAP file (summary, indexes, CRCs) that any MCAP "
        "reader opens: every complete chunk whose CRC holds, and the complete messages at "
        "the start of a cut chunk. One line per part; the exit status is non-zero if a "
        "part holds nothing to recover.")
    rec.add_argument("parts", nargs="+", metavar="PART", help="MCAP part file(s)")
    rec.add_argument("--out", metavar="FILE_OR_DIR",
                     help="output file (one PART), or folder (an existing one, a name "
                          "ending in /, or any name for several PARTs: made if missing); "
                          "default: PART's folder; files are named <name>.recovered.mcap; "
                          "an existing file is never overwritten")
    rec.set_defaults(func=run_recover)
    return log


def run_recover(args: argparse.Namespace) -> int:
    """Body of ``nsbc-rt log recover``: one line per part, stdout or stderr."""
    import os
    from pathlib import Path

    from nsbc_rt.service.log_recover import RecoverError, RecoverIOError, recover_part

    out = args.out
    folder = out is not None and (len(args.parts) > 1 or out.endswith(os.sep))
    if folder and not Path(out).is_dir():
        if Path(out).exists():
            raise RecoverError(f"--out {out} must be a folder for {len(args.parts)} parts")
        try:
            Path(out).mkdir(parents=True)
        except OSError as exc:
            raise RecoverIOError(f"--out {out}: cannot make the folder: "
                                 f"{exc.strerror or exc}") from exc
    code = 0
    for part in args.parts:
        try:
            print(recover_part(part, out).line())
        except NsbcError as exc:
            print(f"nsbc-rt log recover: {exc}", file=sys.stderr)
            code = max(code, exc.exit_code)
    return code
