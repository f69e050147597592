"""``darc worker``: an experiment worker that joins the Zenoh network and runs episodes.

Contract (outside proto/schema.py on purpose: experiment jobs are not part of the robot's wire
contract, so this adds no message kind; payloads are JSON objects, encoding application/json):

| key | primitive | payload |
|---|---|---|
| ``darc/<robot>/alive/worker-<id>`` | liveliness token | - (discovery: the dispatcher subscribes to ``alive/worker-*``) |
| ``darc/<robot>/experiments/worker/<id>`` | query | ``{"spec": {...episode spec...}}`` -> ``{"ok": true, "result": {...}}`` |
| ``darc/<robot>/worker-<id>/health`` | query | the standard ``health`` message (from :class:`Service`) |

A spec is the dict of :func:`experiments.episodes.make_spec`; the result is
:func:`experiments.episodes.run_local`'s dict. A failed episode gets a Zenoh error reply
``{"error": "..."}``. A worker runs one episode at a time (start one worker per core); the
dispatcher keeps at most one query outstanding per worker, so faster hosts take more episodes.

    darc worker --connect tcp/HOST:7459            # join a dispatcher listening on HOST
    darc experiment table3 --dispatch zenoh --listen tcp/0.0.0.0:7459
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import socket
import threading
import time

from proto import keys

log = logging.getLogger(__name__)

DISPATCH_PORT = 7459
ENC_JSON = "application/json"


def job_key(robot: str, wid: str) -> str:
    return f"darc/{keys.check_robot(robot)}/experiments/worker/{keys.check_robot(wid)}"


def default_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:40]
    return f"{host}-{os.getpid()}"


def serve(robot: str, wid: str, transport) -> None:
    """Run the worker until SIGINT/SIGTERM."""
    import zenoh

    from experiments.episodes import run_local
    from services.runtime.service import Service

    q: queue.Queue = queue.Queue()
    with Service(f"worker-{wid}", robot, transport) as svc:
        qbl = svc.session.declare_queryable(job_key(robot, wid), q.put)
        svc._decls.append(qbl)
        svc.install_signal_handlers()
        svc.ready()
        log.info("worker %s ready on %s", wid, job_key(robot, wid))
        while not svc.stopping:
            try:
                query = q.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                spec = json.loads(raw)["spec"]
                svc.count_in()
                result = run_local(spec)
                query.reply(query.key_expr, json.dumps({"ok": True, "result": result, "worker": wid}),
                            encoding=zenoh.Encoding(ENC_JSON))
                svc.count_out()
            except Exception as exc:  # a bad job never kills the worker
                svc.reject("handler", f"{type(exc).__name__}: {exc}")
                try:
                    query.reply_err(json.dumps({"error": f"{type(exc).__name__}: {exc}"}),
                                    encoding=zenoh.Encoding(ENC_JSON))
                except Exception:
                    log.debug("reply_err failed", exc_info=True)
            finally:
                query.drop()


class Dispatcher:
    """Send episode specs to every ``darc worker`` on the network (discovered by liveliness).

    One driver thread per live worker pulls the next spec from a shared queue and queries that
    worker; a failed or timed-out episode goes back on the queue for another worker.
    """

    def __init__(self, transport, robot: str = "fetch", episode_timeout: float = 600.0):
        self.robot = keys.check_robot(robot)
        self.session = transport.open()
        self.timeout = episode_timeout
        self.workers: dict[str, threading.Event] = {}  # id -> alive flag
        self._lock = threading.Lock()
        self._todo: queue.Queue = queue.Queue()
        self._done: queue.Queue = queue.Queue()
        self._active = False
        self._threads: list[threading.Thread] = []
        self.counts: dict[str, int] = {}
        self._sub = self.session.liveliness().declare_subscriber(keys.alive(self.robot, "worker-$*"), self._on_token,
                                                                 history=True)

    def _on_token(self, sample) -> None:
        import zenoh

        wid = str(sample.key_expr).rsplit("/", 1)[-1][len("worker-"):]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                flag = self.workers.setdefault(wid, threading.Event())
                flag.set()
                if self._active:
                    self._start(wid)
            elif wid in self.workers:
                self.workers[wid].clear()

    def _start(self, wid: str) -> None:
        if any(t.name == f"drive-{wid}" and t.is_alive() for t in self._threads):
            return
        t = threading.Thread(target=self._drive, args=(wid,), name=f"drive-{wid}", daemon=True)
        t.start()
        self._threads.append(t)

    def _drive(self, wid: str) -> None:
        import zenoh

        key = job_key(self.robot, wid)
        alive = self.workers[wid]
        while self._active and alive.is_set():
            try:
                idx, spec = self._todo.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                replies = self.session.get(key, payload=json.dumps({"spec": spec}),
                                           encoding=zenoh.Encoding(ENC_JSON), timeout=self.timeout)
                result = None
                for reply in replies:
                    if reply.ok is not None:
                        result = json.loads(reply.ok.payload.to_bytes())["result"]
                    else:
                        log.warning("worker %s failed an episode: %s", wid, reply.err.payload.to_bytes()[:500])
                    break
                if result is None:
                    raise RuntimeError("no result")
                with self._lock:
                    self.counts[wid] = self.counts.get(wid, 0) + 1
                self._done.put((idx, result))
            except Exception as exc:
                log.warning("worker %s: %s; requeueing episode %d", wid, exc, idx)
                self._todo.put((idx, spec))
                time.sleep(0.5)

    def wait_workers(self, n: int = 1, timeout: float = 60.0) -> list[str]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            live = [w for w, f in self.workers.items() if f.is_set()]
            if len(live) >= n:
                return live
            time.sleep(0.1)
        raise TimeoutError(f"{n} worker(s) wanted, {len(self.workers)} seen within {timeout} s")

    def map(self, specs: list[dict]):
        """Yield ``(index, result)`` for every spec as results arrive (any order)."""
        for i, s in enumerate(specs):
            self._todo.put((i, s))
        with self._lock:
            self._active = True
            for wid, f in self.workers.items():
                if f.is_set():
                    self._start(wid)
        try:
            for _ in range(len(specs)):
                yield self._done.get()
        finally:
            self._active = False
            for t in self._threads:
                t.join(timeout=1.0)
            self._threads = [t for t in self._threads if t.is_alive()]

    def close(self) -> None:
        self._active = False
        try:
            self._sub.undeclare()
        except Exception:
            pass
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def add_args(p: argparse.ArgumentParser) -> None:
    from services.runtime.transport import add_transport_args

    p.add_argument("--robot", default="fetch", help="robot key prefix (default fetch)")
    p.add_argument("--id", default=None, help="worker id ([A-Za-z0-9_-]); default HOST-PID")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_transport_args(p)


def run(a: argparse.Namespace) -> int:
    from services.runtime.transport import TransportConfig

    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO,
                        format="%(asctime)s worker %(levelname)s %(message)s")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if a.listen is None and a.connect is None and a.zenoh_config is None:
        a.connect = [f"tcp/127.0.0.1:{DISPATCH_PORT}"]
    transport = TransportConfig(mode=a.mode, listen=tuple(a.listen or ()), connect=tuple(a.connect or ()),
                                multicast=a.multicast, zenoh_config=a.zenoh_config)
    serve(a.robot, keys.check_robot(a.id or default_id()), transport)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="darc worker", description="experiment worker: runs episodes sent over Zenoh")
    add_args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    import sys

    code = main()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # native threads (Zenoh, torch, BLAS) must not hang interpreter shutdown
