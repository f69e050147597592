"""Process placement: CPU affinity and scheduling of benchmarks and control-path services.

A control-path service (simulator, planner, sampler, predictor) may ask for a real-time
priority (``SCHED_FIFO``), a nice level and a CPU set (:class:`Scheduling`). They are applied
to the process's main thread before its Zenoh session opens (:func:`apply_scheduling`), so
Zenoh's runtime threads and every thread the service starts inherit them. Where the OS does
not allow one (no ``CAP_SYS_NICE``, no ``rtprio`` limit, a CPU outside the allowed set), the
service falls back to what it may do and says so in one line (:attr:`Applied.summary`, in its
log and health); it never fails to start over scheduling. docs/REALTIME.md says how a robot
computer grants them.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import threading
from dataclasses import dataclass, field, fields

SWITCH_INTERVAL_S = 0.0005
"""The interpreter's thread switch interval under :class:`Scheduling` ``switch_interval``: a
control thread woken while another thread of the same process holds the GIL waits at most
this long (Python's default is 5 ms, half a 100 Hz period)."""


BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""One BLAS thread per process unless the user set otherwise: a service answers one message at a
time, and a BLAS pool spinning beside it (the sampler's 200-sample decoder crosses OpenBLAS's
threading threshold) only takes the other services' CPU. It also fixes the rounding: on an
AVX-512 machine (AMD EPYC) OpenBLAS's threaded decode differs from its one-thread decode in
the last bits, the refinement onto the pose carries that to about 1e-8 rad, and an in-process
episode then differs from the same episode over the services by ~1e-8 of C_total."""


def one_blas_thread(env: dict) -> dict:
    """``env`` with each of :data:`BLAS_THREADS` set to 1 where it is not set (returns it).
    BLAS reads them when it loads: apply before numpy is imported."""
    for k in BLAS_THREADS:
        env.setdefault(k, "1")
    return env


def pin_one_core() -> bool:
    """Pin this process to its first allowed CPU; False where the OS does not allow it."""
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        return True
    except (AttributeError, OSError):
        return False


@dataclass(frozen=True)
class _SchedSpec:
    """The scheduling settings, declared once: :class:`Scheduling` validates them,
    :class:`SchedFields` carries them in a service's configuration."""

    rt_priority: int = 0
    nice: int = 0
    cpus: tuple[int, ...] = ()
    switch_interval: bool = False
    cpu_latency_us: int = -1


SCHED_FIELDS = tuple(f.name for f in fields(_SchedSpec))


@dataclass(frozen=True)
class Scheduling(_SchedSpec):
    """rt_priority : SCHED_FIFO priority 1..99 (0: the normal time-sharing policy).
    nice : nice level -20..19 (applied under the normal policy, or when SCHED_FIFO is refused).
    cpus : CPUs to run on (empty: all allowed). switch_interval : shorten the GIL switch interval
    to :data:`SWITCH_INTERVAL_S`. cpu_latency_us : hold a PM QoS request on
    ``/dev/cpu_dma_latency`` for this many microseconds while the process runs (-1: none; 0:
    idle CPUs poll instead of halting, so a wake-up costs no idle-state exit; machine-wide)."""

    def __post_init__(self):
        if isinstance(self.rt_priority, bool) or not isinstance(self.rt_priority, int) or not 0 <= self.rt_priority <= 99:
            raise ValueError(f"rt_priority: expected an integer 0..99 but found {self.rt_priority!r}")
        if isinstance(self.nice, bool) or not isinstance(self.nice, int) or not -20 <= self.nice <= 19:
            raise ValueError(f"nice: expected an integer -20..19 but found {self.nice!r}")
        cpus = tuple(self.cpus)
        if any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in cpus):
            raise ValueError(f"cpus: expected CPU numbers >= 0 but found {list(cpus)!r}")
        object.__setattr__(self, "cpus", cpus)
        v = self.cpu_latency_us
        if isinstance(v, bool) or not isinstance(v, int) or v < -1:
            raise ValueError(f"cpu_latency_us: expected -1 (none) or microseconds >= 0 but found {v!r}")

    @property
    def default(self) -> bool:
        return self == Scheduling()


@dataclass
class Applied:
    """What :func:`apply_scheduling` did: ``policy`` ('fifo N' or 'normal'), ``nice``, ``cpus``
    (the CPUs the process may run on afterwards) and ``refused`` (what the OS refused, why)."""

    policy: str = "normal"
    nice: int = 0
    cpus: tuple[int, ...] = ()
    refused: list[str] = field(default_factory=list)
    cpu_latency: object = None  # the open /dev/cpu_dma_latency file: the request lasts while it is open

    @property
    def summary(self) -> str:
        s = f"{self.policy}, nice {self.nice}, cpus {','.join(map(str, self.cpus)) or 'all'}"
        if self.cpu_latency is not None:
            s += f", cpu latency {self.cpu_latency.latency_us} us"
        return s + (f" (refused: {'; '.join(self.refused)})" if self.refused else "")


