"""Running the Section 5.2 episodes: the resumable cache, the Dask executor, and the Table 5 timing.

A *cell* is an episode spec without its seed; its finished episodes are cached under
``<out>/cache/<sha1 of the cell config>.json`` keyed by seed. Each episode is appended to the
cell's journal ``<hash>.jsonl`` the moment its result reaches this process, and a cell's journal
is folded into its ``.json`` once the cell is complete (or the run stops), so an interrupted run
resumes where it stopped and more trials reuse the ones already run.

:class:`Executor` runs what the cache lacks: in this process (``workers=1``, or ``via='services'``:
one ``darc up`` per episode, which must run on the main thread), or on Dask distributed, either
a local cluster of ``workers`` processes (one thread each) started and stopped here, or the
``dask worker`` processes of a running ``dask scheduler`` (``scheduler='tcp://HOST:8786'``).
The unit of work is a bundle (:func:`bundles`): the LSTM episodes of one human path share a
forecast memo (:func:`experiments.episodes.run_bundle`); a worker that dies takes its bundle
with it and the scheduler runs it again elsewhere; only completed bundles reach the cache.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from experiments.episodes import TRACE_POLICY, path_key
from services.domain.scenario import SCENARIO_VERSION
from experiments.table3.grid import T5_HORIZONS, T5_METHODS
from experiments.table3.stats import mean_std

CACHE_VERSION = 1
SCHEDULER_TIMEOUT = "20s"


UNIT_RETRIES = 3
"""Times a unit of work whose result could not be fetched is submitted again."""
RECONNECTS = 5
"""Times a run reconnects to its scheduler after losing it before it gives up."""
COMM_TIMEOUTS = {"distributed.comm.timeouts.connect": "120s", "distributed.comm.timeouts.tcp": "600s"}
"""Dask's defaults (30 s) lose the scheduler on a machine loaded ten times over its cores."""

LOCAL_WORKER_CONFIG = {"distributed.worker.profile.enabled": False}
"""The embedded cluster's workers do not run Dask's statistical profiler (a thread that walks the
task's stack every 10 ms, on cores the episodes use): the dashboard keeps its task stream and
progress, not its profile page. Workers of ``--scheduler`` keep their own configuration."""


def _lost_connection() -> tuple:
    """The exceptions of a lost scheduler connection (futures cancelled with it)."""
    from distributed.client import FutureCancelledError
    from distributed.comm import CommClosedError

    from concurrent.futures import CancelledError

    return (FutureCancelledError, CancelledError, CommClosedError, OSError)


class SchedulerError(RuntimeError):
    """No Dask scheduler at the address given (a one-line error at the command line)."""


# ---------------------------------------------------------------------------- cache
def cell_config(spec: dict, via: str) -> dict:
    """The spec without its seed, plus what else decides its results (via, cache, trace and
    scenario versions, and what the spec's planner variant sets: episodes of older scenarios or
    of a variant since changed are never reused)."""
    from services.planner.core import VARIANTS

    c = {k: v for k, v in spec.items() if k != "seed"}
    c.update(via=via, cache_version=CACHE_VERSION, trace_policy=TRACE_POLICY, scenario_version=SCENARIO_VERSION,
             variant_fields=dataclasses.asdict(VARIANTS[spec["variant"]]))
    return c


def cell_hash(cfg: dict) -> str:
    """16 hex digits of the sha1 of the cell config (its cache file name)."""
    return hashlib.sha1(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]


