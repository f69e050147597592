"""numba's on-disk cache, keyed by the contents of every file that holds a kernel.

numba's cache checks only the defining file of a kernel: when ``fast._fused`` inlines
``riccati._kernel`` and riccati.py changes, the cached ``_fused`` still loads, with the old
``_kernel`` compiled into it (numba 0.68, found in issue 17). This module points numba's cache at
a directory named after a digest of all the kernel files of ``services/`` (those that say
``njit``), so that any change to any of them starts a fresh cache. Every kernel file takes its
decorator from here (``from services.domain.jit import njit``; tests/test_jit_cache.py checks
that none imports numba's own), so the cache is set before the first kernel is decorated.

Where: ``<base>/numba-<digest>``; base is ``services/__pycache__``, or a user's
``NUMBA_CACHE_DIR`` when one is set, or ``$XDG_CACHE_HOME/darc`` (``~/.cache/darc``) when
neither is writable. The base goes to child processes as ``DARC_NUMBA_CACHE_BASE`` (and the
cache as ``NUMBA_CACHE_DIR``, which other numba programs started from ours inherit too). Of the
older ``numba-<digest>`` directories in base, the 2 newest and any used within a day are kept.

Limit: a kernel freezes the module globals it reads at compile time; one read from a file that
does not say ``njit`` is not in the digest (none is today: the constants kernels read live in
kernel files).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import time
from pathlib import Path

import numba
from numba import njit

__all__ = ["njit", "configure", "kernel_digest"]

SERVICES = Path(__file__).resolve().parents[1]
PREFIX = "numba-"
OURS = re.compile(PREFIX + "[0-9a-f]{16}")
BASE_ENV = "DARC_NUMBA_CACHE_BASE"
KEEP_OLDER = 2
KEEP_S = 86400.0


def kernel_digest(root: Path) -> str:
    """16 hex digits of SHA-256 over the relative path and bytes of every ``*.py`` under ``root``
    that contains ``njit``, in path order."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        data = p.read_bytes()
        if b"njit" in data:
            h.update(p.relative_to(root).as_posix().encode() + b"\0" + data + b"\0")
    return h.hexdigest()[:16]


def configure(root: Path = SERVICES) -> Path:
    """Set numba's cache directory (``NUMBA_CACHE_DIR`` and ``numba.config.CACHE_DIR``) to
    ``<base>/numba-<digest of root>`` and return it (base: see the module's docstring)."""
    given = os.environ.get(BASE_ENV) or os.environ.get("NUMBA_CACHE_DIR")
    base = Path(given) if given else root / "__pycache__"
    if not _writable(base):
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "darc"
        _writable(base)  # created if it can be; if not, numba falls back to its own locations
    name = PREFIX + kernel_digest(root)
    path = base / name
    os.environ[BASE_ENV] = str(base)
    os.environ["NUMBA_CACHE_DIR"] = str(path)
    numba.config.CACHE_DIR = str(path)
    _prune(base, name)
    return path


def _writable(base: Path) -> bool:
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(base, os.W_OK)


def _prune(base: Path, current: str) -> None:
    """Remove our cache directories in base (``numba-`` and 16 hex digits) but ``current``, the
    :data:`KEEP_OLDER` newest of the others and any modified within :data:`KEEP_S` seconds (a
    process that is still running may write into it)."""
    now = time.time()
    try:
        dirs = [(d.stat().st_mtime, d) for d in base.iterdir()
                if d.name != current and OURS.fullmatch(d.name) and d.is_dir()]
    except OSError:  # not readable: nothing to prune
        return
    dirs.sort(reverse=True)
    for mtime, d in dirs[KEEP_OLDER:]:
        if now - mtime > KEEP_S:
            shutil.rmtree(d, ignore_errors=True)


CACHE_DIR = configure()
