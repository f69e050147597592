"""Step windows: which messages a service acts on, around its current episode step. No Zenoh.

Every message of the loop carries the control step it belongs to (robot_state, human_pose,
forecast, command) and a time t (s). A service keeps the current episode step k (the newest
step of the streams that drive its episode) and its time t_k, and acts only on messages inside
a window of W steps around it (:data:`STEP_WINDOW`); the others are rejected with reason
``future`` or ``stale`` and counted, so no single message can move the episode elsewhere:

- a driving message (a robot_state or a human_pose: both carry the simulator's steps) of step s
  is taken when k - behind <= s <= k + W and t <= t_k + (s - k + W) dt; above that it is
  ``future``, below ``stale``. ``behind`` is 0 for a stream taken in order (human poses); for
  the planner's states, which its worker may take later than the poses of the same step, it
  reaches back to the last state planned (at most W): a state older than that is ``stale``;
- an input the planner keeps (a forecast) of step s is kept when k - W <= s <= k + W and t
  is not in the future in the same sense;
- a new episode starts (the window moves to s, and the inputs of the old one are dropped)
  with the first driving message, with one after ``gap`` seconds without any that does not
  continue the episode (k <= s <= k + W), or after ``confirm`` consecutive out-of-window
  messages whose distinct steps follow each other (s_i < s_i+1 <= s_i + W): a restarted
  simulator or bridge, not one stray message.

:class:`EpisodeClock` holds k, t_k and these rules; the planner's control step and the
predictor use it. The simulator owns the episode clock itself and checks commands against
its own step (``services/simulator/loop.py``).
"""

from __future__ import annotations

import threading
from typing import NamedTuple

from services.domain.errors import DarcValueError, Rejected

STEP_WINDOW = 50
"""Default W, in steps: 5 s at the default dt = 0.1 s. A message more than W steps from the
current episode step is out of the window."""
NEW_EPISODE_GAP = 1.0
"""Seconds without a driving message after which one elsewhere starts a new episode."""
CONFIRM = 3
"""Consecutive out-of-window steps (following each other) that start a new episode."""


class Anchor(NamedTuple):
    """The current episode step ``step``, its time ``t`` (s, as the message carried it) and the
    clock time ``since`` of the last driving message taken."""

    step: int
    t: float
    since: float


class EpisodeClock:
    """The current episode step of the driving streams, and the window around it (see the
    module docstring). ``dt`` : control period (s) for the time bound; ``window`` : W;
    ``gap`` : s without a driving message after which a new episode may start; ``confirm`` :
    out-of-window steps in a row that start one. Thread-safe."""

    def __init__(self, dt: float, window: int = STEP_WINDOW, gap: float = NEW_EPISODE_GAP, confirm: int = CONFIRM):
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise DarcValueError(f"window: expected an integer number of steps >= 1 but found {window!r}")
        for name, v in (("dt", dt), ("gap", gap)):
            if not (isinstance(v, (int, float)) and 0 < v < float("inf")):
                raise DarcValueError(f"{name}: expected a finite number of seconds > 0 but found {v!r}")
        if isinstance(confirm, bool) or not isinstance(confirm, int) or confirm < 1:
            raise DarcValueError(f"confirm: expected an integer >= 1 but found {confirm!r}")
        self.dt, self.window, self.gap, self.confirm = float(dt), window, float(gap), confirm
        self.anchor: Anchor | None = None
        self.episodes = 0
        self.started = 0.0
        """Clock time from which the current episode's inputs count (inputs received before it
        belong to the previous episode)."""
        self._run: tuple[int, int, float] | None = None  # (last step, distinct steps, clock time of its first)
        self._lock = threading.Lock()

    def latest(self) -> int | None:
        """The current episode step k (None before the first driving message)."""
        a = self.anchor
        return None if a is None else a.step

    def admit(self, what: str, step: int, t: float, now: float, behind: int = 0) -> bool:
        """Take a driving message of ``step`` (time ``t``) at clock time ``now``: True if it
        starts a new episode, False if it continues this one; raises :class:`Rejected`
        (``future`` or ``stale``) if it lies outside [k - ``behind``, k + W]."""
        with self._lock:
            a = self.anchor
            if a is None:
                return self._move(step, t, now, now)
            idle = now - a.since
            if idle >= self.gap and self._outside(what, step, t, a, 0)[0]:
                return self._move(step, t, now, now - idle / 2)
            reason, why = self._outside(what, step, t, a, behind)
            if not reason:
                self._run = None
                self.anchor = Anchor(step, t, now) if step >= a.step else a._replace(since=now)
                return False
            if self._extends_run(step, t, now):
                return True
        raise Rejected(reason, f"{why} after {idle:.3f} s (a new episode needs >= {self.gap} s without one, or "
                               f"{self.confirm} consecutive steps)")

    def check(self, what: str, step: int, t: float, now: float) -> None:
        """Raise :class:`Rejected` unless an input of ``step`` (time ``t``) lies in
        [k - W, k + W] and is not in the future. Before the first driving message, and while
        none came for ``gap`` s (an episode may be starting), every input passes: the store
        that keeps it bounds it by count."""
        a = self.anchor
        if a is None or now - a.since >= self.gap:
            return
        reason, why = self._outside(what, step, t, a, self.window)
        if reason:
            raise Rejected(reason, why)

    def in_window(self, step: int) -> bool:
        """Whether an input of ``step`` lies in [k - W, k + W] (True before the first message)."""
        a = self.anchor
        return a is None or a.step - self.window <= step <= a.step + self.window

    # ------------------------------------------------------------------ rules
    def _outside(self, what: str, step: int, t: float, a: Anchor, behind: int) -> tuple[str, str]:
        """('', '') inside [k - behind, k + W] with t not in the future, else (reason, message)."""
        hi, lo, t_max = a.step + self.window, a.step - behind, a.t + (step - a.step + self.window) * self.dt
        if step > hi or t > t_max:
            return "future", (f"{what} {step}: expected step <= {hi} and t <= {t_max:.3f} s (current step {a.step} "
                              f"+ W = {self.window}) but found step {step}, t = {t:.3f} s")
        if step < lo:
            back = f" - {behind}" if behind else ""
            return "stale", f"{what} {step}: expected step >= {lo} (current step {a.step}{back}) but found step {step}"
        return "", ""

    def _extends_run(self, step: int, t: float, now: float) -> bool:
        r = self._run
        if r is not None and r[0] == step:
            return False  # the same step again (its state after its pose): not one more
        if r is not None and r[0] < step <= r[0] + self.window:
            r = (step, r[1] + 1, r[2])
        else:
            r = (step, 1, now)
        self._run = r
        return r[1] >= self.confirm and self._move(step, t, now, r[2])

    def _move(self, step: int, t: float, now: float, started: float) -> bool:
        self.anchor, self._run, self.started = Anchor(step, t, now), None, started
        self.episodes += 1
        return True
