"""Installs that do not drift: every dependency bounded above, and the environment the tests
run in holds exactly the versions of requirements.lock (what `make test` installs)."""

import re
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]


def locked() -> dict[str, str]:
    out = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.\-]+)==([^\s;]+)", line)
        if m:
            out[canonicalize_name(m.group(1))] = m.group(2)
    return out


def declared() -> list[Requirement]:
    proj = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return [Requirement(r) for r in proj["dependencies"] + proj["optional-dependencies"]["test"]]


def test_every_dependency_has_an_upper_bound():
    for req in declared():
        ops = {s.operator for s in req.specifier}
        assert ops & {"<", "=="}, f"{req}: expected an upper bound (< next major) or an exact pin but found {ops}"


def test_lock_satisfies_the_declared_ranges():
    lock = locked()
    for req in declared():
        name = canonicalize_name(req.name)
        assert name in lock, f"{req.name}: expected in requirements.lock (run make lock)"
        assert req.specifier.contains(lock[name].split("+")[0], prereleases=True), (req, lock[name])


def test_installed_versions_are_the_locked_ones():
    lock = locked()
    wrong = {}
    for name, version in lock.items():
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            wrong[name] = (version, None)
            continue
        if have != version:
            wrong[name] = (version, have)
    assert not wrong, f"expected the versions of requirements.lock but found (locked, installed): {wrong}"
