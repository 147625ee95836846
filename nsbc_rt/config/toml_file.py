"""Reading a config file: the whole TOML document, or one plain table of it, line by line.

:func:`read_text` and :func:`parse_toml` read a file and parse it with :mod:`tomllib`;
the loader (:func:`nsbc_rt.config.loader.load_config`) reads every file so.

:func:`read_table` gives one table, ``[daemon]`` for the client commands
(:func:`nsbc_rt.config.daemon.read_daemon_config`), without importing :mod:`tomllib`
when the file lets :func:`plain_table` read it: ``tomllib`` (with the ``typing``,
``datetime`` and regular expressions it imports) is about 9 ms of a start-up that is
measured against ``python -c "import zenoh"`` (docs/BENCHMARKS.md (f)).
:func:`plain_table` reads only a plain form of TOML and gives up (None) on anything
else, and then :mod:`tomllib` reads the file: so the table is the one TOML defines, or
:mod:`tomllib`'s own error.  The loader compares the two readings of every file it
loads (:func:`check_plain_table`): a file whose ``[daemon]`` they would see
differently is refused, so the daemon and its clients never disagree on a setting.

The plain form, which the repository's configs and ``nsbc-rt``'s docs use:

* no multi-line string (``\"\"\"``, ``'''``) anywhere, no control character but tab,
  and no key outside a table (before the first ``[header]``);
* every line that starts with ``[`` is a table header ``[a.b]`` or ``[[a.b]]`` of bare
  or quoted keys without escapes; the table itself is one ``[name]`` header, never
  repeated, with no ``[name.sub]`` or ``[[name]]``;
* in the table, one ``key = value`` a line: a bare key, never repeated, and a basic
  string without ``\\``, a literal string, ``true``/``false``, a decimal integer or a
  decimal float (no ``inf``/``nan``), then at most a comment.

Lines outside the table are not read (a mistake there is the loader's to report).
Nothing here runs per sample.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from nsbc_rt.errors import ConfigError

# --------------------------------------------------------------------------- the plain form
#: the characters of a bare key
_BARE = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")
#: a decimal integer or float of TOML (group 1 or 2: it is a float), without inf and nan
_NUMBER = re.compile(r"[+-]?(?:0|[1-9](?:_?[0-9])*)(\.[0-9](?:_?[0-9])*)?"
                     r"([eE][+-]?[0-9](?:_?[0-9])*)?")
#: a control character but tab (``\n`` is taken out first, and ``\r`` before it):
#: TOML allows none
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")


def plain_table(text: str, name: str) -> dict | None:
    """The table ``[name]`` of TOML document ``text`` if it is in the plain form, else None.

    Parameters
    ----------
    text
        The whole document (``\\n`` or ``\\r\\n`` line ends).
    name
        A bare key: the top-level table to read.

    Returns
    -------
    dict or None
        ``{key: value}`` (str, bool, int or float, as :mod:`tomllib` gives them; empty
        when the document has no such table), or None when the document is not in the
        plain form (see the module), and only :mod:`tomllib` can tell what it holds.
    """
    text = text.replace("\r\n", "\n")
    if '"""' in text or "'''" in text or _CONTROL.search(text.replace("\n", "")):
        return None
    table: dict | None = None   # the entries of [name], once its header is seen
    inside = False              # the lines read now are [name]'s
    top = True                  # no header yet: a key here is outside every table
    for raw in text.split("\n"):
        line = raw.strip(" \t")
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            header = _header(line)
            if header is None:
                return None
            array, keys = header
            top = False
            inside = keys[0] == name
            if inside and (array or len(keys) > 1 or table is not None):
                return None     # [[name]], [name.sub] or a second [name]: tomllib's to say
            if inside:
                table = {}
            continue
        if top:
            return None         # a top-level key may be a dotted name.key or an inline table
        if not inside:
            continue
        key, _, value = line.partition("=")
        key = key.rstrip(" \t")
        value = _scalar(value.lstrip(" \t"))
        if not key or not _BARE.issuperset(key) or key in table or value is None:
            return None
        table[key] = value[0]
    return {} if table is None else table


