"""One experiment episode from a JSON-able *spec*, run in process or through the services.

A spec is a flat dict (JSON-able: it keys the resumable cache and travels to Dask workers)::

    {"scenario": "A", "predictor": "nominal", "method": "PO-HU", "H": 8, "q": 1500.0,
     "eta": 0.3, "seed": 0, "steps": 500, "generator": "cvae", "drift": "add", "variant": "paper"}

``variant`` is the planner's (services/planner/core.py VARIANTS): the paper-reproduction
columns run ``paper`` (Algorithm 1 as printed), the product's columns ``darc``.

:func:`run_local` wraps :func:`services.simulator.episode.run_episode` (nothing is changed in
the episode or planner); a :class:`RecordingPlanner` subclass records, per step, the tracking
part ``u*(0)`` and the pose part ``u_bar`` of the command, so the report can split the control
term of eq. (20). :func:`run_services` runs the same episode through the four services as
processes over Zenoh in lockstep (``darc up``, kinematic plant) and returns its summary.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import os
import signal
import time

import numpy as np

from services.planner.core import Planner, PlannerConfig

SPEC_KEYS = ("scenario", "predictor", "method", "H", "q", "eta", "seed", "steps", "generator", "drift", "variant")

#: Which episodes keep per-step traces (figures 5 and 6): a pure function of the spec, so that
#: it is part of the cache key through :data:`TRACE_POLICY`.
TRACE_POLICY = "v1: cost_steps if q=1500, eta=0.3; xyz paths if also seed<10 and method in PO-HU/NPO-NHU"
FIG5_METHODS = ("PO-HU", "NPO-NHU")
FIG5_TRIALS = 10


def make_spec(scenario: str, predictor: str, method: str, H: int, q: float, eta: float, seed: int,
              steps: int, generator: str = "cvae", drift: str | None = None, variant: str = "paper") -> dict:
    """One episode's spec; ``variant`` 'paper' (the reproduction, the default here) or 'darc'."""
    from services.planner.core import default_drift

    return {"scenario": scenario, "predictor": predictor, "method": method, "H": int(H), "q": float(q),
            "eta": float(eta), "seed": int(seed), "steps": int(steps), "generator": generator,
            "drift": drift or default_drift(predictor), "variant": variant}


def check_spec(spec: dict) -> dict:
    missing = [k for k in SPEC_KEYS if k not in spec]
    extra = [k for k in spec if k not in SPEC_KEYS]
    if missing or extra:
        raise ValueError(f"episode spec: missing {missing}, unknown {extra}")
    return spec


def planner_config(spec: dict) -> PlannerConfig:
    return PlannerConfig(method=spec["method"], H=int(spec["H"]), q_weight=float(spec["q"]), eta=float(spec["eta"]),
                         drift=spec["drift"], generator=spec["generator"], variant=spec["variant"])


def episode_config(spec: dict):
    from services.inprocess import EpisodeConfig

    check_spec(spec)
    return EpisodeConfig(scenario=spec["scenario"], steps=int(spec["steps"]), seed=int(spec["seed"]),
                         planner=planner_config(spec), predictor=spec["predictor"])


def keeps_costs(spec: dict) -> bool:
    return float(spec["q"]) == 1500.0 and float(spec["eta"]) == 0.3


def keeps_paths(spec: dict) -> bool:
    return keeps_costs(spec) and int(spec["seed"]) < FIG5_TRIALS and spec["method"] in FIG5_METHODS


class RecordingPlanner(Planner):
    """A :class:`Planner` that records each step's ``u*(0)``, ``u_bar`` and the wrapped
    ``theta_bar* - theta0`` (nothing else changes)."""

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.u0: list[np.ndarray] = []
        self.ubar: list[np.ndarray] = []
        self.dtheta: list[np.ndarray] = []

    def plan(self, theta0, *args, **kw):
        res = super().plan(theta0, *args, **kw)
        self.u0.append(res.u_seq[0].copy())
        self.ubar.append(res.u_bar.copy())
        self.dtheta.append(self.model.wrapped_delta(res.theta_bar, np.asarray(theta0, dtype=float)))
        return res


_MODEL = None
_PLANNERS: dict = {}
_GENERATORS: dict = {}


def _model():
    global _MODEL
    if _MODEL is None:
        from services.domain.robot import FetchModel

        _MODEL = FetchModel()
    return _MODEL


def _planner(pc: PlannerConfig) -> RecordingPlanner:
    """One planner per configuration per process (run_episode resets it with the episode seed;
    a test checks that a reused planner gives the fresh planner's episode)."""
    p = _PLANNERS.get(pc)
    if p is None:
        p = _PLANNERS[pc] = RecordingPlanner(pc, model=_model(), generator=_generator(pc.generator))
    return p


def _generator(name: str):
    """One candidate generator per name per process, shared by the planners (a draw is a
    function of (theta0, K, seed) alone; loading the CVAE takes about 0.5 s)."""
    g = _GENERATORS.get(name)
    if g is None:
        from services.sampler.generators import make_generator

        g = _GENERATORS[name] = make_generator(name, _model())
    return g


