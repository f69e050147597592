"""The planner's control step without the network: reference windows and their fallbacks,
the inputs they come from, the sources' health and :class:`ControlStep`, one robot state ->
one command. The service (``services/planner/service.py``) only wires it to Zenoh."""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from typing import TYPE_CHECKING, Callable, NamedTuple

import numpy as np

from services.domain.candidates import LATE_CANDIDATES, CandidateSet
from services.domain.errors import DarcValueError, Rejected
from services.domain.robot import NPOSE, wrap_angle
from services.domain.steps import NEW_EPISODE_GAP, STEP_WINDOW, EpisodeClock

if TYPE_CHECKING:
    from services.planner.core import Planner
    from services.planner.prefetch import CandidatePrefetch

log = logging.getLogger(__name__)


def window_from_poses(observed: np.ndarray, poses: np.ndarray, H: int) -> np.ndarray:
    """[r(k), r(k+1..k+H)] : (H+1, 6) from the observed pose (6,) and forecast poses (n, 6);
    past the last forecast pose the last pose is held. Copies only (every step builds one)."""
    observed, poses = np.asarray(observed), np.asarray(poses)
    n = min(H, len(poses))
    out = np.empty((H + 1,) + poses.shape[1:], dtype=np.result_type(observed, poses))
    out[0] = observed
    out[1:n + 1] = poses[:n]
    out[n + 1:] = poses[-1]
    return out


def window_from_forecast(fc: dict, H: int) -> np.ndarray:
    """[r(k), r(k+1..k+H)] from a forecast message (see :func:`window_from_poses`)."""
    return window_from_poses(fc["observed"], fc["poses"], H)


def window_shifted(fc: dict, k: int, H: int, observed: np.ndarray | None = None) -> np.ndarray:
    """[r(k), r(k+1..k+H)] : (H+1, 6) of state k from the forecast of an earlier step k_f <= k
    (``fc``: observed r(k_f) (6,), poses r~(k_f+1..k_f+n) (n, 6)): the first d = k - k_f
    predictions are dropped, and past the last one the tail goes on at the constant velocity of
    the last two (the rule :func:`window_constant_velocity` applies to observed poses). r(k) is
    ``observed`` (the human pose of step k, when the planner has it), else the forecast's own
    r~(k); with ``observed`` the predictions are moved by r(k) - r~(k) (angles wrapped), so the
    window starts where the human is, as a forecast anchored at r(k) would (for the nominal
    backend, whose forecasts are r(k_f) + r~(k_f + j) - r~(k_f), that is the forecast of step k
    itself). d = 0 with n >= H is :func:`window_from_forecast`'s window. Raises
    :class:`~services.domain.errors.DarcValueError` unless 0 <= d < n."""
    poses = np.asarray(fc["poses"], dtype=float)
    n, d = len(poses), k - fc["step"]
    if not 0 <= d < n:
        raise DarcValueError(f"forecast of step {fc['step']}: expected 0 <= k - k_f < {n} (its {n} poses) for state "
                             f"{k} but found k - k_f = {d}")
    path = np.vstack([np.asarray(fc["observed"], dtype=float)[None], poses])  # r(k_f .. k_f + n)
    ahead = path[d + 1:]  # r~(k+1 ..), n - d of them
    if len(ahead) < H:
        v = path[-1] - path[-2]
        extra = path[-1][None] + np.arange(1, H - len(ahead) + 1)[:, None] * v[None]
        ahead = np.vstack([ahead, extra])
    if observed is None:
        return np.vstack([path[d][None], ahead[:H]])
    r_k = np.asarray(observed, dtype=float)
    move = r_k - path[d]
    move[3:] = wrap_angle(move[3:])
    return np.vstack([r_k[None], ahead[:H] + move[None]])


def window_constant_velocity(human: list[dict], H: int) -> np.ndarray | None:
    """Fallback window from the last two observed poses (None if fewer than one)."""
    if not human:
        return None
    r = human[-1]["pose"]
    v = (r - human[-2]["pose"]) / max(1, human[-1]["step"] - human[-2]["step"]) if len(human) == 2 else np.zeros(NPOSE)
    return r[None] + np.arange(H + 1)[:, None] * v[None]


FORECAST_POLICIES = ("exact", "newest")
"""How the control step takes its forecast (:class:`ControlStep`): wait for this step's own
(lockstep), or the newest that covers it, shifted (realtime)."""


