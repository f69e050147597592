"""Candidate draws off the control path (no Zenoh here).

A step's candidate set is a function of (theta0, episode seed, step) alone
(:meth:`~services.planner.core.Planner.candidate_set`). Once the command of step k is out, the
configuration of step k+1 is known in advance whenever the plant follows the command: it is
:meth:`~services.domain.robot.FetchModel.integrate` of theta0(k) and u(k), the function the
plant itself steps with. :class:`CandidatePrefetch` starts that draw right after the command
and, when state k+1 arrives, uses it only if the state's theta0 equals the predicted one
exactly; otherwise (saturation, a missed command, a real robot) it draws for the actual
theta0. Either way the plan of step k uses the set that a draw at state time would give, so
seeded runs stay bit-for-bit reproducible; speculation only moves the sampler's work into the
idle part of the control period.
"""

from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from services.domain.robot import FetchModel


class CandidatePrefetch:
    """planner : a :class:`~services.planner.core.Planner` (its ``wants_candidates`` and
    ``candidate_set``). model : the robot (for ``integrate``). dt : the plant's step (s).
    speculate : predict step k+1's configuration after step k's command (off: draw at state
    time only). workers : draw threads (2: a miss never queues behind a speculative draw).
    tolerance : largest max-abs difference (rad) between a state's theta0 and the predicted one
    at which the speculative set is still used (0: exact match only, the reproducible default;
    realtime on a plant that does not follow commands exactly, e.g. the physics plant's servo
    lag of ~2e-3 rad per step, may accept a set drawn for a configuration that close; its
    candidates then sit up to J*tolerance off f(theta0), and the darc variant's transition
    refines each pose step onto f(theta0)). draw_on_miss : on a miss, draw for the actual
    theta0 (lockstep); off (realtime), a miss plans without a draw, so the sampler is never on
    the control path."""

    def __init__(self, planner, model: FetchModel, dt: float, speculate: bool = True, workers: int = 2,
                 tolerance: float = 0.0, draw_on_miss: bool = True):
        self.planner, self.model, self.dt, self.enabled = planner, model, dt, speculate
        self.tolerance, self.draw_on_miss = tolerance, draw_on_miss
        self._ex = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="planner-candidates")
        self._lock = threading.Lock()
        self._spec: tuple[int, np.ndarray, Future] | None = None
        self.hits = 0
        self.misses = 0

    def for_state(self, k: int, theta0: np.ndarray) -> Future | None:
        """The future of step k's candidate set for ``theta0`` (8,), or None when step k plans
        without a candidate draw (NPO methods, pPO off-steps); a future of None on a miss
        without ``draw_on_miss``."""
        with self._lock:
            spec, self._spec = self._spec, None
        if not self.planner.wants_candidates(k):
            return None
        if spec is not None and spec[0] == k and self._close(spec[1], theta0):
            self.hits += 1
            return spec[2]
        if spec is not None:
            self.misses += 1
        if not self.draw_on_miss:
            fut: Future = Future()
            fut.set_result(None)  # a miss without a draw: the step plans without candidates
            return fut
        return self._ex.submit(self.planner.candidate_set, theta0.copy(), k)

    def _close(self, predicted: np.ndarray, theta0: np.ndarray) -> bool:
        if self.tolerance == 0.0:
            return bool(np.array_equal(predicted, theta0))
        return bool(np.max(np.abs(predicted - theta0)) <= self.tolerance)

    def after_command(self, k: int, theta0: np.ndarray, u: np.ndarray) -> None:
        """Step k's command ``u`` (9,) is out: start step k+1's draw for the predicted theta0."""
        if not self.enabled or not self.planner.wants_candidates(k + 1):
            return
        theta_next, _ = self.model.integrate(theta0, u, self.dt)
        fut = self._ex.submit(self.planner.candidate_set, theta_next, k + 1)
        with self._lock:
            self._spec = (k + 1, theta_next, fut)

    def stats(self) -> dict:
        """{'hits', 'misses'} of speculative draws so far."""
        return {"hits": self.hits, "misses": self.misses}

    def close(self) -> None:
        self._ex.shutdown(wait=False, cancel_futures=True)
