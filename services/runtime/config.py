"""Service configuration: one frozen dataclass per service, loaded from a TOML file section
(``deploy/*.toml``) and overridden by command-line flags. Nothing is read from the
environment."""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path


def load_section(path: str | Path | None, section: str) -> dict:
    """The table ``[section]`` of a TOML file (empty without a file)."""
    if path is None:
        return {}
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"config: expected a TOML file but found no file at {p}")
    with p.open("rb") as fh:
        data = tomllib.load(fh)
    table = data.get(section, {})
    if not isinstance(table, dict):
        raise ValueError(f"config [{section}]: expected a table but found {type(table).__name__}")
    return table


def build(cls, values: dict):
    """Instantiate dataclass ``cls`` from ``values``; unknown keys are an error naming them.
    Lists become tuples where the field is a tuple."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ValueError(f"config: unexpected key(s) {unknown} for {cls.__name__}; expected some of {sorted(names)}")
    hints = typing.get_type_hints(cls)
    out = {}
    for k, v in values.items():
        if isinstance(v, list) and "tuple" in str(hints.get(k, "")):
            v = tuple(v)
        out[k] = v
    return cls(**out)


def from_file_and_args(cls, path, section: str, overrides: dict):
    """File values, then every override that is not None."""
    values = load_section(path, section)
    values.update({k: v for k, v in overrides.items() if v is not None})
    return build(cls, values)
