"""Busy processes beside a benchmark: a reproducible busy machine (``darc bench loop --load N``).

Each process spins in pure Python at normal priority (nice 0, the normal policy) until it is
stopped, its parent goes away, or its deadline passes: a load can never outlive its bench.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from typing import Iterator

_SPIN = """
import os, sys, time
deadline, parent = time.monotonic() + float(sys.argv[1]), os.getppid()
x = 0
while time.monotonic() < deadline and os.getppid() == parent:
    for _ in range(20000):
        x = (x * 1103515245 + 12345) & 0xFFFFFFFF
"""


@contextlib.contextmanager
def busy_load(n: int, max_seconds: float) -> Iterator[list[subprocess.Popen]]:
    """``n`` busy-loop processes for the duration of the ``with`` block (at most ``max_seconds``)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"load: expected a number of busy processes >= 0 but found {n!r}")
    env = {k: v for k, v in os.environ.items() if not k.startswith("DARC_")}
    procs = [subprocess.Popen([sys.executable, "-c", _SPIN, str(max_seconds)], env=env, stdin=subprocess.DEVNULL,
                              preexec_fn=_normal_priority) for _ in range(n)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def _normal_priority() -> None:
    """In the child: the normal policy at nice 0, whatever the bench itself runs at."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(-os.nice(0))
