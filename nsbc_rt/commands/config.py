"""``nsbc-rt config show``: which config file the commands read, and where they looked.

Prints the file the search (:mod:`nsbc_rt.config.locate`) finds and how it was
found, then every place of the search in order with what is there.  It exits 0
if a file is found, 2 if none is (or ``--config``/``$NSBC_RT_CONFIG`` names a
missing one).  No TOML is parsed and nothing numerical is imported: it is
parsed on the CLI's fast path.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub) -> argparse.ArgumentParser:
    """Register ``config`` (with ``show``) on the CLI's subparsers."""
    from nsbc_rt.config.locate import SEARCH_ORDER

    text = "which config file the commands read, and where they look"
    cmd = sub.add_parser("config", help=text, description=text.capitalize() + ".")
    actions = cmd.add_subparsers(dest="config_command", required=True,
                                 metavar="{show}")
    show = actions.add_parser(
        "show", help="print the config file in use and the search order",
        description="Print the config file the commands read and how it was found, then "
        f"every place of the search with what is there. The order: {SEARCH_ORDER}.")
    show.add_argument("--config", metavar="FILE",
                      help="the --config a command would be given")
    show.set_defaults(func=run, own_config=True)
    return cmd


def _what(path: Path | None) -> str:
    if path is None:
        return "-"
    if path.is_file():
        return "found"
    return "a directory" if path.is_dir() else "missing"


def run(args: argparse.Namespace) -> int:
    """``nsbc-rt config show``: the file in use, then the search, one place a line."""
    from nsbc_rt.config.locate import places, search

    chosen, _ = search(args.config)
    found = chosen is not None and chosen.path.is_file()
    if found:
        print(f"{chosen.path.resolve()} (from {chosen.shown})")
    elif chosen is not None:
        print(f"none: {chosen.shown} is {_what(chosen.path)}")
    else:
        print("none: no place of the search has a config file")
    print(f"searched, in order (the current directory is {Path.cwd()}):")
    for place in places(args.config):
        mark = "  <- in use" if found and place == chosen else ""
        value = "(not set)" if place.path is None and place.source.startswith("$") else (
            "(not given)" if place.path is None else str(place.path))
        print(f"  {place.source:<18} {value:<44} {_what(place.path)}{mark}")
    return 0 if found else 2
