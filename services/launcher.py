"""``darc up``: the whole system on one machine as separate processes (embedded default).

Every service is its own ``python -m services.<name>`` process and a Zenoh peer listening on
its own loopback port (``--base-port`` + offset) and connecting to the others; multicast
scouting is off and no router is needed. Before any process starts, the launcher resolves and
validates every service's configuration (``services.upconfig``) and writes it to one TOML file
that each service is started with. It joins the same network, waits for the simulator's
``episode`` report, prints it, and stops every process with SIGINT (SIGKILL after a grace
period). Topology: ``deploy/embedded.toml``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from proto import codec, keys
from services.domain.scenario import SCENARIOS
from services.runtime.config import ConfigError
from services.runtime.transport import CONNECT_RETRY, TransportConfig, loopback
from services.domain.candidates import LATE_CANDIDATES
from services.runtime.affinity import add_sched_args, one_blas_thread
from services.upconfig import SHORTCUTS, render, resolve

log = logging.getLogger(__name__)

ORDER = ("sampler", "predictor", "planner", "simulator")
OFFSET = {"simulator": 1, "predictor": 2, "sampler": 3, "planner": 4, "bridge": 5, "viz": 6, "launcher": 9}


def port_free(port: int) -> bool:
    """Whether a listener can bind ``port`` on 127.0.0.1 now. SO_REUSEADDR as Zenoh's listeners
    set it: the connections a finished ``darc up`` leaves in TIME_WAIT do not hold the port
    (without it, ``make run`` twice in a row failed the second time)."""
    import socket

    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _ephemeral_low(path: str = "/proc/sys/net/ipv4/ip_local_port_range") -> int:
    """The first port of the kernel's ephemeral (outgoing-connection) range; 32768 if unknown."""
    try:
        return max(int(open(path).read().split()[0]), 10020)
    except (OSError, ValueError, IndexError):
        return 32768


