"""``nsbc-rt completion bash|zsh``: a shell completion script made from the CLI's parser.

The script is generated from the argparse parser itself (:func:`command_tree`), so
it always lists the subcommands and options the CLI has: subcommands (and their
own subcommands, ``record inspect``, ``log recover``) with their help, each
command's options, the choices of an option or positional that has them, and
file names for the other option values and positionals.  Install it once::

    nsbc-rt completion bash > ~/.local/share/bash-completion/completions/nsbc-rt
    nsbc-rt completion zsh > "${fpath[1]}/_nsbc-rt"

(or ``source <(nsbc-rt completion bash)`` in a shell).  Generating it builds the
full parser, which imports the record readers (a few seconds); the installed
script costs nothing at shell start.  Nothing here runs per sample.
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass

#: the shells a script is made for
SHELLS = ("bash", "zsh")
#: what a choice must look like to be offered (anything else is left to file completion)
_PLAIN = re.compile(r"[A-Za-z0-9_.,+=:@%/-]+")


@dataclass(frozen=True)
class Option:
    """One option of a command: its flags, help, whether it takes a value, its choices."""

    flags: tuple[str, ...]
    help: str
    takes_value: bool
    choices: tuple[str, ...]


@dataclass(frozen=True)
class CommandNode:
    """One command of the tree.

    Attributes
    ----------
    path
        The subcommand words from the program, e.g. ``("record", "inspect")``
        (``()`` for the program itself).
    options
        Its options.
    subcommands
        ``(name, help)`` of its subcommands.
    choices
        The choices of its positionals (e.g. ``completion``'s shells).
    """

    path: tuple[str, ...]
    options: tuple[Option, ...]
    subcommands: tuple[tuple[str, str], ...]
    choices: tuple[str, ...]


def _plain_choices(choices) -> tuple[str, ...]:
    if choices is None:
        return ()
    return tuple(str(c) for c in choices if _PLAIN.fullmatch(str(c)))


def _one_line(text: str | None, action: argparse.Action | None = None) -> str:
    """``text`` on one line, argparse's ``%(default)s``-style fields filled in."""
    text = " ".join((text or "").split())
    if action is not None:
        text = re.sub(r"%\((\w+)\)s", lambda m: str(getattr(action, m.group(1), "")), text)
    return text.replace("%%", "%")


def command_tree(parser: argparse.ArgumentParser,
                 path: tuple[str, ...] = ()) -> list[CommandNode]:
    """Every command of ``parser``, the program first, then depth first.

    Reads argparse's own action lists (``_actions``, the subparser action's
    ``choices`` and ``_choices_actions``, as argparse's help formatter does).
    """
    options: list[Option] = []
    subcommands: list[tuple[str, str]] = []
    choices: list[str] = []
    children: list[CommandNode] = []
    for action in parser._actions:
        if action.help == argparse.SUPPRESS:
            continue
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in getattr(action, "_choices_actions", [])}
            for name, subparser in action.choices.items():
                if name not in helps:
                    continue  # an alias
                subcommands.append((name, _one_line(helps[name])))
                children += command_tree(subparser, (*path, name))
        elif action.option_strings:
            text = _one_line(action.help, action).split("; ")[0]  # the first clause
            options.append(Option(tuple(action.option_strings), text,
                                  action.nargs != 0, _plain_choices(action.choices)))
        else:
            choices += _plain_choices(action.choices)
    return [CommandNode(path, tuple(options), tuple(subcommands), tuple(choices)), *children]


def _key(path: tuple[str, ...]) -> str:
    """The script's name of a command: ``/record/inspect`` (``""`` for the program)."""
    return "".join(f"/{word}" for word in path)


def _quote(text: str) -> str:
    """A single-quoted shell word (bash and zsh)."""
    return "'" + text.replace("'", "'\\''") + "'"


def _function(prog: str) -> str:
    return "_" + re.sub(r"\W", "_", prog)


def _value_flags(nodes) -> list[tuple[str, tuple]]:
    """``(quoted "<command path> <flag>" pattern, choices)`` of every option that takes a
    value, for the ``case "$cmdpath $prev"`` of either shell's script."""
    return [(_quote(f"{_key(node.path)} {flag}"), tuple(option.choices or ()))
            for node in nodes for option in node.options if option.takes_value
            for flag in option.flags]


