"""``darc bench plan-load``: concurrent clients at a fixed total rate of plan queries against
running sampler + planner processes (started here on loopback); every reply is checked against
its request (id, candidate count, finite command)."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from proto import codec, keys
from proto.schema import SCHEMA_VERSION
from services.domain.robot import FetchModel
from services.runtime.transport import TransportConfig, loopback
from services.launcher import OFFSET, endpoints
from services.domain.scenario import THETA_GIVEN


def bench_plan_load(clients: int = 4, rate: float = 1000.0, seconds: float = 30.0, base_port: int = 7450,
                    workers: int = 1, pool: str = "thread") -> dict:
    names = ("sampler", "planner")
    procs = [subprocess.Popen([sys.executable, "-m", f"services.{n}", *endpoints(base_port, n, names),
                               *(["--workers", str(workers), "--pool", pool] if n == "planner" else [])],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True) for n in names]
    session = zenoh.open(TransportConfig(connect=tuple(loopback(base_port + OFFSET[n]) for n in names)).to_zenoh())
    try:
        key = keys.plan("fetch")
        theta0 = np.array(THETA_GIVEN)
        s0 = FetchModel().fk(theta0)
        rng = np.random.default_rng(0)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # wait until the planner is ready (its liveliness token)
            if any(r.ok is not None for r in session.liveliness().get(keys.alive("fetch", "planner"), timeout=0.5)):
                break
            time.sleep(0.2)
        lock = threading.Lock()
        sent_at: dict[str, tuple[float, int]] = {}
        lat: list[float] = []
        stats = {"sent": 0, "answered": 0, "mismatched": 0, "errors": 0}

        def on_reply(rid: str, n_cand: int):
            def cb(reply):
                now = time.perf_counter()
                with lock:
                    t0 = sent_at.pop(rid, (None,))[0]
                    if reply.ok is None:
                        stats["errors"] += 1
                        return
                    msg = codec.decode(reply.ok.payload.to_bytes(), "plan_reply")
                    ok = msg.get("id") == rid and len(msg["J_star"]) == n_cand and np.all(np.isfinite(msg["u"]))
                    stats["answered"] += 1
                    stats["mismatched"] += int(not ok or t0 is None)
                    if t0 is not None:
                        lat.append(now - t0)
            return cb

        def client(c: int):
            period = clients / rate
            t_next = time.perf_counter()
            end = t_next + seconds
            i = 0
            while t_next < end:
                rid = f"c{c}-{i}"
                n_cand = 1 + (i % 20)
                ref = s0 + rng.normal(0, 0.01, (9, 6))
                cand = theta0 + rng.normal(0, 0.02, (n_cand, 8))
                payload = codec.encode({"v": SCHEMA_VERSION, "kind": "plan_request", "id": rid, "theta0": theta0,
                                        "base": [0.0, 0.0, 0.0], "reference": ref, "candidates": cand, "method": "PO-HU"})
                with lock:
                    sent_at[rid] = (time.perf_counter(), n_cand)
                    stats["sent"] += 1
                session.get(key, on_reply(rid, n_cand), payload=payload, timeout=5.0)
                i += 1
                t_next += period
                delay = t_next - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)

        ts = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
        t0 = time.perf_counter()
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        time.sleep(5.5)  # the last replies (or their 5 s timeouts)
        wall = time.perf_counter() - t0
        health = {}
        for r in session.get(keys.health("fetch", "planner"), timeout=2.0):
            if r.ok is not None:
                health = codec.decode(r.ok.payload.to_bytes(), "health")
        lat_ms = np.array(lat) * 1e3
        return {"clients": clients, "rate_hz": rate, "seconds": seconds, "workers": workers, "pool": pool, **stats,
                "lost": stats["sent"] - stats["answered"] - stats["errors"],
                "achieved_rate_hz": round(stats["sent"] / seconds, 1),
                "p50_ms": float(np.median(lat_ms)) if len(lat_ms) else float("nan"),
                "p99_ms": float(np.percentile(lat_ms, 99)) if len(lat_ms) else float("nan"), "wall_s": round(wall, 1),
                "planner_rejected": health.get("rejected_by_reason", {})}
    finally:
        session.close()
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=20)