def free_base_port() -> int:
    """A base port whose block base+1..base+9 (every offset of the mesh) is free on loopback,
    for running several meshes side by side (tests, experiment episodes over the services).
    Drawn below the kernel's ephemeral range, so that no outgoing connection (a Zenoh session
    connecting, a Dask worker) can take a port of the block between this check and the bind."""
    rng = np.random.default_rng()
    top = min(_ephemeral_low(), 60000) - 10
    for _ in range(500):
        base = int(rng.integers(10000, top) // 10 * 10)
        if all(port_free(base + off) for off in range(1, 10)):
            return base
    raise RuntimeError("no free loopback port block")


def endpoints(base_port: int, name: str, names=ORDER) -> list[str]:
    """--listen / --connect flags of service ``name`` in the embedded mesh."""
    args = ["--listen", loopback(base_port + OFFSET[name])]
    for other in names:
        if other != name:
            args += ["--connect", loopback(base_port + OFFSET[other])]
    return args


def started_services(a: argparse.Namespace) -> tuple[str, ...]:
    """The processes of this ``darc up``, in start order (the viz first, so it sees step 0)."""
    viz = ("viz",) if getattr(a, "record", None) or getattr(a, "spawn", False) else ()
    plant = ("bridge",) if a.bridge else ("simulator",)
    return viz + ("sampler", "predictor", "planner") + plant


def service_env() -> dict:
    """This environment with one BLAS thread per service (``affinity.BLAS_THREADS``) unless set."""
    return one_blas_thread(dict(os.environ))


def check_ports(base_port: int, names) -> None:
    """Every listening port of the mesh free on loopback, or a ConfigError that says which."""
    for name in (*names, "launcher"):
        port = base_port + OFFSET[name]
        if not port_free(port):
            raise ConfigError(f"--base-port {base_port}: port {port} ({name}) on 127.0.0.1 is in use "
                              f"(another darc up?); choose a free block with --base-port N")


def viewer_notice(a: argparse.Namespace) -> None:
    """With --spawn where no viewer can open, say so before the episode (it runs unviewed)."""
    if getattr(a, "spawn", False):
        from services.viz.viewer import no_viewer_reason

        why = no_viewer_reason()
        if why:
            keep = "" if getattr(a, "record", None) else "; add --record FILE.rrd to keep it"
            print(f"darc up: --spawn: {why}: the episode runs without a live viewer{keep}", file=sys.stderr)


class Launcher:
    """Resolve the configuration, then start, watch and stop the service processes."""

    def __init__(self, a: argparse.Namespace):
        self.a = a
        self.procs: dict[str, subprocess.Popen] = {}
        self.order = started_services(a)
        self.configs = resolve(a, self.order)
        self.own_logdir = not a.logdir
        self.logdir = Path(a.logdir or tempfile.mkdtemp(prefix="darc-up-"))
        self.logdir.mkdir(parents=True, exist_ok=True)
        self.config_file = self.logdir / "darc-up.toml"
        self.config_file.write_text(render(self.configs))

    def start(self, name: str) -> subprocess.Popen:
        cmd = [sys.executable, "-m", f"services.{name}", "--config", str(self.config_file)]
        cmd += (["--secure", self.a.secure] if self.a.secure else []) + endpoints(self.a.base_port, name, self.order)
        err = None if self.a.verbose else open(self.logdir / f"{name}.log", "w")
        log.info("starting %s: %s", name, " ".join(cmd))
        p = subprocess.Popen(cmd, stdout=err or None, stderr=subprocess.STDOUT if err else None,
                             start_new_session=True, env=service_env())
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

    def cleanup(self) -> None:
        """Remove the log folder this launcher made (after a clean run)."""
        if self.own_logdir:
            shutil.rmtree(self.logdir, ignore_errors=True)


def up_namespace(**kw) -> argparse.Namespace:
    """The ``darc up`` arguments as if typed: only ``kw`` overrides the configuration."""
    p = argparse.ArgumentParser()
    add_args(p)
    a = p.parse_args([])
    valid = set(vars(a)) | set(SHORTCUTS)
    for k, v in kw.items():
        if k not in valid:
            raise ValueError(f"{k}: not a darc up option; expected one of {sorted(valid)}")
        setattr(a, k, v)
    return a


def bench_loop(rate: float = 100.0, seconds: float = 60.0, method: str = "PO-HU", base_port: int = 7450,
               generator: str = "nullspace", backend: str = "nominal", speculate: bool = True,
               plant: str = "physics", load: int = 0, config: str | None = None, stalls: bool = True, **sched) -> dict:
    """All services as processes, realtime simulator at ``rate``: state published -> command
    received latency and missed steps (``darc bench loop``). ``load`` busy processes at normal
    priority run beside them for the whole run; ``sched``: the control path's ``rt_priority``,
    ``nice``, ``cpus``, ``switch_interval`` (as ``darc up``); ``config``: a ``darc up --config``
    file (e.g. ``[planner] candidate_wait = 0.0`` to measure one setting against its default);
    ``stalls``: run the stall monitor beside them (:mod:`services.bench.stalls`), the machine's
    own late wake-ups in the result's ``stalls``."""
    import contextlib
    import io

    from services.bench.load import busy_load
    from services.bench.stalls import stall_monitor

    steps = int(round(rate * seconds))
    a = up_namespace(clock="realtime", rate=rate, steps=steps, method=method, base_port=base_port, json=True,
                     max_missed=1.0,  # the bench measures missed steps: it does not fail on them
                     generator=generator, backend=backend, speculate=speculate, plant=plant, timeout=seconds * 3 + 120,
                     config=config,
                     **{k: v for k, v in sched.items() if v is not None and v is not False})
    buf, limit = io.StringIO(), seconds * 3 + 180
    with contextlib.ExitStack() as stack:
        mon = stack.enter_context(stall_monitor(limit)) if stalls else None
        stack.enter_context(busy_load(load, limit))
        stack.enter_context(contextlib.redirect_stdout(buf))
        code = run(a)
    load_avg = os.getloadavg()[0]
    head = {"rate_hz": rate, "load": load, "loadavg_1min": round(load_avg, 2), "plant": plant, "method": method,
            "generator": generator, "backend": backend, "speculate": speculate,
            "sched": {k: v for k, v in sched.items() if v is not None and v is not False}, "config": config}
    res = json.loads(buf.getvalue()) if code == 0 else {"missed_at": []}
    head["stalls"] = _stall_summary(mon, 1.0 / rate, res["missed_at"])
    if code != 0:
        return {**head, "steps": 0, "missed": steps, "p50_ms": float("nan"), "p99_ms": float("nan"),
                "ok": False, "error": f"darc up exited {code}"}
    return {**head, "steps": res["steps"], "missed": res["missed_steps"], "missed_at": res["missed_at"], "p50_ms": res.get("latency_p50_ms"),
            "p99_ms": res.get("latency_p99_ms"),
            "late_candidate_steps": res.get("late_candidate_steps"), "degraded_steps": res.get("degraded_steps"),
            "total_cost": res.get("total_cost"), "planner_timings_ms": res.get("planner_timings_ms", {}), "ok": True}


def _stall_summary(mon, period_s: float, missed_at: list[dict]) -> dict | None:
    """The stall monitor's report against the control period (None without a monitor): its
    policy, counts (:func:`services.bench.stalls.summarise`), the ten longest stalls (s after
    the monitor's start) and, for each missed step listed, the longest stall in its window."""
    if mon is None:
        return None
    from services.bench.stalls import in_windows, summarise

    r = mon.report
    ev = np.asarray(r["events"], dtype=float).reshape(-1, 2)
    longest = ev[np.argsort(-ev[:, 1])][:10]
    pub = [m["published_s"] for m in missed_at]
    inside = in_windows(pub, ev, period_s) if pub else np.zeros(0)
    return {"policy": r["policy"], "late_listed": len(ev), **summarise(ev[:, 1], r["wakeups"], r["seconds"], period_s),
            "longest": [{"at_s": round(t - r["start"], 3), "late_ms": round(x * 1e3, 3)} for t, x in longest],
            "missed_listed": len(pub), "missed_with_stall_half_period": int(np.sum(inside >= period_s / 2)),
            "missed_stall_ms": [round(float(x) * 1e3, 3) for x in inside]}


def run_bridge(a: argparse.Namespace, la: "Launcher") -> int:
    """``darc up --bridge``: the services with the ROS 2 bridge in the simulator's place, until
    Ctrl-C (a real robot has no episode end)."""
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


class _Watch:
    """The launcher's Zenoh session: the episode report and the planner's per-step timings."""

    def __init__(self, a: argparse.Namespace, robot: str, steps: int):
        import zenoh

        self.done = threading.Event()
        self.result: dict = {}
        self.timings: dict[str, list[float]] = {}
        self.by_step: dict[int, dict] = {}  # step -> the planner's timings of its first command
        self.steps = steps
        self.late = 0  # commands planned without their (late) candidate set
        # The services start after this session and never connect to it: with Zenoh's default
        # retry (backing off to 4 s) it could join the simulator after a short episode's report
        # had gone out, and darc up then failed 'without an episode report'. It retries as
        # often as a session that listens nowhere.
        transport = TransportConfig(listen=(loopback(a.base_port + OFFSET["launcher"]),),
                                    connect=tuple(loopback(a.base_port + OFFSET[n]) for n in started_services(a)),
                                    secure=a.secure, identity="client", extra={"connect/retry": CONNECT_RETRY})
        self.session = zenoh.open(transport.to_zenoh())
        self.subs = [self.session.declare_subscriber(keys.episode(robot), self._on_episode),
                     self.session.declare_subscriber(keys.command(robot), self._on_command)]

    def _on_episode(self, sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), "episode")
        except Exception as exc:
            log.warning("bad episode report: %s", exc)
            return
        if msg.get("done") or msg["steps"] >= self.steps:
            self.result.update(msg)
            self.done.set()

    def _on_command(self, sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), "command")
        except Exception:
            return
        for name, ms in msg.get("timings", {}).items():
            self.timings.setdefault(name, []).append(ms)
        self.by_step.setdefault(int(msg["step"]), dict(msg.get("timings", {})))
        if msg.get("note", "").startswith(LATE_CANDIDATES) or f"; {LATE_CANDIDATES}" in msg.get("note", ""):
            self.late += 1

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


