"""Waiting for events in tests, never for time (issue 21): liveliness tokens, the first message
on a key, a Zenoh match between a publisher (or querier) and the other side's subscriber (or
queryable), and conditions on what a test has collected. Every wait has a generous bound that
only turns a hang into a failure with a message; no test passes or fails by how long it took."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

import zenoh

from proto import codec, keys
from services.launcher import OFFSET
from services.runtime.transport import TransportConfig, loopback

NAMES = ("sampler", "predictor", "planner", "simulator")


def until(pred: Callable[[], object], timeout: float, what: str, poll: float = 0.02):
    """Return ``pred()`` once it is truthy; AssertionError naming ``what`` after ``timeout`` s.
    For conditions nothing notifies about (a health counter, a stand-in robot's state): the
    poll interval only sets how soon the condition is seen."""
    end = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() >= end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


def matched(entity, timeout: float = 30.0, what: str = "") -> None:
    """Block until a publisher (querier) has a matching subscriber (queryable): the other
    side's declaration has reached this session, so the next put (get) is not lost."""
    from services.runtime.service import wait_matching

    if not wait_matching(entity, timeout):
        raise AssertionError(f"no match for {what or entity.key_expr} within {timeout} s")


def wait_line(proc, text: str, timeout: float = 60.0) -> None:
    """Block until ``proc`` (a subprocess.Popen with text stderr) writes a line containing
    ``text`` to its stderr, or fail after ``timeout`` s; the rest of its stderr is drained in the
    background."""
    found = threading.Event()

    def read():
        for line in proc.stderr:
            if text in line:
                found.set()
    threading.Thread(target=read, daemon=True).start()
    assert found.wait(timeout), f"no {text!r} from {proc.args} within {timeout} s"


class Tokens:
    """The services' liveliness tokens as seen by a test session (a liveliness subscriber
    with history); :meth:`wait` blocks on a condition until a token is up or gone."""

    def __init__(self, session: zenoh.Session, robot: str = "fetch"):
        self.cv = threading.Condition()
        self.up: set[str] = set()
        self.sub = session.liveliness().declare_subscriber(keys.alive(robot, "*"), self._on_token, history=True)

    def _on_token(self, sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.cv:
            (self.up.add if sample.kind == zenoh.SampleKind.PUT else self.up.discard)(name)
            self.cv.notify_all()

    def wait(self, name: str, up: bool, timeout: float) -> None:
        with self.cv:
            if not self.cv.wait_for(lambda: (name in self.up) == up, timeout):
                raise AssertionError(f"{name}: expected its token {'up' if up else 'gone'} within {timeout} s; "
                                     f"tokens up: {sorted(self.up)}")

    def wait_all(self, names, timeout: float) -> None:
        for n in names:
            self.wait(n, True, timeout)


class Inbox:
    """Decoded messages of one kind on one key, in arrival order; :meth:`wait` blocks until a
    condition on them holds (notified by every arrival). Malformed messages (a fuzzer's) are
    not counted."""

    def __init__(self, session: zenoh.Session, key: str, kind: str, on_msg: Callable[[dict], None] | None = None):
        self.cv = threading.Condition()
        self.msgs: list[dict] = []
        self.kind, self.on_msg = kind, on_msg
        self.sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            m = codec.decode(sample.payload.to_bytes(), self.kind)
        except ValueError:
            return
        if self.on_msg is not None:
            self.on_msg(m)
        with self.cv:
            self.msgs.append(m)
            self.cv.notify_all()

    def wait(self, pred: Callable[[list[dict]], object], timeout: float, what: str):
        got = None

        def check():
            nonlocal got
            got = pred(self.msgs)
            return got

        with self.cv:
            if not self.cv.wait_for(check, timeout):
                raise AssertionError(f"timed out after {timeout} s waiting for {what}; {len(self.msgs)} "
                                     f"{self.kind} messages, last {self.msgs[-1:]}")
        return got

    def snapshot(self) -> list[dict]:
        with self.cv:
            return list(self.msgs)

    def close(self) -> None:
        self.sub.undeclare()


class Watch:
    """Commands seen on the network: (step, degraded, note, arrival time), and the state
    steps; :meth:`wait` blocks until a condition on the commands holds."""

    def __init__(self, base: int, logdir=None):
        self.logdir = logdir  # service logs to show when a wait times out
        self.session = zenoh.open(TransportConfig(connect=tuple(loopback(base + OFFSET[n]) for n in NAMES)).to_zenoh())
        self.cv = threading.Condition()
        self.lock = self.cv  # callers that only read take the same lock
        self.cmds: list[tuple[int, bool, str, float]] = []
        self.states: list[int] = []
        self.session.declare_subscriber(keys.command("fetch"), self._on_cmd)
        self.session.declare_subscriber(keys.state("fetch"), self._on_state)

    def _on_cmd(self, sample):
        try:
            m = codec.decode(sample.payload.to_bytes(), "command")
        except ValueError:  # a fuzzer's message: not ours to count
            return
        with self.cv:
            self.cmds.append((m["step"], bool(m.get("degraded", False)), m.get("note", ""), time.monotonic()))
            self.cv.notify_all()

    def _on_state(self, sample):
        try:
            m = codec.decode(sample.payload.to_bytes(), "robot_state")
        except ValueError:
            return
        with self.cv:
            self.states.append(m["step"])
            self.cv.notify_all()

    def step(self) -> int:
        with self.cv:
            return self.states[-1] if self.states else -1

    def wait_step(self, step: int, timeout: float, what: str = "") -> int:
        """Block until a state of step >= ``step`` has been seen; return the newest step."""
        with self.cv:
            if not self.cv.wait_for(lambda: self.states and self.states[-1] >= step, timeout):
                raise AssertionError(f"timed out waiting for state step {step} {what}; last state {self.step()}"
                                     f"{self._logs()}")
            return self.states[-1]

    def wait(self, pred, timeout: float, what: str):
        got = None

        def check():
            nonlocal got
            got = pred(list(self.cmds))
            return got

        with self.cv:
            if self.cv.wait_for(check, timeout):
                return got
        raise AssertionError(f"timed out waiting for {what}; last commands {self.cmds[-3:]}, "
                             f"last state {self.step()}{self._logs()}")

    def _logs(self) -> str:
        if self.logdir is None:
            return ""
        return "".join(f"\n--- {f.name} ---\n{f.read_text()[-1500:]}" for f in sorted(Path(self.logdir).glob("*.log")))

    def close(self):
        self.session.close()
