"""The CLI's argparse pieces: one-line errors, the ``--config`` search, folder options.

* :class:`Parser` (with :class:`Formatter`): a bad command line is one line,
  ``prog: error: ... (see prog --help)``, exit 2; help lines break at spaces only;
* :func:`standard_config_options`: every subcommand's ``--config`` defaults to None
  with the search's help (:func:`config_help`), and a group of subcommands is named
  by its choices in messages, not by its internal ``dest``;
* :func:`resolve_config`: after parsing, ``args.config`` becomes the file the search
  finds (:func:`nsbc_rt.config.locate.locate_config`);
* :func:`check_output_folder`: a folder option (:data:`OUTPUT_FOLDERS`) that names an
  existing file is refused before the command runs.

No numerical library is imported: the client commands' fast path uses all of it.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from nsbc_rt.errors import NsbcError

#: the option of each command that names an output folder (made if missing)
OUTPUT_FOLDERS = {"simulate": "plots", "stability": "plots", "report": "plots",
                  "identify": "out"}


class OutputFolderError(NsbcError, FileExistsError):
    """A folder option (``--plots``, ``--out``) names an existing file."""

    exit_code = 2


def _columns() -> int:
    """The terminal's width in columns, as :func:`shutil.get_terminal_size` finds it."""
    try:
        columns = int(os.environ["COLUMNS"])
    except (KeyError, ValueError):
        try:
            columns = os.get_terminal_size(sys.__stdout__.fileno()).columns
        except (AttributeError, ValueError, OSError):
            columns = 0
    return columns if columns > 0 else 80


class Formatter(argparse.HelpFormatter):
    """argparse's help formatter, with the width found without importing shutil, and
    lines broken at spaces only (never inside ``nsbc-rt.toml``).

    argparse imports :mod:`shutil` (and with it bz2, lzma) for the width the
    first time any parser is made: about 3 ms of every client command's start.
    """

    def __init__(self, prog: str, indent_increment: int = 2, max_help_position: int = 24,
                 width: int | None = None):
        super().__init__(prog, indent_increment, max_help_position,
                         _columns() - 2 if width is None else width)

    def _split_lines(self, text: str, width: int) -> list[str]:
        import textwrap

        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False,
                             break_long_words=False)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        import textwrap

        return textwrap.fill(" ".join(text.split()), width, initial_indent=indent,
                             subsequent_indent=indent, break_on_hyphens=False,
                             break_long_words=False)


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line: ``prog: error: ... (see prog --help)``."""

    def __init__(self, *args, formatter_class=Formatter, **kwargs):
        super().__init__(*args, formatter_class=formatter_class, **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def config_help(extra: str = "") -> str:
    """The help of a ``--config`` option: the search order and the file it finds now."""
    from nsbc_rt.config.locate import DEFAULT_SEARCH, search

    chosen, _ = search(None)
    now = f"now {chosen.shown}" if chosen is not None else "none is found now"
    return f"TOML config file{extra}; default: {DEFAULT_SEARCH}; {now}"


def standard_config_options(parser: argparse.ArgumentParser) -> None:
    """Give every subcommand's ``--config`` the search (default None and its help), and
    every group of subcommands a name in its messages.

    A parser that resolves its config itself (``own_config`` default, e.g.
    ``plant``) is left alone; a subcommand group without a ``metavar`` gets its
    choices as one (``the following arguments are required: {inspect,convert}``,
    not the internal ``dest``).
    """
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            if action.metavar is None:
                action.metavar = "{" + ",".join(action.choices) + "}"
            for subparser in dict.fromkeys(action.choices.values()):
                standard_config_options(subparser)
        elif action.dest == "config" and not parser.get_default("own_config"):
            action.default = None
            action.metavar = action.metavar or "FILE"
            if "default:" not in (action.help or ""):
                action.help = config_help()


def resolve_config(args: argparse.Namespace) -> None:
    """Replace ``args.config`` by the file the search finds (:mod:`nsbc_rt.config.locate`).

    Raises
    ------
    ConfigNotFoundError
        If a named file does not exist or nothing is found (every place named).
    """
    if "config" in vars(args) and not getattr(args, "own_config", False):
        from nsbc_rt.config.locate import locate_config

        args.config = str(locate_config(args.config))


def check_output_folder(args: argparse.Namespace) -> None:
    """Refuse a folder option that names an existing file, or a path through one.

    Raises
    ------
    OutputFolderError
        Naming the option and the file (exit code 2), before anything is computed.
    """
    dest = OUTPUT_FOLDERS.get(args.command)
    value = getattr(args, dest, None) if dest else None
    if not value:
        return
    path = Path(value)
    for folder in (path, *path.parents):
        if folder.is_dir():
            return
        if folder.exists() or folder.is_symlink():
            if folder == path:
                raise OutputFolderError(f"--{dest} {value} is an existing file: name a "
                                        "folder (it is made if missing)")
            raise OutputFolderError(f"--{dest} {value}: {folder} is an existing file, not "
                                    "a folder")
