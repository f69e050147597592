"""The services as real processes over real Zenoh on loopback: determinism of a lockstep
episode against the in-process run, the plan queryable (msgpack and JSON), health and
liveliness, graceful stop, and a router/client deployment on a second local endpoint."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from services.client import PlanError, PlannerClient
from services.domain.robot import FetchModel
from services.runtime.transport import TransportConfig, loopback
from services.launcher import OFFSET, endpoints, free_base_port
from services.planner.core import Planner, PlannerConfig
from services.domain.scenario import THETA_GIVEN
from services.inprocess import EpisodeConfig, run_episode
from tests.events import Inbox, Tokens, matched, until

PY = sys.executable


def start(name: str, base: int, *extra: str, names=("sampler", "predictor", "planner", "simulator")) -> subprocess.Popen:
    cmd = [PY, "-m", f"services.{name}", *extra, *endpoints(base, name, names)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def stop(p: subprocess.Popen, timeout: float = 10.0) -> int:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        raise AssertionError(f"{p.args[2]} did not stop on SIGINT within {timeout} s")


def stop_all(procs) -> dict:
    """Stop every process (SIGINT, then SIGKILL); return their exit codes, killed ones as None."""
    codes = {}
    for name, p in procs.items():
        try:
            codes[name] = stop(p)
        except AssertionError:
            codes[name] = None
    return codes


def wait_alive(client: PlannerClient, names, timeout: float = 60.0) -> None:
    """Block until the liveliness tokens of ``names`` reach the client's own session (each
    service declares its token once its subscriptions and queryables are in place)."""
    tokens = Tokens(client.session)
    try:
        tokens.wait_all(names, timeout)
    finally:
        tokens.sub.undeclare()


@pytest.mark.parametrize("method, backend, H, variant", [("PO-HU", "nominal", 8, "darc"), ("pPO-HU", "nominal", 8, "darc"),
                                                          ("PO-HU", "lstm", 4, "darc"), ("PO-HU", "nominal", 8, "paper")])
def test_lockstep_episode_over_services_equals_in_process(tmp_path, method, backend, H, variant):
    base = free_base_port()
    trace = tmp_path / "trace.npz"
    out = subprocess.run([PY, "-m", "darc.cli", "up", "--steps", "40", "--seed", "3", "--method", method,
                          "--variant", variant, "--backend", backend, "-H", str(H), "--plant", "kinematic",
                          "--base-port", str(base), "--trace", str(trace), "--json", "--timeout", "120",
                          "--logdir", str(tmp_path / "logs")],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr + "".join(p.read_text() for p in (tmp_path / "logs").glob("*.log"))
    res = json.loads(out.stdout)
    pc = PlannerConfig(method=method, H=H, drift="mean" if backend == "lstm" else "add", variant=variant)
    ref = run_episode(EpisodeConfig(scenario="A", steps=40, seed=3, planner=pc, predictor=backend))
    tr = np.load(trace)
    assert res["steps"] == 40 and res["missed_steps"] == 0 and res["degraded_steps"] == 0
    np.testing.assert_allclose(tr["u_applied"], ref.u, rtol=0, atol=1e-9)
    assert abs(res["total_cost"] - ref.total_cost) <= 1e-9 * max(1.0, ref.total_cost)
    assert abs(res["tracking_error_m"] - ref.tracking_error) < 1e-9
    assert all(c == 0 for c in res["exit_codes"].values())


@pytest.fixture(scope="module")
def planner_services():
    base = free_base_port()
    names = ("sampler", "predictor", "planner")
    procs = {n: start(n, base, names=names) for n in names}
    client = PlannerClient(robot="fetch", connect=[loopback(base + OFFSET[n]) for n in names], timeout=5.0)
    try:
        wait_alive(client, names)
        yield client, procs
    finally:
        client.close()
        codes = stop_all(procs)
        assert codes == {n: 0 for n in names}, codes


def reference_window(H=8):
    s0 = FetchModel().fk(np.array(THETA_GIVEN))
    return s0 + np.linspace(0, 0.05, H + 1)[:, None] * np.array([1.0, 0.5, 0.2, 0, 0, 0])


def test_plan_queryable_msgpack_equals_in_process(planner_services):
    client, _ = planner_services
    rng = np.random.default_rng(0)
    theta0 = np.array(THETA_GIVEN)
    cand = theta0 + rng.normal(0, 0.02, (7, 8))
    win = reference_window()
    rep = client.plan(id="t1", theta0=theta0, base=[0.1, -0.2, 0.0], reference=win, candidates=cand, method="PO-HU")
    ref = Planner(PlannerConfig(method="PO-HU")).plan(theta0, np.array([0.1, -0.2]), win, candidates=cand)
    assert rep["id"] == "t1" and rep["index"] == ref.index
    np.testing.assert_allclose(rep["J_star"], ref.J_star, rtol=1e-12)
    np.testing.assert_allclose(rep["u"], ref.u, rtol=1e-12, atol=1e-12)
    assert rep["u_seq"].shape == (8, 9)
    # defaults: H and method of the planner's config, candidates from the sampler
    rep2 = client.plan(theta0=theta0, base=[0.0, 0.0, 0.0], reference=reference_window(8), H=8)
    assert rep2["method"] == "PO-HU" and len(rep2["J_star"]) == 21  # theta0 + 20 from the sampler


def test_plan_queryable_json_and_errors(planner_services):
    client, _ = planner_services
    theta0 = list(THETA_GIVEN)
    win = reference_window(4).tolist()
    rep = client.plan_json({"theta0": theta0, "base": [0, 0, 0], "reference": win, "H": 4, "method": "NPO-HU"})
    assert rep["kind"] == "plan_reply" and len(rep["u"]) == 9 and len(rep["u_seq"]) == 4
    bad = client.plan_json({"theta0": theta0[:3], "base": [0, 0, 0]})
    assert bad["kind"] == "error" and "plan_request.theta0: expected shape (8,) but found (3,)" in bad["error"]
    nan = client.plan_json('{"theta0": [0,0,0,0,0,0,0,0], "base": [0, 0, 1e999]}')  # JSON Infinity
    assert nan["kind"] == "error"
    with pytest.raises(ValueError, match="reference: expected shape"):  # checked before sending
        client.plan(theta0=np.array(THETA_GIVEN), base=np.zeros(3), reference=reference_window(3), H=8)
    with pytest.raises(PlanError, match=r"reference: expected shape \(9, 6\) for H = 8"):  # by the planner's default H
        client.plan(theta0=np.array(THETA_GIVEN), base=np.zeros(3), reference=reference_window(3))
    h = client.health("planner")
    assert h["rejected"] >= 3 and h["rejected_by_reason"].get("shape", 0) >= 1 and "expected" in h["last_error"]


def test_health_and_liveliness(planner_services):
    client, _ = planner_services
    assert {"planner", "predictor", "sampler"} <= set(client.alive())
    for name in ("planner", "predictor", "sampler"):
        h = client.health(name)
        assert h["service"] == name and h["version"] and h["uptime_s"] > 0 and h["state"] in ("ok", "degraded")


def test_cli_plan_command(planner_services):
    client, procs = planner_services
    base_eps = [a for i, a in enumerate(procs["planner"].args) if i and procs["planner"].args[i - 1] == "--listen"]
    req = json.dumps({"theta0": list(THETA_GIVEN), "base": [0, 0, 0], "reference": reference_window(2).tolist(),
                      "H": 2, "method": "NPO-NHU"})
    out = subprocess.run([PY, "-m", "darc.cli", "plan", "--json", req, "--connect", base_eps[0]],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["kind"] == "plan_reply" and rep["method"] == "NPO-NHU" and len(rep["J_star"]) == 1


def port_open(port: int) -> bool:
    """True once something accepts TCP connections on 127.0.0.1:``port``."""
    import socket

    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def test_router_and_clients_on_a_second_endpoint(tmp_path):
    """deploy/zenoh/router.json5 + client.json5: a router on its own endpoint, sampler and
    planner as Zenoh clients of it, a plan query through the router."""
    port = free_base_port() + 7
    router = subprocess.Popen([PY, "-m", "services.runtime.router", "--zenoh-config", "deploy/zenoh/router.json5",
                               "--listen", loopback(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    procs = []
    try:
        until(lambda: port_open(port), 30, f"the router listening on port {port}")
        for name in ("sampler", "planner"):
            procs.append(subprocess.Popen([PY, "-m", f"services.{name}", "--zenoh-config", "deploy/zenoh/client.json5",
                                           "--connect", loopback(port)], stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL, start_new_session=True))
        tc = TransportConfig(zenoh_config="deploy/zenoh/client.json5", connect=(loopback(port),))
        with PlannerClient(transport=tc, timeout=5.0) as client:
            wait_alive(client, ("sampler", "planner"))
            rep = client.plan(theta0=np.array(THETA_GIVEN), base=np.zeros(3), reference=reference_window(8))
            assert len(rep["J_star"]) == 21
    finally:
        codes = [stop(p) for p in procs]
        stop(router)
    assert codes == [0, 0]


def test_realtime_deadman_stops_the_robot(tmp_path):
    """Realtime clock: a command source that stops mid-episode; within 2 periods the simulator
    applies zero velocity. The test's session stands in for the planner: it declares its state
    subscriber, then the planner's liveliness token, which the simulator waits for before step 0
    (so no step window: however late the session comes up, it gets step 0). It answers the first
    20 states it receives and then falls silent."""
    import zenoh

    from proto import codec, keys
    from proto.schema import SCHEMA_VERSION

    base = free_base_port()
    trace = tmp_path / "rt.npz"
    port = base + OFFSET["simulator"]
    sim = subprocess.Popen([PY, "-m", "services.simulator", "--clock", "realtime", "--rate", "20", "--steps", "60",
                            "--wait-for", "planner", "--plant", "kinematic", "--trace", str(trace), "--max-missed", "1",
                            "--listen", loopback(port)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    session = zenoh.open(TransportConfig(connect=(loopback(port),)).to_zenoh())
    pub = session.declare_publisher(keys.command("fetch"))
    u = [0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    theta = list(THETA_GIVEN)
    answered: list[int] = []

    def on_state(msg):
        if len(answered) < 20:  # then the 'planner' dies
            answered.append(msg["step"])
            pub.put(codec.encode({"v": SCHEMA_VERSION, "kind": "command", "step": msg["step"], "t": msg["t"], "u": u,
                                  "theta_bar": theta, "J_star": 0.0, "method": "NPO-HU"}))

    states = Inbox(session, keys.state("fetch"), "robot_state", on_msg=on_state)
    token = session.liveliness().declare_token(keys.alive("fetch", "planner"))
    try:
        out, _ = sim.communicate(timeout=120)
    finally:
        token.undeclare()
        states.close()
        session.close()
    assert sim.returncode == 0, out
    assert answered == list(range(20)), f"the first states reached the stand-in planner as {answered}"
    tr = np.load(trace)
    ua = tr["u_applied"]
    assert len(ua) == 60
    moving = np.flatnonzero(np.abs(ua[:, 0]) > 0)
    assert len(moving) >= 10, f"only {len(moving)} of 20 commands applied: {moving}"
    assert moving.max() <= 21, moving  # nothing applied beyond 2 periods after the last command (step 19)
    assert np.all(ua[22:] == 0.0)


def test_plan_load_no_lost_or_mismatched_replies():
    """darc bench plan-load's machinery at a modest rate: every query answered by its own reply."""
    from services.bench.plan_load import bench_plan_load

    res = bench_plan_load(clients=2, rate=100.0, seconds=3.0, base_port=free_base_port())
    assert res["sent"] >= 290
    assert res["mismatched"] == 0 and res["errors"] == 0 and res["lost"] == 0, res
    assert res["answered"] == res["sent"]


