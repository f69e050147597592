"""Exposure and health with real processes: a tool session (PlannerClient, ``darc health``)
connects only and listens nowhere; services started as the embedded mesh listen on loopback
only (the listening sockets of each process, read from /proc/<pid>/net/tcp{,6}); a wildcard
health query gets one reply per service; and the planner's plan queryable (and the sampler's
candidates queryable) refuses out-of-limit requests with the contract's reasons, never
``handler``."""

from __future__ import annotations

import ipaddress
import json
import os
import subprocess

import numpy as np
import pytest
import zenoh

from proto import codec, keys
from services.client import PlannerClient
from services.domain.scenario import THETA_GIVEN
from services.launcher import OFFSET
from services.runtime.transport import TransportConfig, add_transport_args, loopback, transport_from_args
from tests.test_faults import Tokens, launch
from tests.test_services import PY, free_base_port, reference_window, stop_all

NAMES = ("sampler", "predictor", "planner")
CLIENT = """
import json, sys
from services.client import PlannerClient
c = PlannerClient(connect=sys.argv[1:], timeout=5.0)
print(json.dumps(sorted(c.health_all())), flush=True)
sys.stdin.readline()
"""
DEFAULT_PEER = """
import json, sys, zenoh
conf = zenoh.Config()
conf.insert_json5("connect/endpoints", json.dumps(sys.argv[1:]))
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
print("open", flush=True)
sys.stdin.readline()
"""


def _address(hexaddr: str) -> str:
    host, port = hexaddr.split(":")
    raw = bytes.fromhex(host)
    raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))  # little-endian words
    ip = ipaddress.ip_address(raw)
    return f"{ip}:{int(port, 16)}"


def listening(pid: int) -> list[str]:
    """The TCP addresses process ``pid`` listens on: its socket inodes (/proc/<pid>/fd)
    matched against the LISTEN entries (state 0A) of /proc/<pid>/net/tcp and tcp6."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    for table in ("tcp", "tcp6"):
        with open(f"/proc/{pid}/net/{table}") as fh:
            next(fh)
            for line in fh:
                f = line.split()
                if f[3] == "0A" and f[9] in inodes:
                    out.append(_address(f[1]))
    return sorted(out)


def child(code: str, *argv: str) -> tuple[subprocess.Popen, str]:
    """A Python child running ``code``; returns it and its first line of output (it is ready)."""
    p = subprocess.Popen([PY, "-c", code, *argv], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    return p, p.stdout.readline().strip()


def end(p: subprocess.Popen) -> None:
    p.stdin.close()
    p.wait(timeout=30)


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    logs = tmp_path_factory.mktemp("logs")
    base = free_base_port()
    procs = {n: launch(n, base, log=logs / f"{n}.log") for n in NAMES}
    eps = tuple(loopback(base + OFFSET[n]) for n in NAMES)
    session = zenoh.open(TransportConfig(connect=eps).to_zenoh())
    tokens = Tokens(session)
    try:
        for n in NAMES:
            tokens.wait(n, True, 120)
        yield procs, eps
    finally:
        session.close()
        codes = stop_all(procs)
        assert codes == {n: 0 for n in NAMES}, codes


def test_the_embedded_default_listens_on_loopback_and_a_client_nowhere():
    import argparse

    p = argparse.ArgumentParser()
    add_transport_args(p)
    for name in ("planner", "simulator", "sampler", "predictor"):
        conf = transport_from_args(p.parse_args([]), name).to_zenoh()
        eps = json.loads(conf.get_json("listen/endpoints"))
        assert len(eps) == 1 and eps[0].startswith("tcp/127.0.0.1:"), (name, eps)
    client = json.loads(TransportConfig(connect=("tcp/127.0.0.1:7454",)).to_zenoh().get_json("listen/endpoints"))
    assert client == []


def test_a_tool_session_listens_nowhere_and_services_only_on_loopback(mesh):
    procs, eps = mesh
    c, names = child(CLIENT, *eps)
    try:
        assert json.loads(names) == sorted(NAMES)  # connected, and working
        assert listening(c.pid) == []
    finally:
        end(c)
    ref, line = child(DEFAULT_PEER, *eps)  # the check sees a listening socket when there is one
    try:
        assert line == "open" and listening(ref.pid), "a default Zenoh peer should listen (tcp/[::]:0)"
    finally:
        end(ref)
    for n, p in procs.items():
        socks = listening(p.pid)
        assert socks and all(s.startswith("127.0.0.1:") for s in socks), (n, socks)


def test_a_wildcard_health_query_is_answered_by_every_service(mesh):
    procs, eps = mesh
    with PlannerClient(connect=eps, timeout=5.0) as c:
        replies = list(c.session.get(keys.health("fetch", "*"), consolidation=zenoh.ConsolidationMode.NONE,
                                     timeout=5.0))
        every = c.health_all()
    got = sorted(str(r.ok.key_expr) for r in replies)
    assert got == sorted(keys.health("fetch", n) for n in NAMES)
    assert sorted(every) == sorted(NAMES) and all(every[n]["service"] == n for n in NAMES)
    out = subprocess.run([PY, "-m", "darc.cli", "health", *(a for e in eps for a in ("--connect", e))],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    health = json.loads(out.stdout)
    assert sorted(health) == sorted(NAMES) and all(h["service"] == n for n, h in health.items())


def test_the_plan_queryable_names_the_contract_reason(mesh):
    procs, eps = mesh
    theta0 = list(THETA_GIVEN)
    ok = {"theta0": theta0, "base": [0, 0, 0], "reference": reference_window(8).tolist()}
    bad_theta = theta0[:1] + [1.7] + theta0[2:]
    cases = {
        "H without reference": {"theta0": theta0, "base": [0, 0, 0], "H": 2_000_000},
        "theta0 past a limit": ok | {"theta0": bad_theta},
        "candidate past a limit": ok | {"candidates": [bad_theta]},
        "heading mismatch": ok | {"base": [0, 0, 0.5]},
        "Q not PSD": ok | {"Q": (-np.eye(6)).tolist()},
        "Sigma not PSD": ok | {"Sigma": (-np.eye(3)).tolist()},
    }
    with PlannerClient(connect=eps, timeout=10.0) as c:
        before = c.health("planner")["rejected_by_reason"]
        reasons = {what: c.plan_json(req).get("reason") for what, req in cases.items()}
        big = json.dumps(ok)[:-1] + ', "kappa": ' + "9" * 400 + "}"
        reasons["400-digit integer"] = c.plan_json(big).get("reason")
        assert c.plan_json(ok)["kind"] == "plan_reply"
        after = c.health("planner")["rejected_by_reason"]
    assert reasons == {what: "range" for what in reasons}, reasons
    assert after.get("handler", 0) == before.get("handler", 0)
    assert after["range"] - before.get("range", 0) == len(reasons)


def test_the_candidates_queryable_refuses_k_beyond_a_reply(mesh):
    procs, eps = mesh
    req = codec.encode({"v": 1, "kind": "candidate_request", "id": "big", "theta0": np.array(THETA_GIVEN), "k": 10**9},
                       "candidate_request")
    with PlannerClient(connect=eps, timeout=10.0) as c:
        replies = list(c.session.get(keys.candidates("fetch"), payload=req, timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is None
    err = codec.decode(replies[0].err.payload.to_bytes(), "error")
    assert err["reason"] == "range" and err["id"] == "big"
    assert "candidate_request.k: expected 1 <= k <= 1024 but found 1000000000" in err["error"]
