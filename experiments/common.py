"""Command-line helpers shared by the report commands (table3, cvae)."""

from __future__ import annotations

import argparse
import shlex
from typing import Callable


def command_line(prog: str, args: argparse.Namespace, add_args: Callable[[argparse.ArgumentParser], None]) -> str:
    """The command that reproduces ``args``: ``prog`` and every flag whose value differs from its default.

    Flags follow the order of ``add_args``; a flag's name is ``--`` + its dest with ``_`` as ``-``
    (the convention of every report's ``add_args``). Attributes of ``args`` that ``add_args`` does
    not declare (a parent parser's ``func``, ``target``, ...) are left out, so this works for the
    report's own parser and for a subparser mounted in ``darc``.
    """
    p = argparse.ArgumentParser(add_help=False)
    add_args(p)
    words = [prog]
    for dest, default in vars(p.parse_args([])).items():
        value = getattr(args, dest, default)
        if value == default:
            continue
        flag = "--" + dest.replace("_", "-")
        if value is True:
            words.append(flag)
        elif isinstance(value, list):
            for v in value:
                words += [flag, shlex.quote(str(v))]
        else:
            words += [flag, shlex.quote(str(value))]
    return " ".join(words)


def comma_list(flag: str, text: str, choices=None, kind=str) -> list:
    """``'a,b'`` -> ``[kind('a'), kind('b')]`` (empty items dropped), each in ``choices`` if given.

    Raises ``ValueError`` naming ``flag``, what was expected and what was found.
    """
    items = [x for x in text.split(",") if x]
    try:
        values = [kind(x) for x in items]
    except ValueError:
        raise ValueError(f"{flag}: expected a comma list of {kind.__name__} but found {text!r}") from None
    bad = [x for x in values if choices is not None and x not in choices]
    if bad or not values:
        expected = f"a comma list of {', '.join(map(str, choices))}" if choices is not None else "a non-empty list"
        raise ValueError(f"{flag}: expected {expected} but found {text!r}")
    return values


def check_positive(args: argparse.Namespace, names) -> None:
    """Raise ``ValueError`` naming the first flag of ``names`` (dests) whose int value is < 1 (None passes)."""
    for name in names:
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ValueError(f"--{name.replace('_', '-')}: expected an integer >= 1 but found {v}")