def test_up_with_the_bridge_in_the_simulators_place(tmp_path):
    """darc up --bridge starts the services with the ROS 2 bridge instead of the simulator and
    stops them all on SIGINT."""
    base = free_base_port()
    p = subprocess.Popen([PY, "-m", "darc.cli", "up", "--bridge", "--base-port", str(base), "--logdir", str(tmp_path)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        with PlannerClient(connect=[loopback(base + OFFSET[n]) for n in ("planner", "bridge")], timeout=3.0) as c:
            wait_alive(c, ("bridge", "planner", "sampler", "predictor"), timeout=60)
            assert "simulator" not in c.alive()
    finally:
        assert stop(p, timeout=30) == 0
    assert (tmp_path / "bridge.log").exists() and not (tmp_path / "simulator.log").exists()


def test_queryable_overflow_answers_an_error():
    """A query that finds the queue full is answered at once with an ``error`` reply (reason
    ``overflow``) and counted in health; the queries that were queued are all served."""
    import threading

    import zenoh

    from proto import codec
    from services.runtime.service import Service

    base = free_base_port()
    entered, release = threading.Event(), threading.Event()

    def slow(msg):
        entered.set()
        release.wait(10.0)
        return "candidate_reply", {"id": msg["id"], "theta": np.zeros((1, 8)), "pose_error": np.zeros(1),
                                   "fallback": True, "note": ""}

    with Service("sampler", "fetch", TransportConfig(listen=(loopback(base),))) as svc:
        svc.queryable("darc/fetch/test/slow", "candidate_request", slow, workers=1, maxsize=2)
        with zenoh.open(TransportConfig(connect=(loopback(base),)).to_zenoh()) as s:
            matched(s.declare_querier("darc/fetch/test/slow"), 30, "the slow queryable")
            req = codec.encode({"v": 1, "kind": "candidate_request", "id": "q", "theta0": np.zeros(8), "k": 1})
            handlers = [s.get("darc/fetch/test/slow", payload=req, timeout=15.0)]
            assert entered.wait(10.0), "the worker never took the first query"
            for _ in range(5):  # 1 in the worker, 2 queued, 3 overflow
                handlers.append(s.get("darc/fetch/test/slow", payload=req, timeout=15.0))
            until(lambda: svc.health()["rejected"] >= 3, 10, "3 queries refused")
            release.set()
            ok, overflow = 0, 0
            for h in handlers:
                for reply in h:
                    if reply.ok is not None:
                        ok += 1
                    else:
                        err = codec.decode(reply.err.payload.to_bytes(), "error")
                        overflow += err["reason"] == "overflow"
        health = svc.health()
    assert (ok, overflow) == (3, 3)
    assert health["rejected_by_reason"] == {"overflow": 3.0}


def test_latest_only_subscription_hands_over_the_newest_sample():
    """With ``latest_only`` a slow handler gets the newest waiting sample, never a stale one;
    every replaced sample is counted as ``superseded``, and nothing else is lost."""
    import threading

    import zenoh

    from proto import codec
    from services.runtime.service import Service

    base = free_base_port()
    seen, first = [], threading.Event()
    release = threading.Event()

    def slow(msg):
        seen.append(msg["step"])
        first.set()
        release.wait(60.0)

    # Zenoh runs each subscriber's callback on its own thread, so no other subscriber (nor a
    # marker on another key) can tell when this one has had a sample: the test counts the
    # latest-only subscription's own callbacks instead, through a wrapped session
    arrived, cv = [0], threading.Condition()

    class Counting:
        def __init__(self, session):
            self._s = session

        def __getattr__(self, name):
            return getattr(self._s, name)

        def declare_subscriber(self, key, callback):
            def counted(sample):
                callback(sample)
                with cv:
                    arrived[0] += 1
                    cv.notify_all()
            return self._s.declare_subscriber(key, counted)

    with Service("planner", "fetch", TransportConfig(listen=(loopback(base),))) as svc:
        session, svc.session = svc.session, Counting(svc.session)
        svc.subscribe("darc/fetch/test/state", "human_pose", slow, latest_only=True)
        svc.session = session
        with zenoh.open(TransportConfig(connect=(loopback(base),)).to_zenoh()) as s:
            # BLOCK: none of the samples is dropped on its way (DROP, the default, may be)
            pub = s.declare_publisher("darc/fetch/test/state", congestion_control=zenoh.CongestionControl.BLOCK)
            matched(pub, 30, "the latest-only subscriber")

            def put(k):
                pub.put(codec.encode({"v": 1, "kind": "human_pose", "step": k, "t": 0.0, "pose": np.zeros(6)}))

            put(0)
            assert first.wait(5.0)
            for k in range(1, 11):  # the handler is busy with step 0 meanwhile
                put(k)
            pub.put(b"\x93not a map")  # rejected by its own reason, not as superseded
            with cv:
                assert cv.wait_for(lambda: arrived[0] == 12, 30), f"{arrived[0]} of 12 samples arrived"
            release.set()
            until(lambda: svc.health()["rejected"] >= 10, 60, "the 10 older samples checked")
        health = svc.health()
    assert seen == [0, 10]
    assert health["rejected_by_reason"] == {"superseded": 9.0, "decode": 1.0}
    assert health["msgs_in"] == 11  # all valid; 9 of them replaced while waiting


def test_wait_matching_sees_a_late_subscriber():
    """A publisher's ``wait_matching`` is False while nobody subscribes and True once a
    subscriber in another session appears while it waits; the simulator's sliced wait for one
    (before its episode report) ends at once on a stop request."""
    import threading

    import zenoh

    from services.runtime.service import Service
    from services.simulator.service import wait_subscriber

    base = free_base_port()
    with Service("simulator", "fetch", TransportConfig(listen=(loopback(base),))) as svc:
        put = svc.publisher("darc/fetch/test/report", "episode", express=False)
        assert put.wait_matching(0.05) is False
        got, started = [], threading.Event()

        def waiter() -> None:
            started.set()
            got.append(put.wait_matching(30.0))

        t = threading.Thread(target=waiter)
        t.start()
        assert started.wait(10.0)
        with zenoh.open(TransportConfig(connect=(loopback(base),)).to_zenoh()) as s:
            sub = s.declare_subscriber("darc/fetch/test/report", lambda sample: None)
            t.join(60.0)
            assert wait_subscriber(svc, put, 30.0)
            sub.undeclare()
        svc.stop()

        class Unasked:
            def wait_matching(self, timeout):
                raise AssertionError("a stopping simulator waited for a subscriber")

        assert wait_subscriber(svc, Unasked(), 3600.0) is False
    assert got == [True]