def _threads() -> list[int]:
    """The thread ids of this process (Linux); [0] (the calling thread) elsewhere. Threads made
    at import time (BLAS and torch pools) exist before the service applies its scheduling."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def _each_thread(fn) -> None:
    """``fn(tid)`` for every thread: the calling one first (its refusal is the one reported),
    then the others (a thread that ended meanwhile is skipped)."""
    fn(0)
    me = threading.get_native_id()
    for tid in _threads():
        if tid != me:
            try:
                fn(tid)
            except (ProcessLookupError, PermissionError):
                pass


def _set_cpus(cpus: tuple[int, ...], out: Applied) -> None:
    if cpus:
        try:
            _each_thread(lambda tid: os.sched_setaffinity(tid, set(cpus)))
        except (AttributeError, OSError, ValueError) as exc:
            out.refused.append(f"cpus {','.join(map(str, cpus))}: {exc}")
    try:
        out.cpus = tuple(sorted(os.sched_getaffinity(0)))
    except AttributeError:
        out.cpus = ()


def _set_fifo(priority: int, out: Applied) -> bool:
    try:
        _each_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority)))
    except (AttributeError, OSError) as exc:
        out.refused.append(f"SCHED_FIFO {priority}: {exc}")
        return False
    out.policy = f"fifo {priority}"
    return True


def _set_nice(nice: int, out: Applied) -> None:
    try:
        _each_thread(lambda tid: os.setpriority(os.PRIO_PROCESS, tid, nice))
    except OSError as exc:
        out.refused.append(f"nice {nice}: {exc}")


class _LatencyRequest:
    """An open ``/dev/cpu_dma_latency`` holding ``latency_us`` (closed with the process)."""

    def __init__(self, latency_us: int, path: str = "/dev/cpu_dma_latency"):
        self.latency_us = latency_us
        self.fd = os.open(path, os.O_WRONLY)
        os.write(self.fd, int(latency_us).to_bytes(4, sys.byteorder, signed=True))


def _hold_cpu_latency(us: int, out: Applied) -> None:
    try:
        out.cpu_latency = _LatencyRequest(us)
    except OSError as exc:
        out.refused.append(f"cpu latency {us} us: {exc}")


def apply_scheduling(s: Scheduling) -> Applied:
    """Apply ``s`` to every thread of the process, at start before the Zenoh session opens
    (later threads inherit it); never raises on a refusal, records it in ``refused``. With
    SCHED_FIFO granted, ``nice`` does not apply (it orders only time-shared threads)."""
    out = Applied()
    _set_cpus(s.cpus, out)
    fifo = bool(s.rt_priority) and _set_fifo(s.rt_priority, out)
    if s.nice and not fifo:
        _set_nice(s.nice, out)
    out.nice = os.getpriority(os.PRIO_PROCESS, 0)
    if s.cpu_latency_us >= 0:
        _hold_cpu_latency(s.cpu_latency_us, out)
    if s.switch_interval:
        sys.setswitchinterval(SWITCH_INTERVAL_S)
    return out


def demote_this_thread() -> bool:
    """Run the calling thread under the normal policy (for a thread of a real-time service that
    is not on the control path, e.g. the plan queryable's workers, or a process pool's worker
    process, as its initializer); False if refused or already."""
    try:
        if os.sched_getscheduler(0) == os.SCHED_OTHER:
            return False
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (AttributeError, OSError):
        return False


@dataclass(frozen=True)
class SchedFields(_SchedSpec):
    """The scheduling fields of a control-path service's configuration (a base of its frozen
    dataclass; the service's ``__post_init__`` calls this one's). See :class:`Scheduling`."""

    def __post_init__(self):
        self.scheduling()  # validates, with Scheduling's messages

    def scheduling(self) -> Scheduling:
        kw = {name: getattr(self, name) for name in SCHED_FIELDS}
        return Scheduling(**kw | {"cpus": tuple(self.cpus), "switch_interval": bool(self.switch_interval)})


def _cpu_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(c) for c in text.split(",") if c.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of CPU numbers such as 0,1 but found {text!r}") from None


def add_sched_args(p, **kw) -> None:
    """``--rt-priority``, ``--nice``, ``--cpus``, ``--switch-interval`` on parser or group ``p``
    (``kw``: e.g. ``default=argparse.SUPPRESS``, absent unless typed)."""
    p.add_argument("--rt-priority", dest="rt_priority", type=int, metavar="N", **kw,
                   help="run under SCHED_FIFO at priority N (1-99; needs CAP_SYS_NICE or an rtprio limit; "
                        "refused: falls back to --nice; see docs/REALTIME.md)")
    p.add_argument("--nice", type=int, metavar="N", **kw, help="nice level (-20..19; below 0 needs CAP_SYS_NICE)")
    p.add_argument("--cpus", type=_cpu_list, metavar="LIST", **kw, help="CPU affinity, e.g. 1 or 0,1 (default all)")
    p.add_argument("--switch-interval", dest="switch_interval", action="store_true", **kw,
                   help=f"shorten the GIL switch interval to {SWITCH_INTERVAL_S * 1e3:g} ms (Python's default: 5 ms)")
    p.add_argument("--cpu-latency", dest="cpu_latency_us", type=int, metavar="US", **kw,
                   help="hold /dev/cpu_dma_latency at US microseconds while running (0: idle CPUs poll, no idle-state "
                        "exit on a wake-up; machine-wide, costs idle power; needs root; default: untouched)")


def settle_heap() -> int:
    """Collect once, then move every object alive now (modules, models, kernels: what start-up
    made) into the collector's permanent generation (``gc.freeze``), so that a later full
    collection on the control path does not walk them. Call when start-up is over; returns the
    number of frozen objects."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
