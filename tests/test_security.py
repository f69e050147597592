"""Secure profile with real processes: mutual TLS from 'darc certs' and access control. An
authenticated but unauthorised session's commands are never delivered; the planner's are; any
client may query health; a session without a certificate cannot connect."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import zenoh

from proto import codec, keys
from proto.schema import SCHEMA_VERSION
from services.runtime.transport import TransportConfig, loopback
from services.domain.scenario import THETA_GIVEN
from tests.test_services import PY, free_base_port


def command(step: int, v: float) -> bytes:
    return codec.encode({"v": SCHEMA_VERSION, "kind": "command", "step": step, "t": 0.1 * step,
                         "u": [v, 0, 0, 0, 0, 0, 0, 0, 0], "theta_bar": list(THETA_GIVEN), "J_star": 0.0,
                         "method": "NPO-HU"})


def test_mtls_and_access_control(tmp_path):
    certs = tmp_path / "certs"
    assert subprocess.run([PY, "-m", "darc.cli", "certs", "--out", str(certs)], capture_output=True).returncode == 0
    port = free_base_port() + 1
    trace = tmp_path / "trace.npz"
    sim = subprocess.Popen([PY, "-m", "services.simulator", "--secure", str(certs), "--clock", "realtime", "--rate", "20",
                            "--steps", "80", "--wait-for", "", "--plant", "kinematic", "--trace", str(trace),
                            "--listen", loopback(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True)
    ep = (loopback(port),)
    intruder = zenoh.open(TransportConfig(connect=ep, secure=str(certs), identity="client").to_zenoh())
    planner = zenoh.open(TransportConfig(connect=ep, secure=str(certs), identity="planner").to_zenoh())
    no_cert = zenoh.Config()
    no_cert.insert_json5("mode", '"peer"')
    no_cert.insert_json5("scouting/multicast/enabled", "false")
    no_cert.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    no_cert.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(certs / "ca.pem"),
                                                           "verify_name_on_connect": False}))
    stranger = zenoh.open(no_cert)
    plain = zenoh.open(TransportConfig(connect=ep).to_zenoh())  # tcp, no TLS at all
    steps: list[int] = []
    intruder.declare_subscriber(keys.state("fetch"), lambda s: steps.append(codec.decode(s.payload.to_bytes())["step"]))
    try:
        # health: any authenticated client may ask
        deadline = time.monotonic() + 30
        health = None
        while health is None and time.monotonic() < deadline:
            for r in intruder.get(keys.health("fetch", "simulator"), timeout=1.0):
                if r.ok is not None:
                    health = codec.decode(r.ok.payload.to_bytes(), "health")
            time.sleep(0.1)
        assert health is not None and health["service"] == "simulator"
        bad, good = intruder.declare_publisher(keys.command("fetch")), planner.declare_publisher(keys.command("fetch"))
        last = -1
        while sim.poll() is None and time.monotonic() < deadline + 30:
            if steps and steps[-1] != last:
                last = steps[-1]
                bad.put(command(last, 0.5))  # every step: the unauthorised 'client' commands the robot
                if last >= 40:
                    good.put(command(last, 0.1))  # from step 40 on, the planner does too
            time.sleep(0.005)
        # a session without a certificate never joined; neither did a plain TCP one
        assert list(stranger.info.peers_zid()) == [] and list(plain.info.peers_zid()) == []
        assert all(r.ok is None for r in stranger.get(keys.health("fetch", "simulator"), timeout=1.0))
    finally:
        for s in (intruder, planner, stranger, plain):
            s.close()
        if sim.poll() is None:
            sim.terminate()
        sim.wait(timeout=30)
    u = np.load(trace)["u_applied"]
    assert len(u) == 80
    assert np.all(u[:40, 0] == 0.0), "a command from an unauthorised session was applied"
    assert np.all(np.isin(u[45:, 0], [0.0, 0.1])) and np.sum(u[45:, 0] == 0.1) > 20, "the planner's commands were not"
    assert not np.any(u[:, 0] == 0.5)