class ForecastMemo:
    """The predictor of one human path, memoised: ``forecast(history, t)`` as ``backend``'s,
    computed once per (t, history) and shared by every episode on that path (the realised
    human path depends on (scenario, eta, seed, steps) alone, not on the robot).

    backend : the predictor name ('lstm', ...), or a predictor object (the known nominal path's,
    whose horizon is the episode's H: one memo per (path, H)).
    """

    def __init__(self, backend):
        from services.predictor.forecast import make_predictor

        self.backend = make_predictor(backend) if isinstance(backend, str) else backend
        self.memo: dict = {}
        self.hits = 0

    def forecast(self, history, t: int | None = None):
        h = np.asarray(history, dtype=float)
        key = (t, h.shape, h.tobytes())
        fc = self.memo.get(key)
        if fc is None:
            fc = self.memo[key] = self.backend.forecast(h, t)
        else:
            self.hits += 1
        return fc


def path_key(spec: dict) -> tuple:
    """What decides an episode's human path and forecasts: (scenario, predictor, eta, seed, steps).
    Episodes with equal keys share one :class:`ForecastMemo` (:func:`run_bundle`)."""
    return (spec["scenario"], spec["predictor"], float(spec["eta"]), int(spec["seed"]), int(spec["steps"]))


def single_thread() -> None:
    """One BLAS / torch thread in this process (an experiment worker runs one episode per core).

    The BLAS numpy has already loaded is limited in place (threadpoolctl): its thread count is
    read from the environment only when it loads, and this module imports numpy. It matters for
    the results, not only the speed: OpenBLAS's threaded float32 GEMM rounds the CVAE decoder's
    100 rows differently from its one-thread GEMM (services/runtime/affinity.py), and the grid's
    Dask workers, ``darc`` and the services all compute with one thread. Each call limits every
    pool loaded by then (about 1 ms), so a BLAS loaded after an earlier call is caught too."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # processes started from this one
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)  # not a context: the limit stays for the process's life
    try:
        import torch

        if torch.get_num_threads() != 1:
            torch.set_num_threads(1)
    except Exception:  # torch absent or already parallel-initialised: results do not depend on it
        pass


#: Methods that plan exactly as another one whenever the planner's alpha is zero (drift 'mean').
HU_TWINS = {"NPO-NHU": "NPO-HU"}


def twin_spec(spec: dict) -> dict:
    """The spec whose episode is this one's, step for step: ``spec`` itself, except NPO-NHU
    under drift 'mean' (the P experiments), which is NPO-HU's.

    There the planner's alpha is zero with human uncertainty as without, the candidate set is
    theta0 alone, and Sigma enters J* only, which a set of one does not compare: u*(k) of
    Theorem 1, the QP's minimiser (its variance term is a constant) and the transition do not
    depend on Sigma. The two are one controller (the report has shown identical episodes; a
    test runs both)."""
    twin = HU_TWINS.get(spec["method"])
    return spec if twin is None or spec["drift"] != "mean" else {**spec, "method": twin}


def _memo(memos: dict, spec: dict) -> ForecastMemo:
    """The bundle's forecast memo of spec's human path: the LSTM's per path, the nominal path's
    per (path, H), built from the path the episode's Simulation realises (the same arrays)."""
    if spec["predictor"] != "nominal":
        key = path_key(spec)
        return memos.get(key) or memos.setdefault(key, ForecastMemo(spec["predictor"]))
    key = (path_key(spec), int(spec["H"]))
    if key not in memos:
        from services.predictor.forecast import make_predictor
        from services.simulator.episode import Simulation

        nominal = Simulation(episode_config(spec).simulation(), _model()).nominal
        memos[key] = ForecastMemo(make_predictor("nominal", nominal=nominal, horizon=int(spec["H"])))
    return memos[key]


def run_bundle(specs: list[dict]) -> list[dict]:
    """:func:`run_local` of each spec, in order, one forecast memo per human path (:func:`path_key`).

    The unit of work of the experiment grid: a Dask task (experiments/table3/run.py) runs one
    bundle of the episodes that share a human path, so the LSTM (and the nominal path's window)
    runs once per step of that path instead of once per episode. An episode whose
    :func:`twin_spec` (with the same traces kept) has run in the bundle is not run again: its
    result is a copy of the twin's, its timings (``wall_s``, ``plan_mean_ms``) included. Results
    are exactly those of separate :func:`run_local` calls but for those timings.
    """
    single_thread()
    memos: dict = {}
    done: dict = {}
    out = []
    for spec in specs:
        key = (json.dumps(twin_spec(spec), sort_keys=True), keeps_costs(spec), keeps_paths(spec))
        if key in done:
            out.append(copy.deepcopy(done[key]))
            continue
        out.append(run_local(spec, forecasts=_memo(memos, spec)))
        done[key] = out[-1]
    return out


def _switches(dtheta: np.ndarray) -> int:
    """Pose transitions started: runs of consecutive steps whose chosen theta_bar* differs from
    theta0 (dtheta (T, 8) != 0); a transition spread over several steps counts once."""
    moving = np.any(np.abs(dtheta) > 0, axis=1)
    starts = moving.copy()
    starts[1:] &= ~moving[:-1]
    return int(np.sum(starts))