def bash_script(parser: argparse.ArgumentParser) -> str:
    """The bash completion script of ``parser`` (a ``complete -F`` function)."""
    prog = parser.prog
    func = _function(prog)
    nodes = command_tree(parser)
    descend = " | ".join(_quote(_key(node.path)) for node in nodes if node.path)
    values = [f"        {pattern}) COMPREPLY=($(compgen -W {_quote(' '.join(choices))} "
              "-- \"$cur\")); return ;;" for pattern, choices in _value_flags(nodes) if choices]
    files = [pattern for pattern, choices in _value_flags(nodes) if not choices]
    bodies = []
    for node in nodes:
        key = _key(node.path)
        flags = " ".join(flag for option in node.options for flag in option.flags)
        words = " ".join([name for name, _ in node.subcommands] + list(node.choices))
        bodies.append(f"        {_quote(key)}) opts={_quote(flags)}; words={_quote(words)} ;;")
    file_case = (f"        {' | '.join(files)})\n"
                 "            compopt -o filenames 2>/dev/null\n"
                 "            COMPREPLY=($(compgen -f -- \"$cur\")); return ;;\n") if files else ""
    return f"""# bash completion for {prog}, generated from its argument parser by
# `{prog} completion bash`.  Install: {prog} completion bash > \\
#     ~/.local/share/bash-completion/completions/{prog}
{func}() {{
    local cur="${{COMP_WORDS[COMP_CWORD]}}" prev="${{COMP_WORDS[COMP_CWORD-1]}}"
    local cmdpath="" word opts="" words="" i
    for ((i = 1; i < COMP_CWORD; i++)); do
        word="${{COMP_WORDS[i]}}"
        case "$cmdpath/$word" in
        {descend}) cmdpath="$cmdpath/$word" ;;
        esac
    done
    case "$cmdpath $prev" in
{chr(10).join(values)}
{file_case}    esac
    case "$cmdpath" in
{chr(10).join(bodies)}
    esac
    if [[ "$cur" == -* ]]; then
        COMPREPLY=($(compgen -W "$opts" -- "$cur"))
    elif [[ -n "$words" ]]; then
        COMPREPLY=($(compgen -W "$words" -- "$cur"))
    else
        compopt -o filenames 2>/dev/null
        COMPREPLY=($(compgen -f -- "$cur"))
    fi
}}
complete -o default -F {func} {prog}
"""


def _described(name: str, text: str) -> str:
    """One ``name:description`` entry of zsh's ``_describe``, quoted."""
    return _quote(name.replace(":", "\\:") + (":" + text if text else ""))


def zsh_script(parser: argparse.ArgumentParser) -> str:
    """The zsh completion script of ``parser`` (``#compdef``; also works when sourced)."""
    prog = parser.prog
    func = _function(prog)
    nodes = command_tree(parser)
    descend = "|".join(_quote(_key(node.path)) for node in nodes if node.path)
    values = [f"    ({pattern}) compadd -- {' '.join(map(_quote, choices))}; return ;;"
              for pattern, choices in _value_flags(nodes) if choices]
    files = [pattern for pattern, choices in _value_flags(nodes) if not choices]
    bodies = []
    for node in nodes:
        key = _key(node.path)
        opts = " ".join(_described(flag, option.help) for option in node.options
                        for flag in option.flags)
        subs = " ".join([_described(name, text) for name, text in node.subcommands]
                        + [_described(choice, "") for choice in node.choices])
        bodies.append(f"    ({_quote(key)}) opts=({opts}); subs=({subs}) ;;")
    file_case = f"    ({'|'.join(files)}) _files; return ;;\n" if files else ""
    return f"""#compdef {prog}
# zsh completion for {prog}, generated from its argument parser by
# `{prog} completion zsh`.  Install: {prog} completion zsh > "${{fpath[1]}}/_{prog}"
{func}() {{
  local cur=${{words[CURRENT]}} prev=${{words[CURRENT-1]}} cmdpath="" word i
  local -a opts subs
  for ((i = 2; i < CURRENT; i++)); do
    word=${{words[i]}}
    case "$cmdpath/$word" in
    ({descend}) cmdpath="$cmdpath/$word" ;;
    esac
  done
  case "$cmdpath $prev" in
{chr(10).join(values)}
{file_case}  esac
  case "$cmdpath" in
{chr(10).join(bodies)}
  esac
  if [[ $cur == -* ]]; then
    _describe -t options option opts
  elif (( ${{#subs}} )); then
    _describe -t commands command subs
  else
    _files
  fi
}}
if [[ ${{zsh_eval_context[-1]}} == loadautofunc ]]; then
  {func} "$@"
else
  compdef {func} {prog}
fi
"""


def add_parser(sub) -> argparse.ArgumentParser:
    """Register ``completion`` on the CLI's subparsers (the CLI sets its ``func``)."""
    text = "print a shell completion script (bash or zsh)"
    cmd = sub.add_parser("completion", help=text, description=(
        "Print a completion script for bash or zsh, generated from nsbc-rt's own argument "
        "parser. Install it once: nsbc-rt completion bash > "
        "~/.local/share/bash-completion/completions/nsbc-rt, or nsbc-rt completion zsh > "
        "\"${fpath[1]}/_nsbc-rt\"."))
    cmd.add_argument("shell", choices=SHELLS, help="the shell")
    return cmd


def script(parser: argparse.ArgumentParser, shell: str) -> str:
    """The completion script of ``parser`` for ``shell`` (one of :data:`SHELLS`)."""
    return bash_script(parser) if shell == "bash" else zsh_script(parser)