REPORT_GRACE_S = 2.0
"""Longest wait, once the simulator has exited, for its episode report to arrive: it has
published it by then (after waiting, ``report_wait``, for a subscriber, which may be another
session's, such as the viz's), so the report is in or on its way."""


def _wait_episode(a: argparse.Namespace, la: Launcher, w: _Watch, stop_requested: threading.Event) -> int | None:
    """Start the services and wait for the episode report; an exit code on failure, else None."""
    t0 = time.monotonic()
    for name in la.order:
        la.start(name)
    while not w.done.wait(0.2):
        dead = {n: p.returncode for n, p in la.procs.items() if p.poll() is not None and p.returncode != 0}
        if dead:
            print(f"darc up: service(s) exited early: {dead}; logs in {la.logdir}", file=sys.stderr)
            return 1
        if la.procs["simulator"].poll() is not None and not w.done.is_set():
            w.done.wait(REPORT_GRACE_S)  # returns as soon as the report is in
            if not w.result:
                print(f"darc up: the simulator ended without an episode report; logs in {la.logdir}", file=sys.stderr)
                return 1
        if a.timeout and time.monotonic() - t0 > a.timeout:
            print(f"darc up: no episode report within {a.timeout} s; logs in {la.logdir}", file=sys.stderr)
            return 1
    if a.keep and not stop_requested.is_set():
        print("services up; Ctrl-C stops them", file=sys.stderr)
        stop_requested.wait()
    if not stop_requested.is_set():
        viz_finish(la)
    return None