def _r(x, nd=6):
    return [round(float(v), nd) for v in np.asarray(x).ravel()]


def run_local(spec: dict, traces: bool | None = None, forecasts: ForecastMemo | None = None) -> dict:
    """Run ``spec`` in this process. Returns totals, the three terms of eq. (20) and timings.

    terms : ``tracking = sum e'Qe``, ``control = sum u'Ru`` (u as applied, i.e. after the plant's
    clipping, which is what eq. (20) charges in :class:`~services.simulator.episode.Simulation`),
    ``pose = sum kappa |theta_bar* - theta|^2`` (checked: ``pose_check_abs``). ``control_tracking_only = sum |u*(0)|^2_R``
    (the planned tracking part alone, unclipped) and ``control_pose_only = sum |u_bar|^2_R``;
    ``total_alt = tracking + control_tracking_only + pose`` is eq. (20) read with u(t) = u*(0).
    ``forecasts``: a :class:`ForecastMemo` of this spec's human path and predictor (None: the
    episode builds its own predictor; same result).
    """
    from services.inprocess import run_episode

    cfg = episode_config(spec)
    pc = cfg.planner
    planner = _planner(pc)
    t0 = time.perf_counter()
    res = run_episode(cfg, model=_model(), planner=planner, predictor=forecasts)
    wall = time.perf_counter() - t0
    w = pc.weights()
    tracking = float(np.einsum("ti,ij,tj->", res.e, w.Q, res.e))
    control = float(np.einsum("ti,ij,tj->", res.u, w.R, res.u))
    pose = float(res.total_cost - tracking - control)
    u0 = np.asarray(planner.u0)
    ubar = np.asarray(planner.ubar)
    pose_check = float(pc.kappa * np.sum(np.asarray(planner.dtheta) ** 2))
    c_u0 = float(np.einsum("ti,ij,tj->", u0, w.R, u0))
    ub9 = np.hstack([np.zeros((len(ubar), 1)), ubar])
    c_ubar = float(np.einsum("ti,ij,tj->", ub9, w.R, ub9))
    out = {
        "total_cost": float(res.total_cost),
        "tracking_error": float(res.tracking_error),
        "tracking": tracking, "control": control, "pose": pose,
        "control_tracking_only": c_u0, "control_pose_only": c_ubar,
        "total_alt": tracking + c_u0 + pose,
        "pose_check_abs": abs(pose - pose_check),
        "pose_changes": int(np.sum(np.any(np.abs(ubar) > 0, axis=1))),
        "pose_switches": _switches(np.asarray(planner.dtheta)),
        "saturated": int(res.saturated), "exceeded": int(res.exceeded),
        "plan_mean_ms": float(np.mean(res.timings) * 1e3),
        "wall_s": wall,
    }
    if traces is None:
        traces = keeps_costs(spec)
    if traces:
        out["cost_steps"] = _r(res.cost, 5)
        if keeps_paths(spec):
            out["ee_xyz"] = [_r(res.ee[:, i], 5) for i in range(3)]
            out["r_xyz"] = [_r(res.r[:, i], 5) for i in range(3)]
    return out


# ---------------------------------------------------------------------------- services
def run_services(spec: dict, timeout: float = 0.0) -> dict:
    """Run ``spec`` through the services: ``darc up`` (sampler, predictor, planner, simulator as
    processes over Zenoh on loopback, lockstep clock, kinematic plant as in process), one
    episode. Returns the simulator's totals (no per-term split: the episode report carries only
    C_total and the tracking error). Must run on a process's main thread (signal handlers)."""
    from services.launcher import free_base_port, run, up_namespace

    check_spec(spec)
    steps = int(spec["steps"])
    a = up_namespace(scenario=spec["scenario"], method=spec["method"], variant=spec["variant"], steps=steps, seed=int(spec["seed"]),
                     eta=float(spec["eta"]), horizon=int(spec["H"]), q=float(spec["q"]), backend=spec["predictor"],
                     generator=spec["generator"], drift=spec["drift"], clock="lockstep", plant="kinematic",
                     base_port=free_base_port(), json=True, timeout=timeout or (120.0 + steps * 0.5))
    buf = io.StringIO()
    t0 = time.perf_counter()
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with contextlib.redirect_stdout(buf):
            code = run(a)
    finally:  # the launcher installs its own handlers; give the caller's back
        for sig, h in old.items():
            signal.signal(sig, h)
    if code != 0:
        raise RuntimeError(f"darc up exited {code} for {json.dumps(spec)}")
    rep = json.loads(buf.getvalue())
    if rep.get("missed_steps") or rep.get("degraded_steps"):
        raise RuntimeError(f"services episode missed {rep.get('missed_steps')} / degraded {rep.get('degraded_steps')} steps")
    return {"total_cost": float(rep["total_cost"]), "tracking_error": float(rep["tracking_error_m"]),
            "saturated": int(rep["saturated_steps"]), "wall_s": time.perf_counter() - t0, "pid": os.getpid()}
