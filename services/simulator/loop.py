"""The simulator's episode loop as an object (no Zenoh here): which command is applied at each
step, the deadman, missed steps, state -> command latency and the episode summary.

One step k of :class:`EpisodeLoop`, as the service drives it::

    obs = loop.observe()        # state k, human r(k); records when state k was published
    ...publish obs...
    loop.wait_answer(stopping)  # lockstep only: until the command answering k is in (or timeout)
    loop.advance()              # decide what is applied at step k and apply it

and, from any thread, ``loop.receive(cmd)`` for every command that arrives. Clocks:

- ``lockstep``: step k applies the command answering step k; when none came within
  ``cmd_timeout`` it applies zero velocity, counted missed.
- ``realtime``: each tick applies the newest command if it is fresh by step and by time: it
  answers the current state k or the one before it (k - 1, one period older; ``FRESH_STEPS``)
  and arrived within 2 periods; otherwise zero velocity (deadman). A step whose own answer had
  not arrived by its tick is counted missed, whatever was applied. When step k's own answer
  arrives before the tick, the service applies it then (:meth:`EpisodeLoop.wait_answer` until
  the tick: the same command, held over the same period), so the plant's integration of the
  period is done when the tick comes and state k + 1 goes out on it. After a partition the newest
  command answers a state seconds old: the robot stays stopped until a command answering a
  current state arrives, and the old ones that the link delivers late are rejected ``stale``.

A command is acted on only if it answers a state already published and its time is not after
the newest state's, at most ``window`` steps back in lockstep and ``FRESH_STEPS`` in realtime
(:meth:`EpisodeLoop.check`); any other raises :class:`~services.domain.errors.Rejected`
(``future``, ``stale``), which the service counts, and changes nothing.

Time comes from ``now`` (default ``time.monotonic``), so a test drives the loop with exact
times and no sleeping.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable, NamedTuple

import numpy as np

from services.domain.errors import DarcValueError, Rejected
from services.domain.robot import NU
from services.domain.steps import STEP_WINDOW
from services.simulator.episode import Simulation
from services.simulator.plant import RobotState

log = logging.getLogger(__name__)

CLOCKS = ("lockstep", "realtime")
DEADMAN_PERIODS = 2
"""Realtime: a command received longer ago than this many periods is not applied."""
FRESH_STEPS = 1
"""Realtime: a command answering a state more than this many steps before the current one is
stale (not applied; rejected on arrival). 1: the current state's step or the one before it."""


MAX_MISSED = 0.5
"""Default bound on missed steps, as a fraction of the episode's steps: a finished episode that
missed more (ran more than half of its steps without a command for them) has failed; the
simulator and ``darc up`` say so and exit 3. Realtime counts every late answer as missed, so a
loaded machine or a fault test misses some steps and still succeeds; 0 allows none."""


LATE_LISTED = 50
"""How many missed realtime steps the simulator names in its log at the episode's end."""


def missed_failure(summary: dict, max_missed: float = MAX_MISSED) -> str:
    """'' when the episode ``summary`` (steps, missed, done) stays within the bound
    ``max_missed`` (a fraction of its steps) or was stopped before its end, else the one-line
    reason it failed."""
    if not summary.get("done", True):
        return ""
    steps, missed = int(summary.get("steps", 0)), int(summary.get("missed", 0))
    bound = max_missed * steps
    if missed <= bound:
        return ""
    return (f"episode failed: {missed} of {steps} steps missed, expected at most {bound:g} "
            f"(max_missed = {max_missed:g} of the steps)")


class Observation(NamedTuple):
    """What the simulator publishes at step k: the robot state, the human pose r(k) (6,) and
    cost : (3,) the tracking, control and pose terms of eq. (20) of step k-1 (None at k = 0)."""

    step: int
    t: float
    state: RobotState
    human: np.ndarray
    cost: np.ndarray | None