class Cache:
    """Per-cell ``<hash>.json`` files ``{"config": ..., "results": {seed: result}}``, written
    atomically, each with a journal ``<hash>.jsonl`` of ``[seed, result]`` lines appended as
    episodes complete (:meth:`add`) and folded in by :meth:`save`.

    ``root=None`` keeps the cells in memory only (``--no-cache``).
    """

    def __init__(self, root: Path | None):
        self.root = Path(root) if root else None
        self.mem: dict[str, dict] = {}
        if self.root:
            self.root.mkdir(parents=True, exist_ok=True)

    def cell(self, cfg: dict) -> dict:
        """The cell's ``{"config", "results"}``, loaded from disk (file, then journal) on first use."""
        h = cell_hash(cfg)
        if h not in self.mem:
            data = {"config": cfg, "results": {}}
            if self.root and (self.root / f"{h}.json").exists():
                data = json.loads((self.root / f"{h}.json").read_text())
            if self.root and (self.root / f"{h}.jsonl").exists():
                data["results"].update(_journal(self.root / f"{h}.jsonl"))
            self.mem[h] = data
        return self.mem[h]

    def has(self, spec: dict, via: str) -> bool:
        """Whether the episode of ``spec`` is already in the cache."""
        return str(spec["seed"]) in self.cell(cell_config(spec, via))["results"]

    def get(self, spec: dict, via: str) -> dict | None:
        return self.cell(cell_config(spec, via))["results"].get(str(spec["seed"]))

    def add(self, spec: dict, via: str, result: dict) -> None:
        """Record one finished episode: in memory and, at once, a line of the cell's journal."""
        cfg = cell_config(spec, via)
        self.cell(cfg)["results"][str(spec["seed"])] = result
        if self.root:
            with open(self.root / f"{cell_hash(cfg)}.jsonl", "a") as fh:
                fh.write(json.dumps([str(spec["seed"]), result]) + "\n")

    def log_run(self, record: dict) -> None:
        """Append one executor run's record to ``runs.jsonl`` (which runs filled this cache)."""
        if self.root:
            with open(self.root / "runs.jsonl", "a") as fh:
                fh.write(json.dumps(record) + "\n")

    def runs(self) -> list[dict]:
        """The run records of :meth:`log_run`, oldest first."""
        f = self.root / "runs.jsonl" if self.root else None
        return list(_journal_lines(f)) if f and f.exists() else []

    def save(self, cfg: dict) -> None:
        """Write the cell to disk (a temporary file, then an atomic rename), then drop its journal."""
        if not self.root:
            return
        h = cell_hash(cfg)
        self.cell(cfg)
        tmp = self.root / f".{h}.json.tmp{os.getpid()}"
        tmp.write_text(json.dumps(self.mem[h]))
        tmp.replace(self.root / f"{h}.json")
        (self.root / f"{h}.jsonl").unlink(missing_ok=True)


def _journal_lines(path: Path):
    """The JSON values of a journal's lines; a line cut short by a crash is skipped."""
    for line in path.read_text().splitlines():
        try:
            yield json.loads(line)
        except ValueError:
            continue


def _journal(path: Path) -> dict:
    """``{seed: result}`` of a journal; a line cut short by a crash is skipped (that episode reruns)."""
    out = {}
    for item in _journal_lines(path):
        try:
            seed, result = item
        except (ValueError, TypeError):
            continue
        out[str(seed)] = result
    return out


# ---------------------------------------------------------------------------- execution
def bundles(specs: list[dict]) -> list[list[int]]:
    """Indices of ``specs`` grouped into units of work: the episodes of one human path
    (:func:`experiments.episodes.path_key`) together, which share its forecasts (the LSTM's, or
    the known nominal path's window per H) and the NPO-NHU twin (``run_bundle``).

    Ordered by seed, then largest first: the grid fills seed by seed, so a run stopped early
    holds the first seeds of every cell (``--trials K`` then renders them from the cache)."""
    groups: dict = {}
    for i, s in enumerate(specs):
        groups.setdefault(path_key(s), []).append(i)
    return sorted(groups.values(), key=lambda u: (int(specs[u[0]]["seed"]), -len(u)))


def loadavg() -> float | None:
    """The 1-minute load average (None where /proc/loadavg does not exist)."""
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