VIZ_FINISH_S = 120.0
"""Longest wait, after the episode report, for the viz to log its last steps and exit."""


def viz_finish(la: Launcher) -> None:
    """Let the viz, which stops by itself once the episode is recorded, finish before the stop
    (on a loaded machine it trails the episode; a SIGINT then a SIGKILL cut the recording short)."""
    p = la.procs.get("viz")
    if p is None:
        return
    try:
        p.wait(timeout=VIZ_FINISH_S)
    except subprocess.TimeoutExpired:
        log.warning("viz still recording %.0f s after the episode: stopping it", VIZ_FINISH_S)


def _missed_at(late, by_step: dict[int, dict]) -> list[dict]:
    """The episode report's ``late`` rows (L, 3) as the summary's ``missed_at``, each with the
    planner's timings of the command that answered it (``planner_ms``, None: none arrived)."""
    if late is None:
        return []
    return [{"step": int(k), "published_s": float(t), "latency_ms": None if ms < 0 else round(float(ms), 3),
             "planner_ms": by_step.get(int(k))}
            for k, t, ms in np.asarray(late, dtype=float).reshape(-1, 3)]


def _report(a: argparse.Namespace, la: Launcher, w: _Watch, wall: float, codes: dict) -> dict:
    """Print the episode summary (the keys of ``darc run --json``: services/domain/summary.py)."""
    from services.domain.summary import cell_name, episode_summary, summary_lines

    sim, pl, r = la.configs["simulator"], la.configs["planner"], w.result
    timings = {n: {"p50": round(float(np.median(v)), 3), "p99": round(float(np.percentile(v, 99)), 3)}
               for n, v in sorted(w.timings.items())}
    backend = la.configs["predictor"].backend
    total = w.timings.get("total") or [float("nan")]
    out = episode_summary(runner="up", scenario=sim.scenario, cell=cell_name(sim.scenario, backend), predictor=backend,
                          plant=sim.plant, clock=sim.clock, method=pl.method, variant=pl.variant, seed=sim.seed,
                          eta=sim.eta, H=pl.H, q_weight=pl.q_weight, steps=r["steps"], total_cost=r["total_cost"],
                          tracking_error_m=r["tracking_error"], saturated_steps=r["saturated_steps"],
                          exceeded_steps=None, missed_steps=r["missed"], degraded_steps=r.get("degraded_steps", 0),
                          late_candidate_steps=w.late, missed_at=_missed_at(r.get("late"), w.by_step),
                          plan_p50_ms=float(np.median(total)), plan_p99_ms=float(np.percentile(total, 99)),
                          latency_p50_ms=r.get("latency_p50_ms"), latency_p99_ms=r.get("latency_p99_ms"),
                          planner_timings_ms=timings, contacts=r.get("contacts"), exit_codes=codes, wall_s=wall)
    print(json.dumps(out) if a.json else "\n".join(summary_lines(out)))
    return out


