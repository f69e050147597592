"""``darc up``: the whole system on one machine as separate processes (embedded default).

Every service is its own ``python -m services.<name>`` process and a Zenoh peer listening on
its own loopback port (``--base-port`` + offset) and connecting to the others; multicast
scouting is off and no router is needed. The launcher joins the same network, waits for the
simulator's ``episode`` report, prints it, and stops every process with SIGINT (SIGKILL after
a grace period). Topology and defaults: ``deploy/embedded.toml``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from proto import keys
from services.runtime.transport import TransportConfig, loopback

log = logging.getLogger(__name__)

ORDER = ("sampler", "predictor", "planner", "simulator")
OFFSET = {"simulator": 1, "predictor": 2, "sampler": 3, "planner": 4, "bridge": 5, "launcher": 9}


def free_base_port() -> int:
    """A base port whose block base+1..base+9 (every offset of the mesh) is free on loopback,
    for running several meshes side by side (tests, experiment episodes over the services)."""
    import socket

    import numpy as np

    rng = np.random.default_rng()
    for _ in range(500):
        base = int(rng.integers(20000, 60000) // 10 * 10)
        ok = True
        for off in range(1, 10):
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", base + off))
                except OSError:
                    ok = False
                    break
        if ok:
            return base
    raise RuntimeError("no free loopback port block")


def endpoints(base_port: int, name: str, names=ORDER) -> list[str]:
    """--listen / --connect flags of service ``name`` in the embedded mesh."""
    args = ["--listen", loopback(base_port + OFFSET[name])]
    for other in names:
        if other != name:
            args += ["--connect", loopback(base_port + OFFSET[other])]
    return args


def service_args(name: str, a: argparse.Namespace) -> list[str]:
    common = ["--robot", a.robot]
    if a.config:
        common += ["--config", a.config]
    if a.secure:
        common += ["--secure", a.secure]
    if name == "simulator":
        out = ["--scenario", a.scenario, "--steps", str(a.steps), "--seed", str(a.seed), "--eta", str(a.eta),
               "--clock", a.clock, "--plant", a.plant, "--q", str(a.q)]
        if a.rate:
            out += ["--rate", str(a.rate)]
        if a.trace:
            out += ["--trace", a.trace]
        if a.record:
            out += ["--rerun", a.record]
        if a.spawn:
            out += ["--rerun-spawn"]
        return common + out
    if name == "planner":
        drift = a.drift or ("mean" if a.backend == "lstm" else "add")
        # lockstep is for reproducible experiments: wait for the sampler and the forecast as
        # long as it takes (a loaded machine must not change the result); realtime keeps the
        # planner's short defaults and degrades instead.
        waits = ["--sampler-timeout", "30", "--forecast-timeout", "30"] if a.clock == "lockstep" else []
        if a.record or a.spawn:
            waits.append("--publish-candidates")  # the viewer shows the candidate set
        if a.no_speculate:
            waits.append("--no-speculate")
        return common + ["--seed", str(a.seed), "--method", a.method, "-H", str(a.horizon), "--q", str(a.q),
                         "--eta", str(a.eta), "--drift", drift, *waits]
    if name == "predictor":
        return common + ["--backend", a.backend, "--scenario", a.scenario, "--steps", str(a.steps)]
    if name == "sampler":
        return common + ["--generator", a.generator]
    if name == "bridge":
        return common + (["--rate", str(a.rate)] if a.rate else [])
    raise ValueError(name)


class Launcher:
    """Start, watch and stop the service processes."""

    def __init__(self, a: argparse.Namespace):
        self.a = a
        self.procs: dict[str, subprocess.Popen] = {}
        self.order = ORDER if not a.bridge else ("sampler", "predictor", "planner", "bridge")
        self.logdir = Path(a.logdir or tempfile.mkdtemp(prefix="darc-up-"))
        self.logdir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str) -> subprocess.Popen:
        cmd = ([sys.executable, "-m", f"services.{name}"] + service_args(name, self.a)
               + endpoints(self.a.base_port, name, self.order))
        err = None if self.a.verbose else open(self.logdir / f"{name}.log", "w")
        log.info("starting %s: %s", name, " ".join(cmd))
        p = subprocess.Popen(cmd, stdout=err or None, stderr=subprocess.STDOUT if err else None,
                             start_new_session=True)
        self.procs[name] = p
        return p

    def stop(self, grace: float = 5.0) -> dict[str, int]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        end = time.monotonic() + grace
        codes = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s: killing", name, grace)
                p.kill()
                codes[name] = p.wait()
        return codes


def up_namespace(**kw) -> argparse.Namespace:
    """The ``darc up`` arguments with defaults, overridden by ``kw``."""
    p = argparse.ArgumentParser()
    add_args(p)
    a = p.parse_args([])
    for k, v in kw.items():
        if not hasattr(a, k):
            raise ValueError(f"{k}: not a darc up option")
        setattr(a, k, v)
    return a


def bench_loop(rate: float = 100.0, seconds: float = 60.0, method: str = "PO-HU", base_port: int = 7450,
               generator: str = "nullspace", backend: str = "nominal", speculate: bool = True) -> dict:
    """All services as processes, realtime simulator at ``rate``: state published -> command
    received latency and missed steps (``darc bench loop``)."""
    import contextlib
    import io

    steps = int(round(rate * seconds))
    a = up_namespace(clock="realtime", rate=rate, steps=steps, method=method, base_port=base_port, json=True,
                     generator=generator, backend=backend, no_speculate=not speculate, timeout=seconds * 3 + 120)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = run(a)
    if code != 0:
        return {"rate_hz": rate, "steps": 0, "missed": steps, "p50_ms": float("nan"), "p99_ms": float("nan"),
                "ok": False, "error": f"darc up exited {code}"}
    res = json.loads(buf.getvalue())
    return {"rate_hz": rate, "steps": res["steps"], "missed": res["missed"], "p50_ms": res.get("latency_p50_ms"),
            "p99_ms": res.get("latency_p99_ms"), "method": method, "generator": generator, "backend": backend,
            "speculate": speculate, "planner_timings_ms": res.get("planner_timings_ms", {}), "ok": True}


def run_bridge(a: argparse.Namespace) -> int:
    """``darc up --bridge``: the services with the ROS 2 bridge in the simulator's place, until
    Ctrl-C (a real robot has no episode end)."""
    la = Launcher(a)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        for name in la.order:
            la.start(name)
        print(f"services + bridge up (logs in {la.logdir}); Ctrl-C stops them", file=sys.stderr)
        while not stop.wait(0.5):
            dead = {n: p.returncode for n, p in la.procs.items() if p.poll() is not None}
            if dead:
                print(f"darc up: service(s) exited: {dead}; logs in {la.logdir}", file=sys.stderr)
                return 1
    finally:
        codes = la.stop()
    bad = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT, 130)}
    return 1 if bad else 0


def run(a: argparse.Namespace) -> int:
    import zenoh

    from proto import codec

    if a.bridge:
        return run_bridge(a)
    la = Launcher(a)
    transport = TransportConfig(listen=(loopback(a.base_port + OFFSET["launcher"]),),
                                connect=tuple(loopback(a.base_port + OFFSET[n]) for n in ORDER),
                                secure=a.secure, identity="client")
    done = threading.Event()
    result: dict = {}

    def on_episode(sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), "episode")
        except Exception as exc:
            log.warning("bad episode report: %s", exc)
            return
        if msg.get("done") or msg["steps"] >= a.steps:
            result.update(msg)
            done.set()

    timings: dict[str, list[float]] = {}

    def on_command(sample) -> None:  # the planner's per-step timings, summarised in the report
        try:
            msg = codec.decode(sample.payload.to_bytes(), "command")
        except Exception:
            return
        for name, ms in msg.get("timings", {}).items():
            timings.setdefault(name, []).append(ms)

    stop_requested = threading.Event()

    def on_signal(*_):
        stop_requested.set()
        done.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    session = zenoh.open(transport.to_zenoh())
    sub = session.declare_subscriber(keys.episode(a.robot), on_episode)
    sub_cmd = session.declare_subscriber(keys.command(a.robot), on_command)
    t0 = time.monotonic()
    try:
        for name in ORDER:
            la.start(name)
        while not done.wait(0.2):
            dead = {n: p.returncode for n, p in la.procs.items() if p.poll() is not None and p.returncode != 0}
            if dead:
                print(f"darc up: service(s) exited early: {dead}; logs in {la.logdir}", file=sys.stderr)
                return 1
            if la.procs["simulator"].poll() is not None and not done.is_set():
                done.wait(1.0)
                if not result:
                    print(f"darc up: the simulator ended without an episode report; logs in {la.logdir}", file=sys.stderr)
                    return 1
            if a.timeout and time.monotonic() - t0 > a.timeout:
                print(f"darc up: no episode report within {a.timeout} s; logs in {la.logdir}", file=sys.stderr)
                return 1
        if a.keep and not stop_requested.is_set():
            print("services up; Ctrl-C stops them", file=sys.stderr)
            stop_requested.wait()
    finally:
        codes = la.stop()
        sub.undeclare()
        sub_cmd.undeclare()
        session.close()
    if not result:
        return 130 if stop_requested.is_set() else 1
    out = {"scenario": a.scenario, "method": a.method, "seed": a.seed, "eta": a.eta, "H": a.horizon,
           "clock": a.clock, "backend": a.backend, **{k: v for k, v in result.items() if k not in ("v", "kind")},
           "wall_s": time.monotonic() - t0, "exit_codes": codes,
           "planner_timings_ms": {n: {"p50": round(float(np.median(v)), 3), "p99": round(float(np.percentile(v, 99)), 3)}
                                  for n, v in sorted(timings.items())}}
    if a.json:
        print(json.dumps(out))
    else:
        print(f"scenario {a.scenario}  method {a.method}  seed {a.seed}  eta {a.eta}  H {a.horizon}  "
              f"({a.clock}, {len(ORDER)} services over Zenoh)")
        print(f"total cost C_total (eq. 20): {out['total_cost']:.2f}")
        print(f"mean tracking error: {out['tracking_error'] * 1000:.2f} mm")
        print(f"steps {out['steps']}, missed {out['missed']}, clipped {out['saturated_steps']}; "
              f"state->command p50 {out.get('latency_p50_ms', float('nan')):.2f} ms, "
              f"p99 {out.get('latency_p99_ms', float('nan')):.2f} ms; wall {out['wall_s']:.1f} s")
    bad = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT, 130)}
    if bad:
        print(f"darc up: unclean exit codes {bad}; logs in {la.logdir}", file=sys.stderr)
        return 1
    return 0


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", choices=("A", "B"), default="A")
    p.add_argument("--method", default="PO-HU")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eta", type=float, default=0.3)
    p.add_argument("--horizon", "-H", type=int, default=8)
    p.add_argument("--q", type=float, default=1500.0)
    p.add_argument("--backend", default="nominal", help="predictor backend: nominal, lstm, constant_velocity, hold")
    p.add_argument("--generator", default="cvae", help="sampler generator: cvae (refined), cvae-raw or nullspace")
    p.add_argument("--drift", choices=("add", "mean"), default=None,
                   help="DESIGN decision 6; default 'mean' with the LSTM backend, 'add' otherwise")
    p.add_argument("--no-speculate", action="store_true",
                   help="planner draws candidates only when a state arrives (no speculative draw for the next step)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--rate", type=float, default=0.0, help="realtime rate (Hz); default 1/dt")
    p.add_argument("--plant", choices=("kinematic", "pybullet"), default="pybullet")
    p.add_argument("--robot", default="fetch")
    p.add_argument("--config", default=None, help="TOML file with per-service tables")
    p.add_argument("--base-port", type=int, default=7450)
    p.add_argument("--trace", default=None, help="simulator writes per-step arrays to this .npz")
    p.add_argument("--record", default=None, metavar="FILE.rrd", help="record the episode for Rerun")
    p.add_argument("--spawn", action="store_true", help="stream the episode to a spawned Rerun viewer")
    p.add_argument("--logdir", default=None)
    p.add_argument("--timeout", type=float, default=0.0, help="give up after this many seconds (0: never)")
    p.add_argument("--keep", action="store_true", help="keep the services up after the episode until Ctrl-C")
    p.add_argument("--bridge", action="store_true",
                   help="a real robot: the ROS 2 bridge (rmw_zenoh) replaces the simulator; runs until Ctrl-C")
    p.add_argument("--secure", default=None, metavar="CERTS_DIR",
                   help="secure profile: mutual TLS + access control (certificates from 'darc certs')")
    p.add_argument("--json", action="store_true")
    p.add_argument("--verbose", action="store_true", help="services log to this terminal")