class Executor:
    """Runs episode specs not yet in a :class:`Cache` and records each result as it arrives.

    via : 'local' (experiments.episodes.run_bundle) or 'services' (run_services, in this
    process, one at a time). workers : local Dask worker processes (1: in this process, no
    Dask). scheduler : a running Dask scheduler's address (its workers are used; ``workers`` is
    ignored). The cluster starts on the first :meth:`run` with work to do and stops on
    :meth:`close`. ``loads`` samples the load average (before, every 30 s, after).
    """

    def __init__(self, via: str = "local", workers: int = 1, scheduler: str | None = None, progress: bool = True):
        self.via, self.workers, self.scheduler, self.progress = via, max(1, int(workers)), scheduler, progress
        self.client = self.cluster = None
        self.loads: list[float] = []
        self.n_workers = 1
        self.label = "in process"

    # -------------------------------------------------------------- cluster
    def _start(self) -> None:
        if self.client is not None or self.via != "local" or (self.workers <= 1 and not self.scheduler):
            return
        import logging

        import dask
        from distributed import Client, LocalCluster

        dask.config.set(COMM_TIMEOUTS)

        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout=SCHEDULER_TIMEOUT)
            except (OSError, TimeoutError) as e:
                raise SchedulerError(f"--scheduler: expected a Dask scheduler at {self.scheduler} but found none "
                                     f"within {SCHEDULER_TIMEOUT} ({type(e).__name__})") from None
            self.label = f"Dask scheduler {self.scheduler}"
        else:
            os.environ.setdefault("OMP_NUM_THREADS", "1")  # the Nanny sets it too (pre-spawn-environ)
            dask.config.set(LOCAL_WORKER_CONFIG)  # the Nannies hand this configuration to their workers
            for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.core"):
                logging.getLogger(name).setLevel(logging.ERROR)  # the nannies and scheduler live in this process
            self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                        silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
            self.label = f"Dask LocalCluster of {self.workers} processes"
        self.n_workers = max(1, len(self.client.scheduler_info().get("workers", {})))
        print(f"{self.label}: {self.n_workers} worker(s), dashboard {self.client.dashboard_link}", file=sys.stderr)

    def _reconnect(self) -> None:
        """A new client on the same scheduler (a loaded machine can starve the connection)."""
        from distributed import Client

        address = self.scheduler or self.cluster.scheduler_address
        try:
            self.client.close(timeout=10)
        except Exception:  # the old connection is gone anyway
            pass
        self.client = Client(address, timeout=SCHEDULER_TIMEOUT)

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _sample_load(self) -> None:
        v = loadavg()
        if v is not None:
            self.loads.append(v)
        self._t_load = time.monotonic()

    # -------------------------------------------------------------- running
    def run(self, specs: list[dict], cache: Cache, desc: str = "episodes", on_result=None) -> list[dict]:
        """Results of ``specs`` (same order), running only those not in ``cache``; each result is
        added to the cache as soon as it arrives. ``on_result(n_done)``, if given, is called after
        each recorded episode (tests use it to stop a worker mid-grid)."""
        todo = [i for i, s in enumerate(specs) if not cache.has(s, self.via)]
        if todo:
            self._run_missing(specs, todo, cache, desc, on_result)
        return [cache.get(s, self.via) for s in specs]

    def _run_missing(self, specs, todo, cache, desc, on_result) -> None:
        from tqdm import tqdm

        cfgs = {i: cell_config(specs[i], self.via) for i in todo}
        remaining = Counter(cell_hash(c) for c in cfgs.values())
        units = [[todo[j] for j in b] for b in bundles([specs[i] for i in todo])]
        t0, first_load = time.time(), len(self.loads)
        self._sample_load()
        self._start()
        bar = tqdm(total=len(todo), desc=desc, unit="ep", disable=not self.progress, file=sys.stderr,
                   dynamic_ncols=True, smoothing=0.05)
        done = 0
        try:
            for attempt in range(RECONNECTS + 1):
                try:
                    for unit, results in self._stream(specs, units):
                        for i, r in zip(unit, results):
                            if cache.has(specs[i], self.via):  # already recorded before a reconnect
                                continue
                            cache.add(specs[i], self.via, r)
                            h = cell_hash(cfgs[i])
                            remaining[h] -= 1
                            if remaining[h] == 0:
                                cache.save(cfgs[i])
                            done += 1
                            if on_result is not None:
                                on_result(done)
                        bar.update(len(unit))
                        if time.monotonic() - self._t_load >= 30.0:
                            self._sample_load()
                    break
                except _lost_connection() as e:
                    if self.client is None or attempt == RECONNECTS:
                        raise
                    print(f"lost the Dask scheduler ({type(e).__name__}); reconnecting, the cache keeps "
                          f"{done} episodes", file=sys.stderr)
                    self._reconnect()
                    units = [[i for i in u if not cache.has(specs[i], self.via)] for u in units]
                    units = [u for u in units if u]
        finally:
            bar.close()
            self._sample_load()
            for c in {cell_hash(c): c for c in cfgs.values()}.values():  # fold partial cells' journals too
                if remaining[cell_hash(c)] > 0:
                    cache.save(c)
            cache.log_run(self._record(t0, len(todo), done, self.loads[first_load:]))

    def _record(self, t0: float, to_run: int, done: int, loads: list[float]) -> dict:
        """One line of the cache's run log: when, how many episodes, on what, under which load."""
        stamp = lambda t: time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t))  # noqa: E731
        return {"started_utc": stamp(t0), "finished_utc": stamp(time.time()), "wall_s": time.time() - t0,
                "episodes_to_run": to_run, "episodes_run": done, "complete": done == to_run,
                "workers": self.n_workers, "executor": self.label,
                "load": {"before": loads[0], "max": max(loads), "after": loads[-1]} if loads else None}

    def _stream(self, specs, units):
        """``(unit, its results)`` in completion order."""
        from experiments.episodes import run_bundle, run_services

        if self.via == "services":
            return (([i], [run_services(specs[i])]) for u in units for i in u)
        if self.client is None:
            return ((u, run_bundle([specs[i] for i in u])) for u in units)
        return self._dask(specs, units, run_bundle)

    def _dask(self, specs, units, task):
        from distributed import as_completed

        futs, unit_of, tries = [], {}, Counter()

        def submit(n: int, u: list[int]):
            f = self.client.submit(task, [specs[i] for i in u], pure=False, priority=len(units) - n)
            futs.append(f)
            unit_of[f.key] = (n, u)
            return f

        for n, u in enumerate(units):  # in order (seed by seed), at falling priority
            submit(n, u)
        ac = as_completed(futs)
        try:
            for f in ac:
                n, u = unit_of.pop(f.key)
                try:
                    results = f.result()
                except _lost_connection():
                    raise
                except Exception as e:  # e.g. its result lost with a worker before it was fetched
                    tries[n] += 1
                    if tries[n] > UNIT_RETRIES:
                        raise
                    print(f"episodes {n}: {type(e).__name__}: {e}; submitting them again", file=sys.stderr)
                    ac.add(submit(n, u))
                    continue
                yield u, results
                f.release()
        finally:
            try:
                self.client.cancel([f for f in futs if not f.done()])
            except Exception:  # the connection may be the thing that failed
                pass