def run(a: argparse.Namespace) -> int:
    """``darc up``: resolve and validate the configuration (ConfigError before any process
    starts), then run one episode (or the bridge until Ctrl-C)."""
    la = Launcher(a)
    if a.print_config:
        print(la.config_file.read_text(), end="")
        la.cleanup()
        return 0
    check_ports(a.base_port, la.order)
    viewer_notice(a)
    if a.bridge:
        return run_bridge(a, la)
    stop_requested = threading.Event()

    def on_signal(*_):
        stop_requested.set()
        w.done.set()

    w = _Watch(a, la.configs["simulator"].robot, la.configs["simulator"].steps)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    t0 = time.monotonic()
    try:
        failed = _wait_episode(a, la, w, stop_requested)
    finally:
        codes = la.stop()
        w.close()
    if failed is not None:
        return failed
    if not w.result:
        return 130 if stop_requested.is_set() else 1
    _report(a, la, w, time.monotonic() - t0, codes)
    from services.simulator.loop import missed_failure

    failed = missed_failure(w.result, la.configs["simulator"].max_missed)
    if failed:  # the simulator exits 3 for it as well
        print(f"darc up: {failed}; logs in {la.logdir}", file=sys.stderr)
        return 3
    bad = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT, 130)}
    if bad:
        print(f"darc up: unclean exit codes {bad}; logs in {la.logdir}", file=sys.stderr)
        return 1
    la.cleanup()
    return 0


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 but found {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 but found {text!r}")
    return v


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0 but found {text!r}") from None
    if not (v >= 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0 but found {text!r}")
    return v


def _episode_args(p: argparse.ArgumentParser) -> None:
    """Flags that set service fields (services.upconfig.SHORTCUTS); absent unless typed."""
    from services.planner.core import METHODS, VARIANTS
    from services.predictor.forecast import BACKENDS
    from services.sampler.generators import GENERATORS

    S = argparse.SUPPRESS
    g = p.add_argument_group("episode (each flag overrides the --config file; defaults: the services' own)")
    g.add_argument("--scenario", choices=SCENARIOS, default=S, help="trajectory (default A)")
    g.add_argument("--method", choices=tuple(METHODS), default=S, help="planner method of Table 3 (default PO-HU)")
    g.add_argument("--variant", choices=tuple(VARIANTS), default=S,
                   help="planner variant: darc (default: pose changes priced and spread, joint limits seen) "
                        "or paper (Algorithm 1 as printed; the paper-reproduction tables)")
    g.add_argument("--steps", type=_positive_int, default=S, help="control steps T (default 500)")
    g.add_argument("--seed", type=int, default=S, help="episode seed: human disturbance and candidate draws (default 0)")
    g.add_argument("--eta", type=_nonneg_float, default=S, help="disturbance strength (default 0.3)")
    g.add_argument("--horizon", "-H", type=_positive_int, default=S, help="planning horizon H (default 8)")
    g.add_argument("--q", type=_nonneg_float, default=S, help="tracking weight: Q = q I6 (default 1500)")
    g.add_argument("--backend", choices=BACKENDS, default=S,
                   help="predictor backend (default nominal: the known path, the paper's N experiments)")
    g.add_argument("--generator", choices=GENERATORS, default=S,
                   help="sampler's candidates: cvae (refined, default), cvae-raw (the paper's) or nullspace")
    g.add_argument("--drift", choices=("add", "mean"), default=S,
                   help="drift of the reference: add (the paper's: D alpha per step) or mean (the forecast is the mean "
                        "path); docs/DECISIONS.md section 6; default 'mean' with the LSTM backend, 'add' otherwise")
    g.add_argument("--no-speculate", dest="speculate", action="store_false", default=S,
                   help="planner draws candidates only when a state arrives (no speculative draw for the next step)")
    g.add_argument("--clock", choices=("lockstep", "realtime"), default=S,
                   help="lockstep (deterministic, default) or realtime (wall clock at --rate)")
    g.add_argument("--rate", type=_nonneg_float, default=S, help="realtime rate in Hz (default 1/dt)")
    g.add_argument("--plant", choices=("physics", "kinematic"), default=S,
                   help="physics (pybullet dynamics, default) or kinematic (exact eq. (2), the paper's tables)")
    g.add_argument("--latency", type=int, default=S, help="physics plant: actuation latency in periods (default 0)")
    g.add_argument("--encoder-noise", dest="encoder_noise", type=_nonneg_float, default=S,
                   help="physics plant: joint-encoder noise std in rad (default 0), seeded by --seed")
    g.add_argument("--max-missed", dest="max_missed", type=_nonneg_float, default=S,
                   help="the episode fails (exit 3) when more than this fraction of its steps is missed (default 0.5)")
    g.add_argument("--robot", default=S, help="robot key prefix (default fetch)")
    g.add_argument("--trace", default=S, metavar="FILE.npz", help="simulator writes per-step arrays to this file")
    g.add_argument("--record", default=S, metavar="FILE.rrd", help="record the episode for Rerun (starts the viz service)")
    g.add_argument("--spawn", action="store_true", default=S, help="stream the episode to a spawned Rerun viewer")
    r = p.add_argument_group("scheduling of the control path: simulator or bridge, planner, sampler, predictor "
                             "(docs/REALTIME.md)")
    add_sched_args(r, default=S)


def add_args(p: argparse.ArgumentParser) -> None:
    _episode_args(p)
    p.add_argument("--config", default=None, metavar="FILE",
                   help="TOML file: [episode] for shared fields, [<service>] tables (deploy/embedded.toml)")
    p.add_argument("--print-config", action="store_true", help="print the resolved configuration of every service and exit")
    p.add_argument("--base-port", type=int, default=7450, help="the mesh listens on base+1..base+9 on loopback (default 7450)")
    p.add_argument("--logdir", default=None, help="service logs here (default: a temporary folder, removed after a clean run)")
    p.add_argument("--timeout", type=_nonneg_float, default=0.0, help="give up after this many seconds (0: never)")
    p.add_argument("--keep", action="store_true", help="keep the services up after the episode until Ctrl-C")
    p.add_argument("--bridge", action="store_true",
                   help="a real robot: the ROS 2 bridge (rmw_zenoh) replaces the simulator; runs until Ctrl-C")
    p.add_argument("--secure", default=None, metavar="CERTS_DIR",
                   help="secure profile: mutual TLS + access control (certificates from 'darc certs')")
    p.add_argument("--json", action="store_true", help="print the episode report as one JSON object")
    p.add_argument("--verbose", action="store_true", help="services log to this terminal")
