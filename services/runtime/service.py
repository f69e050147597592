"""The thin shell every DARC service shares: one Zenoh session, a liveliness token, a health
queryable, counted rejections, decoded/validated subscriptions and queryables, and a graceful
stop on SIGINT/SIGTERM.

A service's logic lives in its core modules (no Zenoh); its service module wires them to keys:

    with Service("planner", robot, transport) as svc:
        svc.subscribe(keys.state(robot), "robot_state", on_state)
        svc.queryable(keys.plan(robot), "plan_request", on_plan)
        svc.run()                                    # until SIGINT/SIGTERM or svc.stop()

Handlers receive validated messages (dicts with numpy arrays). A malformed message is
rejected and counted by reason; a handler that rejects a valid message raises
:class:`~services.domain.errors.Rejected` (or ``ProtoError``) with its reason (``stale``,
``future``, ``range``, ...); any other exception is counted as ``handler`` and logged; a
service never dies on a message. Queryables answer errors with an ``error`` message.

Memory: a payload longer than the contract's limit (``proto.codec.MAX_BYTES``) is rejected
(``too_large``) before it is copied or queued; every queue is bounded in count and in bytes
(``max_bytes``); past either bound a sample is dropped, or a query answered at once, as
``overflow``. The transport drops larger messages before Python sees them
(``services.runtime.transport.MAX_MESSAGE_SIZE``).
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from collections import Counter, deque
from typing import Callable

import zenoh

from proto import codec, keys
from proto.schema import MAX_STR, SCHEMA_VERSION, ProtoError
from services.domain.errors import Rejected
from services.runtime.affinity import Scheduling, apply_scheduling, demote_this_thread, settle_heap
from services.runtime.transport import TransportConfig

VERSION = "0.1.0"
log = logging.getLogger(__name__)

ENC_MSGPACK = zenoh.Encoding(codec.MSGPACK)
ENC_JSON = zenoh.Encoding.APPLICATION_JSON


def _is_json(enc) -> bool:
    s = str(enc) if enc is not None else ""
    return "json" in s


def _reply_codec(query: zenoh.Query):
    """(encoding, encode function) for replying to ``query``: JSON if it came as JSON."""
    return (ENC_JSON, codec.encode_json) if _is_json(query.encoding) else (ENC_MSGPACK, codec.encode)


SUB_BYTES = 8 * codec.MAX_BYTES
"""Default bytes a subscription may hold waiting for its worker (queue, or replaced samples)."""
QUERY_BYTES = 16 * codec.MAX_BYTES
"""Default bytes of query payloads a queryable may hold waiting for its workers."""


class QueryFailed(RuntimeError):
    """A query got no reply in time, or an error reply."""


class _Budget:
    """Bytes held by one queue against a limit (thread-safe)."""

    def __init__(self, limit: int):
        self.limit, self.used = limit, 0
        self._lock = threading.Lock()

    def take(self, n: int) -> bool:
        """Reserve ``n`` bytes; False (nothing reserved) if that would pass the limit."""
        with self._lock:
            if self.used + n > self.limit:
                return False
            self.used += n
            return True

    def give(self, n: int) -> None:
        with self._lock:
            self.used -= n


def _size(payload) -> int:
    """Length of a Zenoh payload (ZBytes or None) without copying it."""
    return 0 if payload is None else len(payload)


def wait_matching(entity, timeout: float) -> bool:
    """Block until ``entity`` (a publisher or querier) has a matching subscriber (queryable),
    i.e. the other side's declaration has reached this session, or ``timeout`` s pass; True if
    it has. An event wait: it returns as soon as the match is seen."""
    cv = threading.Condition()
    up = [False]

    def on_status(status) -> None:
        with cv:
            up[0] = bool(status.matching)
            cv.notify_all()

    listener = entity.declare_matching_listener(on_status)
    try:
        with cv:
            up[0] = up[0] or bool(entity.matching_status.matching)
            return cv.wait_for(lambda: up[0], timeout)
    finally:
        listener.undeclare()


class Service:
    """One service process's Zenoh presence. See the module docstring."""

    def __init__(self, name: str, robot: str, transport: TransportConfig, version: str = VERSION,
                 sched: Scheduling | None = None):
        self.name = name
        # before the session opens: Zenoh's runtime threads and ours inherit the policy
        self.sched = apply_scheduling(sched) if sched is not None and not sched.default else None
        self.robot = keys.check_robot(robot)
        self.version = version
        self.t0 = time.monotonic()
        self.msgs_in = 0
        self.msgs_out = 0
        self.rejected: Counter = Counter()
        self.last_error = ""
        self.degraded_reason = ""
        self.status: Callable[[], str] | None = None
        """Set by a service whose pure core tracks its own state: returns the degraded reason
        ("" when ok); health reads it instead of ``degraded_reason``."""
        self.counters: Callable[[], dict] | None = None
        """Set by a service with counters of its own (the simulator's contacts); health carries them."""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._decls: list = []
        self.session = transport.open()
        self._token = None
        self._decls.append(self.session.declare_queryable(keys.health(robot, name), self._on_health))
        log.info("%s up (robot %s, zid %s)", name, robot, self.session.zid())
        if self.sched is not None:
            (log.warning if self.sched.refused else log.info)("%s scheduling: %s", name, self.sched.summary)

    # ------------------------------------------------------------------ bookkeeping
    def reject(self, reason: str, error: str) -> None:
        """Count a rejected message under ``reason``. The log gets the first 10 of each reason
        and then one line per 1000, so a flood of bad input cannot flood the log."""
        with self._lock:
            self.rejected[reason] += 1
            n = self.rejected[reason]
            self.last_error = error[:4000]
        if n <= 10 or n % 1000 == 0:
            log.warning("%s rejected (%s, %d so far): %s", self.name, reason, n, error)
        else:
            log.debug("%s rejected (%s): %s", self.name, reason, error)

    def count_in(self) -> None:
        with self._lock:
            self.msgs_in += 1

    def count_out(self) -> None:
        with self._lock:
            self.msgs_out += 1

    def health(self) -> dict:
        reason = self.status() if self.status is not None else self.degraded_reason
        extra = {"counters": dict(self.counters())} if self.counters is not None else {}
        if self.sched is not None:
            extra["scheduling"] = self.sched.summary[:MAX_STR]
        with self._lock:
            return {
                "v": SCHEMA_VERSION, "kind": "health", "service": self.name, "version": self.version,
                "uptime_s": time.monotonic() - self.t0, "msgs_in": self.msgs_in, "msgs_out": self.msgs_out,
                "rejected": sum(self.rejected.values()),
                "rejected_by_reason": {k: float(v) for k, v in self.rejected.items()},
                "last_error": self.last_error, "state": "degraded" if reason else "ok", **extra,
            }

    def _on_health(self, query: zenoh.Query) -> None:
        try:
            enc, encode = _reply_codec(query)
            # on its own key, not the query's: a wildcard query gets one reply per service
            query.reply(keys.health(self.robot, self.name), encode(self.health(), "health"), encoding=enc)
        except Exception as exc:  # never let a health query take the service down
            log.exception("health reply failed: %s", exc)

    # ------------------------------------------------------------------ pub / sub
    def publisher(self, key: str, kind: str, express: bool = True) -> Callable[[dict], None]:
        """A function ``put(msg)`` that validates, encodes and publishes ``msg`` on ``key``;
        ``put.wait_matching(timeout)`` is :func:`wait_matching` on its publisher."""
        pub = self.session.declare_publisher(key, encoding=ENC_MSGPACK, express=express)
        self._decls.append(pub)

        def put(msg: dict) -> None:
            pub.put(codec.encode({"v": SCHEMA_VERSION, "kind": kind, **msg}, kind))
            self.count_out()

        put.wait_matching = lambda timeout: wait_matching(pub, timeout)  # type: ignore[attr-defined]
        return put

    def subscribe(self, key: str, kind: str, handler: Callable[[dict], None], inline: bool = False,
                  maxsize: int = 256, latest_only: bool = False, max_bytes: int = SUB_BYTES) -> None:
        """Decode and validate every sample on ``key`` as ``kind`` and call ``handler(msg)``.

        By default samples go through a bounded queue to a worker thread (handlers may block,
        e.g. query another service); ``inline=True`` calls the handler on Zenoh's thread.
        ``latest_only=True`` keeps one waiting sample: a newer one replaces it (for control
        inputs, where a stale state is worth nothing once a newer one is in). The worker handles
        the newest valid one and then checks the older ones: each is counted as ``superseded`` if
        valid, under its own reason if not. Zenoh's thread only swaps the waiting sample.
        Waiting samples (the queue, or the replaced ones) hold at most ``maxsize`` samples and
        ``max_bytes`` bytes; a payload over ``proto.codec.MAX_BYTES`` is never copied.
        """
        q: queue.Queue = queue.Queue(maxsize=1 if latest_only else maxsize)
        put_lock = threading.Lock()
        replaced: deque = deque()  # latest_only: samples replaced before the worker took them
        budget = _Budget(max_bytes)  # bytes of the queue (latest_only: of the replaced samples)

        def decode(payload: bytes, t_recv: float | None) -> dict | None:
            try:
                msg = codec.decode(payload, kind)
            except ProtoError as exc:
                self.reject(exc.reason, f"{key}: {exc}")
                return None
            if msg["kind"] == "error":
                self.reject("kind", f"{key}: an error message is not a {kind}")
                return None
            self.count_in()
            if t_recv is not None:
                msg["_t_recv"] = t_recv  # monotonic arrival time (not part of the message)
            return msg

        def handle(msg: dict | None) -> None:
            if msg is None:
                return
            try:
                handler(msg)
            except (Rejected, ProtoError) as exc:
                self.reject(exc.reason, f"{key}: {exc}")
            except Exception as exc:
                self.reject("handler", f"{key}: {type(exc).__name__}: {exc}")
                log.debug("handler failure", exc_info=True)

        def on_sample(sample: zenoh.Sample) -> None:
            n = _size(sample.payload)
            if n > codec.MAX_BYTES:  # before any copy
                self.reject("too_large", f"{key}: payload: expected at most {codec.MAX_BYTES} bytes but found {n}")
                return
            payload = sample.payload.to_bytes()
            if inline:
                handle(decode(payload, None))
            elif latest_only:
                swap((payload, time.monotonic()))
            elif not budget.take(n):
                self.reject("overflow", f"{key}: {budget.used} of {max_bytes} bytes waiting, sample dropped")
            else:
                try:
                    q.put_nowait((payload, time.monotonic()))
                except queue.Full:
                    budget.give(n)
                    self.reject("overflow", f"{key}: queue of {maxsize} full, sample dropped")

        def swap(item: tuple[bytes, float]) -> None:
            """latest_only, O(1): ``item`` becomes the waiting sample; the one it replaces joins
            the replaced ones while they hold fewer than ``maxsize`` samples and ``max_bytes``."""
            with put_lock:
                try:
                    old = q.get_nowait()
                except queue.Empty:
                    old = None
                if old is not None:
                    if len(replaced) < maxsize and budget.take(len(old[0])):
                        replaced.append(old)
                    else:
                        self.reject("overflow", f"{key}: {len(replaced)} replaced samples ({budget.used} bytes) not yet "
                                                f"checked (at most {maxsize}, {max_bytes} bytes), one dropped")
                q.put_nowait(item)

        def worker() -> None:
            while not self._stop.is_set():
                try:
                    item = q.get(timeout=0.1)
                except queue.Empty:
                    continue
                if not latest_only:
                    budget.give(len(item[0]))
                    handle(decode(*item))
                    continue
                with put_lock:
                    pending = [*replaced, item]  # oldest first
                    replaced.clear()
                    budget.give(sum(len(p) for p, _ in pending[:-1]))
                msg = None
                while pending and msg is None:  # the newest valid one
                    msg = decode(*pending.pop())
                handle(msg)
                for old in pending:  # the older ones: counted under their own reason or as superseded
                    if decode(*old) is not None:
                        self.reject("superseded", f"{key}: a newer sample arrived before this one was handled")

        if not inline:
            self._start(worker, f"{self.name}-sub-{kind}")
        self._decls.append(self.session.declare_subscriber(key, on_sample))

    def queryable(self, key: str, kind: str, handler: Callable[[dict], tuple[str, dict]],
                  workers: int = 1, maxsize: int = 1024, max_bytes: int = QUERY_BYTES, demote: bool = False) -> None:
        """Answer queries on ``key``: decode the payload as ``kind`` (msgpack, or JSON when the
        query's encoding says so), call ``handler(msg) -> (reply_kind, reply_fields)`` and reply
        in the same encoding. Any defect gets an ``error`` reply, counted by reason; so does a
        payload over ``proto.codec.MAX_BYTES`` (``too_large``, before it is queued) and a query
        that finds ``maxsize`` queries or ``max_bytes`` of payload already waiting (``overflow``).
        ``demote``: the workers run under the normal policy in a real-time service (queries off
        the control path must not take its CPU)."""
        q: queue.Queue = queue.Queue(maxsize=maxsize)
        budget = _Budget(max_bytes)

        def answer(query: zenoh.Query) -> None:
            as_json = _is_json(query.encoding)
            enc, encode = _reply_codec(query)
            rid = None
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                msg = (codec.decode_json if as_json else codec.decode)(raw, kind)
                rid = msg.get("id")
                self.count_in()
                rkind, fields = handler(msg)
                query.reply(query.key_expr, encode({"v": SCHEMA_VERSION, "kind": rkind, **fields}, rkind), encoding=enc)
                self.count_out()
            except (ProtoError, Rejected) as exc:
                self.reject(exc.reason, f"{key}: {exc}")
                self._reply_err(query, encode, enc, str(exc), exc.reason, rid)
            except Exception as exc:
                self.reject("handler", f"{key}: {type(exc).__name__}: {exc}")
                log.debug("queryable failure", exc_info=True)
                self._reply_err(query, encode, enc, f"{type(exc).__name__}: {exc}", "handler", rid)
            finally:
                query.drop()

        def on_query(query: zenoh.Query) -> None:
            n = _size(query.payload)
            if n > codec.MAX_BYTES:
                refuse(query, "too_large", f"{key}: payload: expected at most {codec.MAX_BYTES} bytes but found {n}")
            elif not budget.take(n):
                refuse(query, "overflow", f"{key}: {budget.used} of {max_bytes} bytes of queries waiting, query not "
                                          "served (retry later)")
            else:
                try:
                    q.put_nowait((query, n))
                except queue.Full:
                    budget.give(n)
                    refuse(query, "overflow", f"{key}: query queue of {q.maxsize} full, query not served (retry later)")

        def refuse(query: zenoh.Query, reason: str, msg: str) -> None:
            self.reject(reason, msg)
            enc, encode = _reply_codec(query)
            self._reply_err(query, encode, enc, msg, reason, None)
            query.drop()

        def worker() -> None:
            if demote:
                demote_this_thread()
            while not self._stop.is_set():
                try:
                    query, n = q.get(timeout=0.1)
                except queue.Empty:
                    continue
                budget.give(n)
                answer(query)

        for i in range(workers):
            self._start(worker, f"{self.name}-q{i}-{kind}")
        self._decls.append(self.session.declare_queryable(key, on_query))

    @staticmethod
    def _reply_err(query, encode, enc, error: str, reason: str, rid) -> None:
        err = {"v": SCHEMA_VERSION, "kind": "error", "error": error[:4000], "reason": reason}
        if isinstance(rid, str):
            err["id"] = rid
        try:
            query.reply_err(encode(err, "error"), encoding=enc)
        except Exception:
            log.debug("reply_err failed", exc_info=True)

    def query(self, key: str, msg: dict, kind: str, reply_kind: str, timeout: float = 1.0) -> dict:
        """Send one query and return the first valid reply of ``reply_kind``.

        Raises :class:`QueryFailed` on timeout, error reply or malformed reply.
        """
        payload = codec.encode({"v": SCHEMA_VERSION, "kind": kind, **msg}, kind)
        replies = self.session.get(key, payload=payload, encoding=ENC_MSGPACK, timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                try:
                    return codec.decode(reply.ok.payload.to_bytes(), reply_kind)
                except ProtoError as exc:
                    raise QueryFailed(f"{key}: malformed reply: {exc}") from None
            try:
                err = codec.decode(reply.err.payload.to_bytes(), "error")
                raise QueryFailed(f"{key}: {err['error']}")
            except ProtoError:
                raise QueryFailed(f"{key}: error reply") from None
        raise QueryFailed(f"{key}: no reply within {timeout} s")

    def watch_alive(self, service: str) -> threading.Event:
        """An Event that is set while ``service``'s liveliness token is up (Zenoh liveliness
        subscriber with history: a killed process's token goes when its session's links close)."""
        flag = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                if not flag.is_set():
                    log.info("%s: %s is up", self.name, service)
                flag.set()
            else:
                if flag.is_set():
                    log.warning("%s: %s went away", self.name, service)
                flag.clear()

        self._decls.append(self.session.liveliness().declare_subscriber(keys.alive(self.robot, service), on_token,
                                                                        history=True))
        return flag

    # ------------------------------------------------------------------ lifecycle
    def _start(self, fn, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def spawn(self, fn, name: str) -> None:
        """Run ``fn()`` on a daemon thread that the service joins on stop."""
        self._start(fn, f"{self.name}-{name}")

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds``; True if the service is stopping."""
        return self._stop.wait(seconds)

    def wait_tick(self, next_tick: float, period: float) -> float:
        """Sleep until ``next_tick + period`` (monotonic clock) and return it; when already
        late, do not sleep and restart the clock from now (no burst of catch-up ticks)."""
        next_tick += period
        delay = next_tick - time.monotonic()
        if delay > 0:
            self.wait(delay)
            return next_tick
        return time.monotonic()

    def stop(self, *_args) -> None:
        self._stop.set()

    def install_signal_handlers(self) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self.stop)
            signal.signal(signal.SIGTERM, self.stop)

    def ready(self) -> None:
        """Declare the liveliness token ``darc/<robot>/alive/<name>``: call once every
        subscription and queryable is declared, so 'alive' means 'ready to serve'."""
        if self._token is None:
            settle_heap()
            self._token = self.session.liveliness().declare_token(keys.alive(self.robot, self.name))
            log.info("%s ready", self.name)

    def run(self) -> None:
        """Declare readiness, then block until SIGINT/SIGTERM or :meth:`stop`."""
        self.install_signal_handlers()
        self.ready()
        while not self._stop.wait(0.2):
            pass

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception:
                pass
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
        self.session.close()
        log.info("%s stopped", self.name)

    def __enter__(self) -> "Service":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