class EpisodeLoop:
    """Drive one :class:`Simulation` from commands that arrive asynchronously.

    Parameters
    ----------
    sim : the simulated world (its ``cfg.steps`` and ``cfg.dt``).
    clock : 'lockstep' or 'realtime'.
    period : realtime tick (s); the deadman fires after ``DEADMAN_PERIODS * period``.
    cmd_timeout : lockstep wait for the command answering a step (s).
    now : monotonic clock (s) for arrival and publish times.
    window : W, steps: a command is acted on only if it answers one of the last W + 1 published
        states and its time is not after the newest one's (:meth:`check`).

    A command is a dict as decoded by ``proto`` (kind ``command``): ``step``, ``u`` (9,),
    ``theta_bar`` (8,), ``method``, optional ``degraded``, ...
    """

    def __init__(self, sim: Simulation, clock: str = "lockstep", period: float = 0.1, cmd_timeout: float = 10.0,
                 now: Callable[[], float] = time.monotonic, window: int = STEP_WINDOW):
        if isinstance(window, bool) or not isinstance(window, int) or window < 0:
            raise DarcValueError(f"window: expected an integer number of steps >= 0 but found {window!r}")
        self.window = window
        if clock not in CLOCKS:
            raise DarcValueError(f"clock: expected one of {list(CLOCKS)} but found {clock!r}")
        if not period > 0:
            raise DarcValueError(f"period: expected > 0 s but found {period}")
        self.sim, self.clock, self.period, self.cmd_timeout, self._now = sim, clock, period, cmd_timeout, now
        self._cv = threading.Condition()
        self.latest: dict | None = None  # newest command by step
        self.latest_recv = 0.0
        self.received: dict[int, float] = {}  # step -> first arrival of a command answering it
        self.published: dict[int, float] = {}  # step -> when its state was observed for publishing
        self.late = 0  # realtime: steps whose answer had not arrived by their tick
        self.late_at: list[int] = []  # realtime: the first LATE_LISTED of those steps
        self.degraded = 0
        self.method: str | None = None
        self.commanded = np.full((sim.cfg.steps, NU), np.nan)  # (T, 9) the command each step was given
        self.answered = np.full(sim.cfg.steps, -1, dtype=np.int64)  # (T,) the state step that command answered; -1 none
        self._reason = ""

    @property
    def done(self) -> bool:
        return self.sim.done

    # ------------------------------------------------------------------ inputs
    def receive(self, cmd: dict, t: float | None = None) -> None:
        """A command arrived at ``t`` (default now). Thread-safe. Raises
        :class:`~services.domain.errors.Rejected` for a command outside the step window
        (:meth:`check`): it is not stored and changes nothing."""
        t = self._now() if t is None else t
        self.check(cmd)
        with self._cv:
            if self.latest is None or cmd["step"] >= self.latest["step"]:
                self.latest, self.latest_recv = cmd, t
            self.received.setdefault(cmd["step"], t)
            self._cv.notify_all()

    def check(self, cmd: dict) -> None:
        """Raise :class:`~services.domain.errors.Rejected` unless ``cmd`` answers a published
        state of the window: step s in [k - B, k] (k the current step; B = W ``window`` in
        lockstep, ``FRESH_STEPS`` in realtime) and time t <= k dt (the time of state k); in
        realtime also t >= (k - B) dt. Above it is ``future``, below ``stale``."""
        k, s, dt = self.sim.t, cmd["step"], self.sim.cfg.dt
        t_max = k * dt + 1e-9
        if s > k or cmd["t"] > t_max:
            raise Rejected("future", f"command {s}: expected step <= {k} and t <= {k * dt:.3f} s (the state published "
                                     f"last) but found step {s}, t = {cmd['t']:.3f} s")
        if self.clock == "realtime":
            lo = k - FRESH_STEPS
            if s < lo or cmd["t"] < lo * dt - 1e-9:
                raise Rejected("stale", f"command {s}: expected step >= {lo} and t >= {lo * dt:.3f} s (realtime: the "
                                        f"current state {k} or the one before) but found step {s}, t = {cmd['t']:.3f} s")
        elif s < k - self.window:
            raise Rejected("stale", f"command {s}: expected step >= {k - self.window} (current step {k} - W = "
                                    f"{self.window}) but found step {s}")

    def observe(self) -> Observation:
        """Step k's observation; before the end it also records k's publish time (call it right
        before publishing). After the last step it gives the end state T (nothing recorded)."""
        k = self.sim.t
        st, r = self.sim.observe()
        if not self.done:
            self.published[k] = self._now()
        cost = self.sim.terms[k - 1].copy() if k > 0 else None
        return Observation(k, k * self.sim.cfg.dt, st, r, cost)

    def _answered(self, step: int) -> bool:
        return self.latest is not None and self.latest["step"] == step

    def wait_answer(self, stopping: Callable[[], bool] = lambda: False, resend: Callable[[], None] | None = None,
                    resend_after: float = 1.0, until: float | None = None) -> bool:
        """Block until the command answering the current step is in (True), or ``cmd_timeout``
        passes (``until``: that time on ``now``'s clock instead) or ``stopping()`` (False).
        ``resend()`` is called each time ``resend_after`` seconds pass without the answer (outside
        the lock): a peer whose subscription was not yet in place when the step was published
        gets it again. Lockstep waits so for every step; realtime waits until the next tick, and
        with True step k can be applied at once: it is the command the tick would apply."""
        k = self.sim.t
        end = self._now() + self.cmd_timeout if until is None else until
        again = self._now() + resend_after
        while True:
            with self._cv:
                while not self._answered(k):
                    now = self._now()
                    if now >= end or stopping():
                        return False
                    if resend is not None and now >= again:
                        break
                    self._cv.wait(min(end - now, again - now if resend is not None else 0.1, 0.1))
                else:
                    return True
            resend()
            again = self._now() + resend_after

    # ------------------------------------------------------------------ the step
    def decide(self) -> dict | None:
        """The command to apply at the current step now, or None for zero velocity (lockstep:
        no answer to this step; realtime: the newest command answers a state before k - 1
        (stale), or nothing was received within 2 periods (the deadman))."""
        return self._decide()[0]

    def _decide(self) -> tuple[dict | None, str]:
        """(command or None, why None)."""
        k = self.sim.t
        with self._cv:
            if self.clock == "lockstep":
                if self._answered(k):
                    return self.latest, ""
                return None, f"no command for step {k} within {self.cmd_timeout} s: zero velocity"
            if self.latest is None or self._now() - self.latest_recv > DEADMAN_PERIODS * self.period:
                return None, f"deadman: no command within {DEADMAN_PERIODS} periods: zero velocity"
            if self.latest["step"] < k - FRESH_STEPS:
                return None, (f"stale: the newest command answers step {self.latest['step']}, expected >= "
                              f"{k - FRESH_STEPS}: zero velocity")
            return self.latest, ""

    def advance(self) -> dict | None:
        """Decide and apply step k (see :meth:`decide`); return the command applied (None: zero
        velocity). Realtime: the step counts missed when its own answer has not arrived. Raises
        RuntimeError after the last step."""
        if self.done:
            raise RuntimeError(f"episode over: {self.sim.cfg.steps} steps already run")
        k, (cmd, why) = self.sim.t, self._decide()
        if self.clock == "realtime":
            with self._cv:
                if k not in self.received:
                    self.late += 1
                    if len(self.late_at) < LATE_LISTED:
                        self.late_at.append(k)
        if cmd is None:
            self._reason = why
            if self.clock == "lockstep":
                log.warning("%s", self._reason)
            self.sim.apply(None, None)
            return None
        self._reason = ""
        self.method = cmd["method"]
        self.degraded += int(bool(cmd.get("degraded", False)))
        self.commanded[k] = cmd["u"]
        self.answered[k] = cmd["step"]
        self.sim.apply(cmd["u"], cmd["theta_bar"])
        return cmd

    def status(self) -> str:
        """The degraded reason for the service's health: why the last step ran at zero
        velocity ("" when it applied a command)."""
        return self._reason

    # ------------------------------------------------------------------ the report
    def latencies_ms(self) -> np.ndarray:
        """(n,) state published -> first command answering it received (ms), steps in order."""
        with self._cv:
            return np.array([self.received[k] - t for k, t in sorted(self.published.items())
                             if k in self.received]) * 1e3

    def describe_late(self) -> str:
        """The missed realtime steps named in :attr:`late_at`, each with its state -> command
        time in ms, or 'never' when no command answered it, e.g. ``'4 (12.1 ms), 5 (never)'``."""
        return ", ".join(f"{int(k)} ({ms:.1f} ms)" if ms >= 0 else f"{int(k)} (never)" for k, _, ms in self.late_rows())

    def late_rows(self) -> np.ndarray:
        """(L, 3) the missed realtime steps of :attr:`late_at`: [step, published (s, ``now``'s
        clock; -1 if never published), state -> command ms or -1 when no command answered it]."""
        with self._cv:
            rows = [(k, self.published.get(k, -1.0),
                     (self.received[k] - self.published[k]) * 1e3 if k in self.received and k in self.published else -1.0)
                    for k in self.late_at]
        return np.array(rows, dtype=float).reshape(-1, 3)

    def summary(self) -> dict:
        """The ``episode`` report: scenario, seed, steps, total_cost, tracking_error,
        saturated_steps, missed, degraded_steps, done; method, latency_p50_ms /
        latency_p99_ms when known; ``late`` (:meth:`late_rows`) when a realtime step was missed."""
        sim = self.sim
        out = {"scenario": sim.cfg.scenario, "seed": sim.cfg.seed, "steps": sim.t, "total_cost": sim.total_cost(),
               "tracking_error": sim.tracking_error(), "saturated_steps": sim.saturated,
               "missed": self.late if self.clock == "realtime" else sim.missed,
               "degraded_steps": self.degraded, "done": sim.done}
        if self.method:
            out["method"] = self.method
        if self.late_at:
            out["late"] = self.late_rows()
        lat = self.latencies_ms()
        if len(lat):
            out["latency_p50_ms"] = float(np.median(lat))
            out["latency_p99_ms"] = float(np.percentile(lat, 99))
        return out
