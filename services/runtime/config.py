"""Service configuration: one configuration path for every service.

One frozen dataclass per service holds the defaults. A TOML file (``--config FILE``) overrides
them, one table per service (``[planner]``, ``[simulator]``, ...). Only the flags a user actually
typed override the file: service parsers use ``argparse.SUPPRESS`` as their default, so an
untyped flag is absent from the parsed namespace. Nothing is read from the environment.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import shlex
import tomllib
import typing
from pathlib import Path
from typing import Callable

import tomli_w

from services.domain.errors import DarcValueError


class ConfigError(DarcValueError):
    """A configuration value or file is wrong; the message names where it came from."""


def load_file(path: str | Path | None) -> dict:
    """Every table of a TOML file (empty without a file)."""
    if path is None:
        return {}
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"--config: expected a TOML file but found no file at {p}")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {p}: expected TOML but found a syntax error: {exc}") from None


def load_section(path: str | Path | None, section: str) -> dict:
    """The table ``[section]`` of a TOML file (empty without a file or without the table)."""
    table = load_file(path).get(section, {})
    if not isinstance(table, dict):
        raise ConfigError(f"--config {path} [{section}]: expected a table but found {type(table).__name__}")
    return dict(table)


def field_names(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def _coerce(cls, values: dict) -> dict:
    hints = typing.get_type_hints(cls)
    out = {}
    for k, v in values.items():
        if isinstance(v, list) and "tuple" in str(hints.get(k, "")):
            v = tuple(v)
        out[k] = v
    return out


def build(cls, values: dict, origin: typing.Callable[[str], str] | None = None):
    """Instantiate dataclass ``cls`` from ``values``. Unknown keys and invalid values raise
    :class:`ConfigError`; ``origin(field)`` names where a value came from (a flag, a file table)."""
    names = field_names(cls)
    unknown = sorted(set(values) - names)
    where = origin or (lambda k: k)
    if unknown:
        raise ConfigError(f"{where(unknown[0])}: unexpected key(s) {unknown} for {cls.__name__}; "
                          f"expected some of {sorted(names)}")
    try:
        return cls(**_coerce(cls, values))
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        field = msg.split(":", 1)[0].strip()
        if field in names:  # "H: expected ... but found ..." -> "--horizon: expected ..."
            raise ConfigError(f"{where(field)}:{msg.split(':', 1)[1]}") from None
        raise ConfigError(f"{cls.__name__}: {msg}") from None


def from_file_and_args(cls, path, section: str, overrides: dict, flags: dict | None = None):
    """Dataclass defaults, then the file's ``[section]``, then every override that is not None.
    ``flags`` maps a field to the flag that sets it, for error messages."""
    values = load_section(path, section)
    from_file = set(values)
    typed = {k: v for k, v in overrides.items() if v is not None}
    values.update(typed)

    def origin(k: str) -> str:
        if k in typed:
            return (flags or {}).get(k) or f"--{k.replace('_', '-')}"
        return f"{path} [{section}] {k}" if k in from_file else k

    return build(cls, values, origin)


def config_from_args(cls, args: argparse.Namespace, section: str, parser: argparse.ArgumentParser | None = None):
    """The service's configuration from its parsed flags: only the dataclass fields the user
    typed (absent under ``argparse.SUPPRESS``, or None) override the ``--config`` file. With
    ``parser``, errors name the flag as typed (``--horizon`` for the field ``H``)."""
    names = field_names(cls)
    typed = {k: v for k, v in vars(args).items() if k in names}
    flags = {a.dest: max(a.option_strings, key=len) for a in parser._actions if a.option_strings} if parser else {}
    return from_file_and_args(cls, getattr(args, "config", None), section, typed, flags)


def dump(tables: dict[str, object]) -> str:
    """TOML text of ``{section: dataclass instance or dict}``; tuples become arrays."""
    out = {}
    for name, cfg in tables.items():
        d = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg)
        out[name] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items() if v is not None}
    return tomli_w.dumps(out)


def add_service_args(p: argparse.ArgumentParser, section: str) -> None:
    """Flags every service has: ``--config`` and ``-v``."""
    p.add_argument("--config", default=None, metavar="FILE",
                   help=f"TOML file whose [{section}] table overrides the defaults (typed flags override the file)")
    p.add_argument("-v", "--verbose", action="store_true", default=False, help="debug logging")


def setup_logging(service: str, verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format=f"%(asctime)s {service} %(levelname)s %(message)s")


def service_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A parser whose config flags default to SUPPRESS (absent unless typed)."""
    return argparse.ArgumentParser(prog=prog, description=description, argument_default=argparse.SUPPRESS)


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