def execute(specs: list[dict], cache: Cache, via: str = "local", workers: int = 1, scheduler: str | None = None,
            progress: bool = True, desc: str = "episodes") -> list[dict]:
    """:meth:`Executor.run` with an executor of its own (started and closed here)."""
    with Executor(via, workers, scheduler, progress) as ex:
        return ex.run(specs, cache, desc)


# ---------------------------------------------------------------------------- Table 5
def table5(repeats: int = 500, horizons=T5_HORIZONS, methods=T5_METHODS) -> dict:
    """Per-candidate time (s) of Planner.plan / Planner.evaluate (this process, one core).

    For each (H, method): ``repeats`` plans from the paper's 'Given' pose on the A path (the
    step counter advances, so every plan draws a new CVAE candidate set). ``evaluate`` is steps
    4-10 of Algorithm 1 (FK, Jacobians, B, Riccati, J*, argmin) for the whole set, ``total`` adds
    candidate generation and the control; both divided by the number of candidates evaluated
    (21 = 20 CVAE + the current pose for the PO methods, 1 for NPO).

    Returns ``{str(H): {method: {"evaluate_per_candidate_s", "plan_per_candidate_s": mean_std,
    "candidates": mean count}}}``.
    """
    from services.domain.robot import FetchModel

    model = FetchModel()
    res: dict = {}
    for H in horizons:
        for m in methods:
            res.setdefault(str(H), {})[m] = _time_plans(model, m, H, repeats)
    return res


def _time_plans(model, method: str, H: int, repeats: int, warmup: int = 10) -> dict:
    """Per-candidate plan / evaluate times of ``repeats`` plans after ``warmup`` untimed ones."""
    from services.domain.scenario import THETA_GIVEN, initial_ee, reference_window, scenario_human
    from services.inprocess import make_planner
    from services.planner.core import PlannerConfig

    theta0 = np.array(THETA_GIVEN)
    pc = PlannerConfig(method=method, H=H, variant="paper")  # Table 5 times the paper's method
    human = scenario_human("A", 60, pc.disturbance(), pc.dt, initial_ee(model))
    pl = make_planner(pc, model, seed=0)
    ev, tot, ncand = [], [], []
    for i in range(repeats + warmup):
        t = 10 + i % 40
        r = pl.plan(theta0, np.zeros(2), reference_window(human.nominal, human.nominal[t], t, H))
        if i >= warmup:
            n = len(r.candidates)
            ev.append(r.timings["evaluate"] / n)
            tot.append(r.timings["total"] / n)
            ncand.append(n)
    return {"evaluate_per_candidate_s": mean_std(ev), "plan_per_candidate_s": mean_std(tot),
            "candidates": float(np.mean(ncand))}
