"""Three hosts as network namespaces (issue 18): a router on A, planner + sampler on B,
simulator + predictor on C, each service started by hand with `--config` the file that
`darc up --print-config` writes, as deploy/README.md says.

- the routed lockstep episode gives exactly `darc up`'s C_total for the same configuration;
- a partition: B's link is cut for 30 periods of a realtime episode and restored; no command
  answering a state older than the one before is ever applied, the robot is stopped during the
  cut, and it moves again after it;
- the secure profile through the router: certificates naming the router's addresses, TLS
  clients, and a forger whose commands the router's ACL drops (C_total again `darc up`'s).

The test makes the namespaces itself (`ip netns add`, veth pairs whose addresses, 10.200.x.y,
exist only inside them) and removes them at the end, also on failure. It skips, saying why,
when not root or when `ip netns` is unavailable. Every wait has a timeout; none is a sleep."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from tests.events import wait_line
from tests.test_services import PY, free_base_port, stop

ROOT = Path(__file__).resolve().parents[1]
PORT = 7447


def _why_skip() -> str:
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add)"
    if shutil.which("ip") is None:
        return "needs iproute2's ip (ip netns)"
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns is unavailable here: {r.stderr.strip()}"
    return ""


needs_netns = pytest.mark.skipif(bool(_why_skip()), reason=_why_skip() or "ok")


def test_shipped_episode_config_is_what_darc_up_resolves():
    """deploy/episode.toml is `darc up --print-config` (the file each host is started with)."""
    r = subprocess.run([PY, "-m", "darc.cli", "up", "--print-config"], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert (ROOT / "deploy" / "episode.toml").read_text() == r.stdout, \
        "deploy/episode.toml is out of date: regenerate it with darc up --print-config > deploy/episode.toml"


def ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


class Hosts:
    """Namespaces A (router), B, C; veth A-B (10.200.1.0/24) and A-C (10.200.2.0/24)."""

    def __init__(self):
        tag = f"{os.getpid() % 100000}"
        self.ns = {h: f"darc{h}{tag}" for h in "ABC"}
        self.veth = {"B": (f"dA{tag}b", f"dB{tag}"), "C": (f"dA{tag}c", f"dC{tag}")}
        self.router = {"B": f"tcp/10.200.1.1:{PORT}", "C": f"tcp/10.200.2.1:{PORT}"}

    def __enter__(self):
        try:
            for n in self.ns.values():
                ip("netns", "add", n)
                ip("-n", n, "link", "set", "lo", "up")
            for i, h in enumerate("BC", start=1):
                a, b = self.veth[h]
                ip("-n", self.ns["A"], "link", "add", a, "type", "veth", "peer", "name", b, "netns", self.ns[h])
                ip("-n", self.ns["A"], "addr", "add", f"10.200.{i}.1/24", "dev", a)
                ip("-n", self.ns[h], "addr", "add", f"10.200.{i}.2/24", "dev", b)
                ip("-n", self.ns["A"], "link", "set", a, "up")
                ip("-n", self.ns[h], "link", "set", b, "up")
        except Exception:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc):
        for n in self.ns.values():  # deleting a namespace deletes its veth ends
            subprocess.run(["ip", "netns", "del", n], capture_output=True, timeout=30)

    def link(self, host: str, up: bool) -> None:
        """Cut (up False) or restore host's link to the router."""
        ip("-n", self.ns["A"], "link", "set", self.veth[host][0], "up" if up else "down")

    def start(self, host: str, args: list[str], log: Path, **kw) -> subprocess.Popen:
        out = kw.pop("stdout", subprocess.DEVNULL)
        return subprocess.Popen(["ip", "netns", "exec", self.ns[host], PY, *args], cwd=ROOT, stdout=out,
                                stderr=kw.pop("stderr", None) or open(log, "w"), start_new_session=True, **kw)

    def service(self, host: str, name: str, config: Path, logdir: Path, *extra: str,
                secure: Path | None = None) -> subprocess.Popen:
        sec = ("--secure", str(secure)) if secure else ()
        return self.start(host, ["-m", f"services.{name}", "--config", str(config), "--mode", "client",
                                 "--connect", self.router[host], *sec, *extra], logdir / f"{name}.log")