# ---------------------------------------------------------------------------- inputs
class Inputs:
    """The reference inputs: the forecast of each of the last ``keep`` steps and the last two
    observed human poses, each stamped with its arrival time (``clock``, s). Fed by the
    subscription threads (:meth:`on_forecast`, :meth:`on_human`), read by the control step and
    the plan queries. With an ``episode`` clock, the human poses drive it (with the states) and
    an input outside its step window is rejected (:class:`~services.domain.errors.Rejected`,
    ``stale`` or ``future``); a new episode drops the old one's inputs, and the store keeps only
    the inputs inside the window (:meth:`keep_window`), never more than ``keep`` forecasts."""

    def __init__(self, clock: Callable[[], float] = time.monotonic, keep: int = 2 * STEP_WINDOW + 1,
                 episode: EpisodeClock | None = None):
        self.clock, self.keep, self.episode = clock, keep, episode
        self.cv = threading.Condition()
        self._forecasts: dict[int, tuple[float, dict]] = {}  # step -> (arrival, msg), oldest arrival first
        self._human: list[tuple[float, dict]] = []

    def on_forecast(self, msg: dict) -> None:
        """A forecast message (step, observed (6,), poses (n, 6), ...)."""
        k, now = msg["step"], self.clock()
        if self.episode is not None:
            self.episode.check("forecast", k, msg["t"], now)
        with self.cv:
            self._forecasts.pop(k, None)
            self._forecasts[k] = (now, msg)
            while len(self._forecasts) > self.keep:
                del self._forecasts[next(iter(self._forecasts))]
            self.cv.notify_all()

    def on_human(self, msg: dict) -> None:
        """A human_pose message (step, t, pose (6,))."""
        now = self.clock()
        if (self.episode is not None and self.episode.admit("human pose", msg["step"], msg["t"], now)
                and self.episode.episodes > 1):  # the first episode keeps what came before it (its own forecasts)
            self.drop_before(self.episode.started)
        with self.cv:
            self._human = (self._human + [(now, msg)])[-2:]
            self.cv.notify_all()

    def latest_forecast(self) -> dict | None:
        """The forecast received last among those kept (the plan queries' default reference)."""
        with self.cv:
            return next(reversed(self._forecasts.values()))[1] if self._forecasts else None

    def human_poses(self) -> list[dict]:
        """The last (up to) two human_pose messages, oldest first."""
        with self.cv:
            return [m for _, m in self._human]

    def wait_newest_forecast(self, step: int, timeout: float, stopping: Callable[[], bool] = lambda: False,
                             alive: threading.Event | None = None) -> dict | None:
        """The newest forecast of a step k_f <= ``step`` that still covers it (step - k_f < n,
        n its poses): the forecast of ``step`` itself, or an earlier one as soon as the human
        pose of ``step`` is in too (to anchor the shifted window on it; it comes straight from
        the simulator, with the state). Waits for that at most ``timeout`` s (or while
        ``stopping()`` is false and ``alive`` set), then gives the newest usable one, or None."""
        end = time.monotonic() + timeout
        with self.cv:
            while True:
                fc = self._usable(step)
                if fc is not None and (fc["step"] == step or any(m["step"] == step for _, m in self._human)):
                    return fc
                left = end - time.monotonic()
                if left <= 0 or stopping() or (alive is not None and not alive.is_set()):
                    return fc
                self.cv.wait(min(left, 0.05))

    def _usable(self, step: int) -> dict | None:
        best = None
        for k, (_, msg) in self._forecasts.items():
            if k <= step and step - k < len(msg["poses"]) and (best is None or k > best["step"]):
                best = msg
        return best

    def wait_forecast(self, step: int, timeout: float, stopping: Callable[[], bool] = lambda: False,
                      alive: threading.Event | None = None) -> dict | None:
        """The forecast of ``step``; None after ``timeout`` s (monotonic clock), when
        ``stopping()``, or at once while ``alive`` (the predictor's liveliness) is cleared."""
        end = time.monotonic() + timeout
        with self.cv:
            while step not in self._forecasts:
                left = end - time.monotonic()
                if left <= 0 or stopping() or (alive is not None and not alive.is_set()):
                    return None
                self.cv.wait(min(left, 0.05))
            return self._forecasts[step][1]

    def drop_before(self, t: float) -> None:
        """Forget every input received before ``t`` (``clock`` time): a previous episode's."""
        with self.cv:
            self._forecasts = {k: v for k, v in self._forecasts.items() if v[0] >= t}
            self._human = [h for h in self._human if h[0] >= t]

    def keep_window(self, in_window: Callable[[int], bool]) -> None:
        """Forget every input whose step is not ``in_window(step)`` (the episode clock moved)."""
        with self.cv:
            self._forecasts = {k: v for k, v in self._forecasts.items() if in_window(k)}
            self._human = [h for h in self._human if in_window(h[1]["step"])]


