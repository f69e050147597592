"""Process placement for benchmarks and control threads."""

from __future__ import annotations

import os


def pin_one_core() -> bool:
    """Pin this process to its first allowed CPU; False where the OS does not allow it."""
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        return True
    except (AttributeError, OSError):
        return False
