"""numba's on-disk cache is keyed by every kernel file (services/domain/jit.py).

numba checks only a kernel's own file, so a caller compiled with an inlined callee from another
file kept the old callee after that file changed. These tests show the hazard with numba's own
cache and its absence with ours, on a two-file package in a temporary directory, in fresh
processes (the cache is per process start).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

from services.domain import jit

ROOT = Path(__file__).resolve().parents[1]

CALLEE = "from numba import njit\n\n\n@njit(cache=True)\ndef f():\n    return {value}\n"
CALLER = "from numba import njit\n\nfrom kern_a import f\n\n\n@njit(cache=True)\ndef g():\n    return f() + 10\n"
RUN = """import sys
from pathlib import Path
if sys.argv[1] == "darc":
    from services.domain.jit import configure
    configure(Path(sys.argv[2]))
import kern_b
print(kern_b.g())
"""


def _package(tmp: Path, value: int) -> Path:
    pkg = tmp / "pkg"
    pkg.mkdir(exist_ok=True)
    (pkg / "kern_a.py").write_text(CALLEE.format(value=value))
    (pkg / "kern_b.py").write_text(CALLER)
    (pkg / "run.py").write_text(RUN)
    return pkg


def _g(pkg: Path, mode: str, cache: Path) -> int:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_") and k != jit.BASE_ENV}
    env.update(PYTHONPATH=f"{pkg}{os.pathsep}{ROOT}", NUMBA_CACHE_DIR=str(cache))
    out = subprocess.run([sys.executable, "run.py", mode, str(pkg)], cwd=pkg, env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return int(out.stdout.split()[-1])


def test_a_callee_changed_in_another_file_reaches_its_cached_caller(tmp_path):
    """g (kern_b.py) inlines f (kern_a.py). After f changes, numba's cache alone still runs the
    old f inside the cached g; with jit.configure the new digest is a new cache and g sees it."""
    pkg = _package(tmp_path, 1)
    assert _g(pkg, "plain", tmp_path / "plain") == 11
    assert _g(pkg, "darc", tmp_path / "darc") == 11
    _package(tmp_path, 2)
    assert _g(pkg, "plain", tmp_path / "plain") == 11, "numba now invalidates callers itself: jit.py may go"
    assert _g(pkg, "darc", tmp_path / "darc") == 12
    assert len(list((tmp_path / "darc").glob(jit.PREFIX + "*"))) == 2  # one cache per digest


def test_the_digest_follows_kernel_files_only(tmp_path):
    (tmp_path / "k.py").write_text("from numba import njit\nX = 1\n")
    (tmp_path / "plain.py").write_text("Y = 1\n")
    d0 = jit.kernel_digest(tmp_path)
    (tmp_path / "plain.py").write_text("Y = 2\n")
    assert jit.kernel_digest(tmp_path) == d0
    (tmp_path / "k.py").write_text("from numba import njit\nX = 2\n")
    assert jit.kernel_digest(tmp_path) != d0


def test_old_caches_are_pruned_but_recent_ones_and_others_kept(tmp_path, monkeypatch):
    """Of our older caches the 2 newest stay, and any used within a day (the others go); a directory
    that only looks like ours (numba-darc) is never touched; a child process (the base in the
    environment) gets the same directory, not one nested in it."""
    (tmp_path / "k.py").write_text("from numba import njit\n")
    base = tmp_path / "cache"
    old = [base / f"{jit.PREFIX}{i:016x}" for i in range(5)]
    for i, d in enumerate(old):
        d.mkdir(parents=True)
        os.utime(d, (1000 + i, 1000 + i))
    now = time.time()
    for i in range(3):  # three used within the day: the 2 newest are kept as such, the third for its age
        os.utime(old[i], (now - 10 * (i + 1), now - 10 * (i + 1)))
    (base / "numba-darc").mkdir()
    os.utime(base / "numba-darc", (10, 10))
    monkeypatch.delenv(jit.BASE_ENV, raising=False)
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(base))
    monkeypatch.setattr(jit.numba.config, "CACHE_DIR", jit.numba.config.CACHE_DIR)
    path = jit.configure(tmp_path)
    assert path.parent == base and path.name == jit.PREFIX + jit.kernel_digest(tmp_path)
    kept = sorted(d.name for d in base.iterdir())
    assert kept == sorted([old[0].name, old[1].name, old[2].name, "numba-darc"])
    assert os.environ["NUMBA_CACHE_DIR"] == str(path) == jit.numba.config.CACHE_DIR
    assert os.environ[jit.BASE_ENV] == str(base)
    assert jit.configure(tmp_path) == path


def test_a_base_that_cannot_be_created_falls_back_to_the_user_cache(tmp_path, monkeypatch):
    """A base numba could not write to (here under a regular file, which no user can create a
    directory in) would send numba to its own user-wide cache, unkeyed: ours goes to
    $XDG_CACHE_HOME/darc instead."""
    (tmp_path / "k.py").write_text("from numba import njit\n")
    (tmp_path / "file").write_text("")
    monkeypatch.setenv(jit.BASE_ENV, str(tmp_path / "file" / "sub"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(jit.numba.config, "CACHE_DIR", jit.numba.config.CACHE_DIR)
    path = jit.configure(tmp_path)
    assert path.parent == tmp_path / "xdg" / "darc" and path.parent.is_dir()
    assert os.environ[jit.BASE_ENV] == str(path.parent)


def test_every_kernel_file_takes_the_decorator_from_jit():
    """A file importing numba's njit itself would decorate before (or without) the cache setting."""
    direct = re.compile(r"^\s*(from numba import|import numba\b)", re.M)
    offenders = [p.relative_to(ROOT).as_posix() for p in (ROOT / "services").rglob("*.py")
                 if p.name != "jit.py" and direct.search(p.read_text())]
    assert offenders == []
    users = [p for p in (ROOT / "services").rglob("*.py") if "from services.domain.jit import njit" in p.read_text()]
    assert len(users) >= 8