# ---------------------------------------------------------------------------- health
_EFFECT = {"predictor": ("constant-velocity reference", "planning on forecasts again"),
           "sampler": ("planning without pose optimisation", "pose optimisation resumed")}


class SourceHealth:
    """Why the planner is degraded, by source ('predictor', 'sampler'). A failed use of a
    source (control step, speculative draw or plan query) sets its reason; the next use that
    works clears it. Thread-safe."""

    def __init__(self):
        self._lock = threading.Lock()
        self._why: dict[str, str] = {}

    def report(self, source: str, error: str = "") -> None:
        """One use of ``source``: failed with ``error``, or worked (``error`` empty)."""
        if source not in _EFFECT:
            raise DarcValueError(f"source: expected one of {sorted(_EFFECT)} but found {source!r}")
        with self._lock:
            was = source in self._why
            if error:
                self._why[source] = error
            else:
                self._why.pop(source, None)
        if error and not was:
            log.warning("%s unavailable, %s: %s", source, _EFFECT[source][0], error)
        elif was and not error:
            log.info("%s back: %s", source, _EFFECT[source][1])

    def failing(self, source: str) -> bool:
        with self._lock:
            return source in self._why

    def reasons(self) -> dict[str, str]:
        """{source: reason} of the sources failing now (empty when ok)."""
        with self._lock:
            return dict(self._why)

    def status(self) -> str:
        """'' when ok, else 'source: reason' for each failing source, joined by '; '."""
        return "; ".join(f"{s}: {why}" for s, why in sorted(self.reasons().items()))


# ---------------------------------------------------------------------------- the step
class StepResult(NamedTuple):
    """One state's outcome. command : the command message fields (step, t, u (9,),
    theta_bar (8,), J_star, method, degraded, note, timings[, candidates (N, 8),
    J_candidates (N,), u_seq (H, 9)]) or None. reasons : {source: why} that degraded this step. notes : the
    parts of the command's ``note``. timings : ms per stage. reject : (reason, message) for the
    shell to count when there is no command, else None. theta0 : (8,) the state's
    configuration [phi, q2..q8]."""

    command: dict | None
    reasons: dict
    notes: list
    timings: dict
    reject: tuple | None
    theta0: np.ndarray


def theta0_of(state: dict) -> np.ndarray:
    """theta0 : (8,) = [phi, q2..q8] of a robot_state message (base (3,) = [x, y, phi], arm (7,))."""
    return np.concatenate([[state["base"][2]], state["arm"]])


def _done(value) -> Future:
    fut: Future = Future()
    fut.set_result(value)
    return fut


