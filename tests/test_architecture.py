"""The rooms and their one-way doors (docs/ARCHITECTURE.md), checked by import-linter's
contracts in pyproject.toml: the contracts hold, and they break when a service package imports
a sibling."""

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def lint(root: Path) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"}
    return subprocess.run([str(LINT), "--config", str(root / "pyproject.toml"), "--no-cache"], cwd=root, env=env,
                          capture_output=True, text=True, timeout=300)


def test_import_contracts_hold():
    r = lint(ROOT)
    assert r.returncode == 0, r.stdout[-3000:]
    assert "Contracts: 2 kept, 0 broken." in r.stdout


def copy_tree(dst: Path) -> Path:
    for name in ("darc", "experiments", "services", "proto"):
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns("__pycache__", "*.pt", "*.png", "*.npz"))
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


def test_a_service_importing_a_sibling_breaks_the_contract(tmp_path):
    root = copy_tree(tmp_path)
    core = root / "services" / "planner" / "core.py"
    core.write_text(core.read_text() + "\nfrom services.sampler import generators  # noqa: E402,F401\n")
    r = lint(root)
    assert r.returncode != 0
    assert "services.planner is not allowed to import services.sampler" in r.stdout


def test_zenoh_in_a_core_module_breaks_the_contract(tmp_path):
    root = copy_tree(tmp_path)
    fk = root / "services" / "domain" / "fastfk.py"
    fk.write_text(fk.read_text() + "\nimport zenoh  # noqa: E402,F401\n")
    r = lint(root)
    assert r.returncode != 0 and "services.domain.fastfk -> zenoh" in r.stdout
