"""Command-line helpers shared by the report commands (table3, cvae, physics)."""

from __future__ import annotations

import argparse

from services.runtime.config import command_line  # noqa: F401  (re-exported for the reports)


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


def save_figure(plt, fig, path) -> str:
    """Lay out ``fig``, write it to ``path`` (PNG, 110 dpi), close it; the path as a string."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