def print_config(path: Path, *flags: str) -> Path:
    r = subprocess.run([PY, "-m", "darc.cli", "up", "--print-config", *flags], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    path.write_text(r.stdout)
    return path


def start_router(hosts: Hosts, logdir: Path, secure: Path | None = None) -> subprocess.Popen:
    sec = ["--secure", str(secure)] if secure else []
    router = hosts.start("A", ["-m", "darc.cli", "router", "--listen", f"tcp/0.0.0.0:{PORT}", *sec],
                         logdir / "router.log", stderr=subprocess.PIPE, text=True)
    wait_line(router, "router up", 60)
    return router


def run_routed(hosts: Hosts, config: Path, logdir: Path, trace: Path, sim_extra=(), during=None,
               secure: Path | None = None, before_sim=None) -> dict:
    """Router on A, sampler + planner on B, predictor + simulator on C, by hand with ``config``
    (``secure``: the certificates, mutual TLS and the routed ACL); ``before_sim(procs)`` runs
    before the simulator starts, ``during(procs)`` while the episode does. The exit codes."""
    procs = {"router": start_router(hosts, logdir, secure)}
    try:
        for host, name in (("B", "sampler"), ("B", "planner"), ("C", "predictor")):
            procs[name] = hosts.service(host, name, config, logdir, secure=secure)
        if before_sim is not None:
            before_sim(procs)
        procs["simulator"] = hosts.service("C", "simulator", config, logdir, "--trace", str(trace), *sim_extra,
                                           secure=secure)
        if during is not None:
            during(procs)
        sim_code = procs["simulator"].wait(timeout=600)
    finally:
        codes = {}
        for name in ("sampler", "planner", "predictor", "simulator", "forger", "router"):
            if name in procs:
                try:
                    codes[name] = stop(procs[name], timeout=20)
                except AssertionError:
                    codes[name] = None
    logs = "".join(f"\n--- {f.name}\n{f.read_text()[-1500:]}" for f in sorted(logdir.glob("*.log")))
    assert sim_code == 0, f"the simulator exited {sim_code}{logs}"
    return codes


@pytest.fixture
def hosts():
    if _why_skip():
        pytest.skip(_why_skip())
    with Hosts() as h:
        yield h


@needs_netns
def test_routed_lockstep_episode_equals_darc_up(hosts, tmp_path):
    config = print_config(tmp_path / "episode.toml", "--plant", "kinematic", "--steps", "30", "--seed", "3")
    trace = tmp_path / "routed.npz"
    run_routed(hosts, config, tmp_path, trace)
    routed = np.load(trace)
    assert len(routed["cost"]) == 30 and np.all(routed["answered"] == np.arange(30))  # every step its own command
    assert float(routed["cost"].sum()) == darc_up_cost(config, 30), "the routed episode's C_total differs from darc up's"


def darc_up_cost(config: Path, steps: int) -> float:
    """C_total of ``darc up --config config`` on this host (loopback)."""
    up = subprocess.run([PY, "-m", "darc.cli", "up", "--config", str(config), "--json", "--base-port",
                         str(free_base_port()), "--timeout", "600"], capture_output=True, text=True, cwd=ROOT,
                        timeout=700)
    assert up.returncode == 0, up.stderr[-3000:]
    res = json.loads(up.stdout)
    assert res["steps"] == steps
    return res["total_cost"]


FORGER = """
import os, sys, zenoh
from proto import codec, keys
from services.runtime.transport import TransportConfig
from tests.test_security import command
conf = TransportConfig(mode="client", connect=(sys.argv[1],), secure=sys.argv[2], identity="client").to_zenoh()
conf.insert_json5("access_control/enabled", "false")  # an attacker's configuration is its own
s = zenoh.open(conf)
pub = s.declare_publisher(keys.command("fetch"))
def forge(sample):
    k = codec.decode(sample.payload.to_bytes())["step"]
    pub.put(command(k, 9.0))  # answers every state first, with v = 9 m/s
    print("forged", k, flush=True)
s.declare_subscriber(keys.state("fetch"), forge)
print("forger ready", flush=True)
sys.stdin.read()
os._exit(0)
"""


@needs_netns
def test_secure_routed_episode_across_hosts_ignores_a_forger(hosts, tmp_path):
    """The secure profile across the three hosts: `darc certs --host` names the router's two
    addresses (name verification on), `darc router --secure` on A, every service a TLS client of
    it. An authenticated `client` on C answers every state with a forged command before the
    planner can; the router's ACL drops them, so the episode equals `darc up`'s exactly."""
    certs = tmp_path / "certs"
    made = subprocess.run([PY, "-m", "darc.cli", "certs", "--out", str(certs), "--host", "10.200.1.1",
                           "--host", "10.200.2.1"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert made.returncode == 0, made.stderr
    config = print_config(tmp_path / "episode.toml", "--plant", "kinematic", "--steps", "20", "--seed", "4")
    trace = tmp_path / "secure.npz"
    forged = []

    def start_forger(procs):
        f = procs["forger"] = hosts.start("C", ["-c", FORGER, hosts.router["C"], str(certs)], tmp_path / "forger.log",
                                          stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
        ready = threading.Event()

        def read():
            for line in f.stdout:
                ready.set()
                forged.extend([line] if line.startswith("forged") else [])
        threading.Thread(target=read, daemon=True).start()
        assert ready.wait(120), f"the forger did not start{(tmp_path / 'forger.log').read_text()[-2000:]}"

    run_routed(hosts, config, tmp_path, trace, secure=certs, before_sim=start_forger)
    routed = np.load(trace)
    assert np.all(routed["answered"] == np.arange(20))
    assert len(forged) >= 20, f"the forger answered {len(forged)} states: it did not take part"
    assert np.all(np.abs(routed["u_commanded"][:, 0]) < 9.0), "a forged command was applied"
    assert float(routed["cost"].sum()) == darc_up_cost(config, 20), "the secure routed C_total differs from darc up's"


OBSERVER = """
import os, sys, zenoh
from proto import codec, keys
from services.runtime.transport import TransportConfig
s = zenoh.open(TransportConfig(mode="client", connect=(sys.argv[1],)).to_zenoh())
s.declare_subscriber(keys.state("fetch"), lambda x: print("state", codec.decode(x.payload.to_bytes())["step"], flush=True))
sys.stdin.read()
os._exit(0)  # Zenoh's native threads must not hold the exit
"""


@needs_netns
def test_partition_of_the_planners_host_applies_no_stale_command(hosts, tmp_path):
    """Realtime at 10 Hz: B (planner, sampler) is cut from the router at state 20 and restored at
    state 50 (30 periods, 3 s); states are watched from C."""
    config = print_config(tmp_path / "rt.toml", "--plant", "kinematic", "--clock", "realtime", "--rate", "10",
                          "--steps", "120", "--max-missed", "1")
    trace = tmp_path / "rt.npz"
    cut_at, back_at = 20, 50
    seen = {}

    def partition(procs):
        obs = hosts.start("C", ["-c", OBSERVER, hosts.router["C"]], tmp_path / "observer.log",
                          stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
        procs["observer"] = obs
        done = threading.Event()

        def watch():
            for line in obs.stdout:
                k = int(line.split()[1])
                if k >= cut_at and "cut" not in seen:
                    hosts.link("B", up=False)
                    seen["cut"] = k
                if k >= back_at and "cut" in seen and "back" not in seen:
                    hosts.link("B", up=True)
                    seen["back"] = k
                    done.set()
                    return
        threading.Thread(target=watch, daemon=True).start()
        try:
            assert done.wait(300), f"the episode never reached state {back_at} (seen {seen})"
        finally:
            hosts.link("B", up=True)
            obs.stdin.close()  # its end of input: it exits
            try:
                obs.wait(timeout=30)
            except subprocess.TimeoutExpired:
                obs.kill()
                obs.wait()

    run_routed(hosts, config, tmp_path, trace, during=partition)
    answered = np.load(trace)["answered"]
    k = np.arange(len(answered))
    applied = answered >= 0
    assert len(answered) == 120
    stale = k[applied & (answered < k - 1)]
    assert len(stale) == 0, f"steps {stale.tolist()} applied commands answering {answered[stale].tolist()}"
    cut, back = seen["cut"], seen["back"]
    assert not applied[cut + 3: back].any(), "the robot moved while the planner's host was cut off"
    assert applied[back:].sum() >= 30, "the robot did not move again after the link came back"
