"""Running the Section 5.2 episodes: the resumable cache, the executors, and the Table 5 timing.

A *cell* is an episode spec without its seed; its finished episodes are cached under
``<out>/cache/<sha1 of the cell config>.json`` keyed by seed, so a run resumes where it stopped
and more trials reuse the ones already run. Episodes run in this process, on a process pool
(spawn start method, one BLAS thread each), through the services (``via='services'``: one
``darc up`` per episode), or on ``darc worker`` processes over Zenoh (a
:class:`experiments.worker.Dispatcher`).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from experiments.episodes import TRACE_POLICY
from experiments.table3.grid import T5_HORIZONS, T5_METHODS
from experiments.table3.stats import mean_std

CACHE_VERSION = 1


# ---------------------------------------------------------------------------- cache
def cell_config(spec: dict, via: str) -> dict:
    """The spec without its seed, plus what else decides its results (via, cache and trace versions)."""
    c = {k: v for k, v in spec.items() if k != "seed"}
    c.update(via=via, cache_version=CACHE_VERSION, trace_policy=TRACE_POLICY)
    return c


def cell_hash(cfg: dict) -> str:
    """16 hex digits of the sha1 of the cell config (its cache file name)."""
    return hashlib.sha1(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]


class Cache:
    """Per-cell JSON files ``{"config": ..., "results": {seed: result}}``, written atomically.

    ``root=None`` keeps the cells in memory only (``--no-cache``).
    """

    def __init__(self, root: Path | None):
        self.root = Path(root) if root else None
        self.mem: dict[str, dict] = {}
        if self.root:
            self.root.mkdir(parents=True, exist_ok=True)

    def cell(self, cfg: dict) -> dict:
        """The cell's ``{"config", "results"}``, loaded from disk on first use."""
        h = cell_hash(cfg)
        if h not in self.mem:
            data = {"config": cfg, "results": {}}
            if self.root and (self.root / f"{h}.json").exists():
                data = json.loads((self.root / f"{h}.json").read_text())
            self.mem[h] = data
        return self.mem[h]

    def has(self, spec: dict, via: str) -> bool:
        """Whether the episode of ``spec`` is already in the cache."""
        return str(spec["seed"]) in self.cell(cell_config(spec, via))["results"]

    def save(self, cfg: dict) -> None:
        """Write the cell to disk (a temporary file, then an atomic rename)."""
        if not self.root:
            return
        h = cell_hash(cfg)
        tmp = self.root / f".{h}.json.tmp{os.getpid()}"
        tmp.write_text(json.dumps(self.mem[h]))
        tmp.replace(self.root / f"{h}.json")


# ---------------------------------------------------------------------------- execution
def _init_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except Exception:
        pass


def _task_local(spec: dict) -> dict:
    from experiments.episodes import run_local

    return run_local(spec)


def _task_services(spec: dict) -> dict:
    from experiments.episodes import run_services

    return run_services(spec)


def _indexed(arg):
    j, task, spec = arg
    return j, task(spec)


def execute(specs: list[dict], cache: Cache, via: str = "local", workers: int = 1, dispatcher=None,
            progress: bool = True, desc: str = "episodes") -> list[dict]:
    """Results of ``specs`` (same order), running only those not in the cache.

    ``via``: 'local' (run_local) or 'services' (run_services); ``workers`` > 1 runs them on a
    spawn process pool, a ``dispatcher`` sends them to Zenoh workers instead. A cell is saved
    when its last missing episode finishes, and partial cells are saved on the way out
    (interrupted runs resume).
    """
    cfgs = [cell_config(s, via) for s in specs]
    todo = [i for i, s in enumerate(specs) if not cache.has(s, via)]
    if todo:
        _run_missing(specs, cfgs, todo, cache, via, workers, dispatcher, progress, desc)
    return [cache.cell(c)["results"][str(s["seed"])] for s, c in zip(specs, cfgs)]


def _run_missing(specs, cfgs, todo, cache, via, workers, dispatcher, progress, desc) -> None:
    from tqdm import tqdm

    remaining = Counter(cell_hash(cfgs[i]) for i in todo)
    bar = tqdm(total=len(todo), desc=desc, disable=not progress, file=sys.stderr, dynamic_ncols=True)
    it, pool = _stream(specs, todo, via, workers, dispatcher)
    try:
        for i, r in it:
            c = cfgs[i]
            cache.cell(c)["results"][str(specs[i]["seed"])] = r
            h = cell_hash(c)
            remaining[h] -= 1
            if remaining[h] == 0:
                cache.save(c)
            bar.update(1)
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
        for c in {cell_hash(c): c for c in cfgs}.values():  # keep partial cells too (resumable)
            if remaining.get(cell_hash(c), 0) > 0:
                cache.save(c)


def _stream(specs, todo, via, workers, dispatcher):
    """(iterator of (index into ``specs``, result) in completion order, the pool to close or None)."""
    task = _task_services if via == "services" else _task_local
    sub = [specs[i] for i in todo]
    if dispatcher is not None:
        return ((todo[j], r) for j, r in dispatcher.map(sub)), None
    if workers <= 1:
        return ((i, task(specs[i])) for i in todo), None
    import multiprocessing as mp

    os.environ.setdefault("OMP_NUM_THREADS", "1")  # inherited by the spawned workers
    pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker)
    it = pool.imap_unordered(_indexed, [(j, task, s) for j, s in enumerate(sub)])
    return ((todo[j], r) for j, r in it), pool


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