def _header(line: str) -> tuple[bool, list[str]] | None:
    """``[a."b"]`` -> ``(False, ["a", "b"])``, ``[[a]]`` -> ``(True, ["a"])``; None if it
    is not a header of bare or quoted keys without escapes (then a comment or nothing)."""
    array = line.startswith("[[")
    rest = line[2 if array else 1:]
    keys = []
    while True:
        rest = rest.lstrip(" \t")
        if rest[:1] in ("'", '"'):
            end = rest.find(rest[0], 1)
            if end < 0 or "\\" in rest[1:end]:
                return None
            keys.append(rest[1:end])
            rest = rest[end + 1:]
        else:
            length = next((i for i, c in enumerate(rest) if c not in _BARE), len(rest))
            if not length:
                return None
            keys.append(rest[:length])
            rest = rest[length:]
        rest = rest.lstrip(" \t")
        if not rest.startswith("."):
            break
        rest = rest[1:]
    close = "]]" if array else "]"
    if not rest.startswith(close):
        return None
    return (array, keys) if _ends(rest[len(close):]) else None


def _scalar(text: str) -> tuple[str | bool | int | float] | None:
    """``(value,)`` of a value that starts ``text`` and ends its line (then a comment or
    nothing): a basic string without ``\\``, a literal string, a boolean, a decimal
    integer or float; None for anything else."""
    if text[:1] in ("'", '"'):
        end = text.find(text[0], 1)
        if end < 0 or (text[0] == '"' and "\\" in text[1:end]) or not _ends(text[end + 1:]):
            return None
        return (text[1:end],)
    token = text.split("#", 1)[0].rstrip(" \t")
    if not _ends(text[len(token):]):
        return None
    if token in ("true", "false"):
        return (token == "true",)
    number = _NUMBER.fullmatch(token)
    if number is None:
        return None
    digits = token.replace("_", "")
    return (float(digits) if number.group(1) or number.group(2) else int(digits),)


def _ends(rest: str) -> bool:
    """Whether ``rest``, what follows a value or a header, is only a comment or blank."""
    rest = rest.lstrip(" \t")
    return not rest or rest.startswith("#")


# --------------------------------------------------------------------------- files
def read_text(path: str | os.PathLike) -> str:
    """The text of config file ``path`` (UTF-8).

    The file is named in messages as ``str(Path(path))`` (``./a.toml`` as ``a.toml``),
    as :attr:`nsbc_rt.config.loader.Config.path` names it.

    Raises
    ------
    ConfigError
        If it cannot be read or is not UTF-8.
    """
    file = Path(path)
    try:
        return file.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config: {exc.strerror}", file=str(file)) from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", file=str(file)) from exc


def parse_toml(text: str, path: str | os.PathLike) -> dict:
    """TOML document ``text`` of file ``path``, parsed by :mod:`tomllib`.

    Raises
    ------
    ConfigError
        Naming the file, if it is not valid TOML.
    """
    import tomllib

    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", file=str(Path(path))) from exc


def read_table(path: str | os.PathLike, name: str) -> dict:
    """Table ``[name]`` of config file ``path`` (empty if it has none).

    :func:`plain_table` reads it when the file is in the plain form, else
    :mod:`tomllib` reads the whole file.  In the plain form the file's other lines
    are not read, so a mistake there is not reported here.

    Raises
    ------
    ConfigError
        If the file cannot be read, or (not in the plain form) is not valid TOML.
    """
    text = read_text(path)
    table = plain_table(text, name)
    if table is None:
        table = parse_toml(text, path).get(name, {})
    return table


def check_plain_table(text: str, data: dict, name: str, path: str | os.PathLike) -> None:
    """Refuse a file whose ``[name]`` :func:`plain_table` reads otherwise than TOML does.

    ``data`` is ``text`` parsed by :mod:`tomllib`.  The two agree on every file in the
    plain form (``tests/test_config_fast.py`` checks the rules against :mod:`tomllib`);
    this makes sure that a file they would disagree on is never loaded.

    Raises
    ------
    ConfigError
        Naming the key that reads differently.
    """
    plain = plain_table(text, name)
    if plain is None:
        return
    toml = data.get(name, {})  # a table: in the plain form nothing else can define name
    for key in sorted({*plain, *toml}):
        mine, theirs = plain.get(key, "(nothing)"), toml.get(key, "(nothing)")
        if type(mine) is not type(theirs) or mine != theirs:
            raise ConfigError(
                f"reads as {mine!r} line by line but as {theirs!r} as TOML (a bug of "
                "nsbc-rt's reader for the client commands): write the value plainly, "
                'e.g. key = "text" or key = 123', file=str(Path(path)), key=f"{name}.{key}")