class ControlStep:
    """The planner's control step, Algorithm 1 around its inputs; no network.

    For each robot_state (:meth:`step`): reject it if outside the step window, draw its
    candidates (``prefetch`` or the planner's generator), take the forecast (``forecast``
    policy, below), build the window ``[r(k), forecast(k+1..k+H)]`` (constant-velocity
    extrapolation of the last two human poses without a forecast), plan, and build the command;
    after it is published, start the speculative draw of the next step. The sources' health
    (:attr:`health`) is what the service's health reports (:meth:`status`).

    ``forecast``: ``exact`` (lockstep; deterministic) waits up to ``forecast_timeout`` s for the
    forecast of step k itself; ``newest`` (realtime) plans at once on the newest forecast of a
    step k_f <= k that still covers k, shifted to step k (:func:`window_shifted`, with the
    observed r(k) when the human pose of step k is in), and waits up to ``forecast_timeout`` only
    when there is none: one lost sample, or a forecast a moment behind its state, never stalls
    the loop.

    ``candidate_wait`` (s; None: as long as the draw takes, lockstep): how long after the
    state's arrival the step waits for its candidate set. Past it the step plans on the current
    configuration (and a pose transition under way) alone, with :data:`LATE_CANDIDATES` in its
    note and :attr:`late` counted: in realtime a slow draw costs one step's pose choice, never
    its deadline (the draw keeps running; the next step's speculative draw starts on time).

    States, forecasts and human poses are taken only inside the step window of the current
    episode step, the newest of the human poses and states taken
    (:class:`~services.domain.steps.EpisodeClock`, ``window`` W steps): a state more than W
    steps ahead, or older than the last one planned, is rejected (``future``, ``stale``) and
    plans nothing; a new episode (the first message, one after ``new_episode_gap`` s without
    any, or a run of consecutive out-of-window steps: the simulator restarted) drops the inputs
    of the old one. :meth:`step` runs on one thread (the
    state subscription's worker); the inputs and the health take any thread.
    """

    def __init__(self, planner: Planner, prefetch: CandidatePrefetch | None = None, *,
                 health: SourceHealth | None = None, forecast_timeout: float = 2.0,
                 publish_candidates: bool = False, predictor_alive: threading.Event | None = None,
                 stopping: Callable[[], bool] = lambda: False, new_episode_gap: float = NEW_EPISODE_GAP,
                 window: int = STEP_WINDOW, clock: Callable[[], float] = time.monotonic, forecast: str = "exact",
                 candidate_wait: float | None = None):
        if forecast not in FORECAST_POLICIES:
            raise DarcValueError(f"forecast: expected one of {list(FORECAST_POLICIES)} but found {forecast!r}")
        self.forecast = forecast
        self.planner, self.prefetch = planner, prefetch
        self.health = health if health is not None else SourceHealth()
        self.episode = EpisodeClock(planner.config.dt, window, new_episode_gap)
        self.inputs = Inputs(clock, 2 * window + 1, self.episode)
        self.forecast_timeout, self.publish_candidates = forecast_timeout, publish_candidates
        self.predictor_alive, self.stopping = predictor_alive, stopping
        self.clock = clock
        self.candidate_wait, self.late = candidate_wait, 0
        self._last: tuple[int, float] | None = None  # (step, clock time) of the last state planned
        self._episode = 0  # the episode _last belongs to

    @property
    def episodes(self) -> int:
        """Episodes started so far (the first state starts one)."""
        return self.episode.episodes

    # the shell's subscriptions, plan queries and health
    def on_forecast(self, msg: dict) -> None:
        self.inputs.on_forecast(msg)

    def on_human(self, msg: dict) -> None:
        self.inputs.on_human(msg)

    def latest_forecast(self) -> dict | None:
        return self.inputs.latest_forecast()

    def status(self) -> str:
        """'' when ok, else why the planner is degraded (see :meth:`SourceHealth.status`)."""
        return self.health.status()

    def step(self, state: dict, publish: Callable[[dict], None] | None = None) -> StepResult:
        """One robot_state message -> :class:`StepResult`; ``publish(command)`` is called
        before the next step's speculative draw starts."""
        refused = self._admit(state)
        if refused is not None:
            return StepResult(None, {}, [], {}, refused, theta0_of(state))
        res = self._gather_and_decide(state)
        if res.command is not None:
            if publish is not None:
                publish(res.command)
            if self.prefetch is not None:
                self.prefetch.after_command(state["step"], res.theta0, res.command["u"])
        return res

    def decide(self, state: dict, forecast: dict | None, human: list[dict], candidates: CandidateSet | None,
               timings: dict | None = None) -> StepResult:
        """The step on given inputs: ``forecast`` of this step, of an earlier one that covers it
        (shifted, :func:`window_shifted`) or None, ``human`` the last
        (up to two) human_pose messages, ``candidates`` this step's draw or None (the planner
        draws if it wants one). ``timings`` (ms) are appended to the planner's."""
        k, theta0 = state["step"], theta0_of(state)
        win, notes, reasons = self._window(k, forecast, human)
        if win is None:
            return StepResult(None, reasons, notes, dict(timings or {}),
                              ("no_reference", f"state {k}: no forecast and no human pose yet; no command"), theta0)
        self.planner.step = k
        res = self.planner.plan(theta0, state["base"][:2], win, pregenerated=candidates)
        if res.fallback and self.health.failing("sampler"):
            notes.append(res.note)
            reasons["sampler"] = res.note
        elif res.fallback and res.note.startswith(LATE_CANDIDATES):  # slow, not failing: not degraded
            notes.append(res.note)
        ms = {name: v * 1e3 for name, v in res.timings.items()} | (timings or {})
        cmd = {"step": k, "t": state["t"], "u": res.u, "theta_bar": res.theta_bar,
               "J_star": float(res.J_star[res.index]), "method": self.planner.config.method,
               "degraded": bool(reasons), "note": "; ".join(notes), "timings": ms}
        if self.publish_candidates:
            cmd["candidates"], cmd["J_candidates"], cmd["u_seq"] = res.candidates, res.J_star, res.u_seq
        return StepResult(cmd, reasons, notes, ms, None, theta0)

    # ------------------------------------------------------------------ parts of a step
    def _admit(self, state: dict) -> tuple[str, str] | None:
        """None if ``state`` is to be planned, else (reason, message): outside the window, or
        older than the last state planned (``stale``)."""
        k, now, ep = state["step"], self.clock(), self.episode
        anchor = ep.latest()
        # back to the last state planned: the human poses may have moved the episode step on
        behind = ep.window if self._last is None or anchor is None else min(ep.window, max(0, anchor - self._last[0]))
        try:
            ep.admit("state", k, state["t"], now, behind=behind)
        except Rejected as exc:
            return exc.reason, str(exc)
        if ep.episodes != self._episode:  # begun by this state or by a human pose
            if self._episode:
                log.info("state %d: new episode (%d so far)", k, ep.episodes)
                self.inputs.drop_before(ep.started)  # the inputs before the first one are kept (window permitting)
            self.planner.reset()  # no pose transition carried over from the last episode
            self._episode, self._last = ep.episodes, None
        if self._last is not None and k < self._last[0]:
            return "stale", (f"state {k}: expected step >= {self._last[0]} (the last one planned) but found step {k} "
                             f"after {now - self._last[1]:.3f} s")
        self._last = (k, now)
        self.inputs.keep_window(ep.in_window)
        return None

    def _gather_and_decide(self, state: dict) -> StepResult:
        """Candidates drawn while the forecast is on its way, then :meth:`decide`."""
        k, t0 = state["step"], time.perf_counter()
        queue = {"queue": (time.monotonic() - state["_t_recv"]) * 1e3} if "_t_recv" in state else {}
        fut = self._draw(k, theta0_of(state))
        wait = self.inputs.wait_forecast if self.forecast == "exact" else self.inputs.wait_newest_forecast
        fc = wait(k, self.forecast_timeout, self.stopping, self.predictor_alive)
        t1 = time.perf_counter()
        human = self.inputs.human_poses()
        cs = self._candidates(fut, state, t0)
        t2 = time.perf_counter()
        waits = {"wait_forecast": (t1 - t0) * 1e3, "wait_candidates": (t2 - t1) * 1e3, **queue}
        return self.decide(state, fc, human, cs, waits)

    def _candidates(self, fut: Future | None, state: dict, t0: float) -> CandidateSet | None:
        """The step's candidate set from ``fut``, waiting at most ``candidate_wait`` after the
        state's arrival (``_t_recv``, else ``t0``); a late set: the current configuration alone."""
        if fut is None or self.candidate_wait is None:
            return fut.result() if fut is not None else None
        since = time.monotonic() - state["_t_recv"] if "_t_recv" in state else time.perf_counter() - t0
        try:
            cs = fut.result(timeout=max(0.0, self.candidate_wait - since))
            why = "the speculative set missed, no draw in realtime"
        except FutureTimeout:
            cs, why = None, f"not ready {self.candidate_wait * 1e3:.1f} ms after the state"
        if cs is not None:
            return cs
        self.late += 1
        theta0 = theta0_of(state)
        return CandidateSet(theta0[None].copy(), np.zeros(1), True, f"{LATE_CANDIDATES} ({why}): current configuration only")

    def _draw(self, k: int, theta0: np.ndarray) -> Future | None:
        """Step k's candidate draw (None when it has none): from ``prefetch``, or now."""
        if self.prefetch is not None:
            return self.prefetch.for_state(k, theta0)
        return _done(self.planner.candidate_set(theta0, k)) if self.planner.wants_candidates(k) else None

    def _window(self, k: int, forecast: dict | None, human: list[dict]) -> tuple[np.ndarray | None, list, dict]:
        """(window (H+1, 6) or None, notes, degraded reasons) of step k; reports the predictor."""
        H = self.planner.config.H
        if forecast is not None and forecast["step"] == k:
            self.health.report("predictor")
            return window_from_forecast(forecast, H), [], {}
        if forecast is not None:  # the newest forecast, of an earlier step: shifted to step k
            self.health.report("predictor")
            observed = next((h["pose"] for h in reversed(human) if h["step"] == k), None)
            d = k - forecast["step"]
            notes = [f"forecast of step {forecast['step']} shifted {d} steps"] if d > 1 else []
            return window_shifted(forecast, k, H, observed), notes, {}
        absent = self.predictor_alive is not None and not self.predictor_alive.is_set()
        why = f"no forecast of step {k} " + ("(liveliness token absent)" if absent else f"within {self.forecast_timeout} s")
        self.health.report("predictor", why)
        win = window_constant_velocity(human, H)
        notes = ["predictor unavailable: constant-velocity extrapolation"] if win is not None else []
        return win, notes, {"predictor": why}
