"""The realtime control path (issue 20): scheduling of the control services (SCHED_FIFO, nice,
CPU affinity, with a clean fallback when refused), the candidate budget (a late or missed
candidate set costs one step's pose choice, never its deadline), the speculative set within a
tolerance, the bench's busy load, and what ``darc up`` derives for realtime."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import tomllib
from pathlib import Path

import numpy as np
import pytest

from services.domain.candidates import LATE_CANDIDATES, CandidateSet
from services.domain.robot import FetchModel
from services.planner.control import ControlStep, SourceHealth
from services.planner.core import Planner, PlannerConfig
from services.planner.prefetch import CandidatePrefetch
from services.runtime.affinity import Scheduling, apply_scheduling
from services.upconfig import SPECULATE_TOL
from tests.test_planner_control import THETA0, forecast, state

ROOT = Path(__file__).resolve().parents[1]
H = 4


def fifo_allowed() -> bool:
    """Whether this process may use SCHED_FIFO (checked in a child: this one stays as it is)."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def in_child(code: str) -> str:
    """Run ``code`` in a fresh interpreter (scheduling changes stay there); its stdout."""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


# ------------------------------------------------------------------ scheduling
def test_scheduling_rejects_bad_values_with_what_it_expected():
    for kw, msg in (({"rt_priority": 100}, "rt_priority: expected an integer 0..99 but found 100"),
                    ({"nice": -21}, "nice: expected an integer -20..19 but found -21"),
                    ({"cpus": (-1,)}, "cpus: expected CPU numbers >= 0 but found [-1]")):
        with pytest.raises(ValueError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            Scheduling(**kw)


@pytest.mark.skipif(not fifo_allowed(), reason="SCHED_FIFO not permitted here (no CAP_SYS_NICE / rtprio limit)")
def test_fifo_reaches_threads_started_after_it_and_a_demoted_pool_runs_normal():
    out = in_child(
        "import os, threading\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "from services.runtime.affinity import Scheduling, apply_scheduling, demote_this_thread\n"
        "a = apply_scheduling(Scheduling(rt_priority=7))\n"
        "seen = []\n"
        "t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0))); t.start(); t.join()\n"
        "with ProcessPoolExecutor(1, initializer=demote_this_thread) as ex:\n"
        "    child = ex.submit(os.sched_getscheduler, 0).result()\n"
        "print(a.policy, seen[0] == os.SCHED_FIFO, os.sched_getparam(0).sched_priority, child == os.SCHED_OTHER)")
    assert out == "fifo 7 True 7 True"


def test_a_refused_fifo_falls_back_to_nice_and_says_why():
    out = in_child(
        "import os\n"
        "def refuse(*a): raise PermissionError(1, 'Operation not permitted')\n"
        "os.sched_setscheduler = refuse\n"
        "from services.runtime.affinity import Scheduling, apply_scheduling\n"
        "a = apply_scheduling(Scheduling(rt_priority=50, nice=3))\n"
        "print(a.policy, a.nice, os.getpriority(os.PRIO_PROCESS, 0)); print(a.summary)")
    first, summary = out.splitlines()
    assert first == "normal 3 3"
    assert summary.startswith("normal, nice 3, cpus ") and "refused: SCHED_FIFO 50: [Errno 1] Operation not permitted" in summary


def test_cpus_pin_the_process_and_an_impossible_set_is_refused_not_fatal():
    cpu = sorted(os.sched_getaffinity(0))[0]
    out = in_child(
        "import os\n"
        "from services.runtime.affinity import Scheduling, apply_scheduling\n"
        f"a = apply_scheduling(Scheduling(cpus=({cpu},)))\n"
        "b = apply_scheduling(Scheduling(cpus=(4095,)))\n"
        "print(sorted(os.sched_getaffinity(0)), a.cpus, bool(b.refused), 'cpus 4095' in b.summary)")
    assert out == f"[{cpu}] ({cpu},) True True"


@pytest.mark.skipif(not fifo_allowed(), reason="SCHED_FIFO not permitted here (no CAP_SYS_NICE / rtprio limit)")
def test_a_service_runs_zenohs_threads_fifo_demotes_its_plan_workers_and_reports_it():
    """Every thread of a Service opened with rt_priority (Zenoh's runtime included) runs
    SCHED_FIFO, a demoted queryable's workers SCHED_OTHER; health carries the summary."""
    out = in_child(
        "import os, threading\n"
        "from services.runtime.affinity import Scheduling\n"
        "from services.runtime.service import Service\n"
        "from services.runtime.transport import TransportConfig\n"
        "svc = Service('planner', 'fetch', TransportConfig(listen=(), connect=()), sched=Scheduling(rt_priority=9))\n"
        "svc.queryable('darc/fetch/x', 'plan_request', lambda m: ('plan_reply', {}), workers=1, demote=True)\n"
        "w = next(t for t in threading.enumerate() if t.name == 'planner-q0-plan_request')\n"
        "while os.sched_getscheduler(w.native_id) != os.SCHED_OTHER and w.is_alive(): pass\n"
        "tasks = [int(t) for t in os.listdir('/proc/self/task') if int(t) != w.native_id]\n"
        "print(len(tasks) > 2, all(os.sched_getscheduler(t) == os.SCHED_FIFO for t in tasks), w.is_alive(),"
        " svc.health()['scheduling'].startswith('fifo 9'))\n"
        "svc.close()")
    assert out == "True True True True"


# ------------------------------------------------------------------ the candidate budget
class Gate:
    """A generator whose draws wait until the test opens the gate (a sampler that is slow)."""

    def __init__(self):
        self.open = threading.Event()

    def generate(self, theta0, K, rng) -> CandidateSet:
        self.open.wait(60)
        theta = theta0 + np.random.default_rng(rng).normal(0.0, 0.02, (K, len(theta0)))
        return CandidateSet(theta, np.zeros(K), False, f"{K} candidates")


def gated_core(model, **kw):
    gate = Gate()
    planner = Planner(PlannerConfig(method="PO-HU", H=H), model=model, generator=gate, seed=7)
    core = ControlStep(planner, health=SourceHealth(), forecast_timeout=0.0, publish_candidates=True, **kw)
    return core, gate


@pytest.fixture(scope="module")
def model():
    return FetchModel()


def test_a_late_candidate_set_plans_on_the_current_configuration_at_once(model):
    core, gate = gated_core(model, candidate_wait=0.001)
    core.prefetch = CandidatePrefetch(core.planner, model, core.planner.config.dt)
    try:
        core.on_forecast(forecast(model, 0))
        res = core.step(state(0))  # the draw waits for the gate: the step may not
        assert not gate.open.is_set()
        assert res.command["note"].startswith(LATE_CANDIDATES) and res.command["degraded"] is False
        np.testing.assert_array_equal(res.command["candidates"], THETA0[None])
        np.testing.assert_array_equal(res.command["theta_bar"], THETA0)
        assert core.late == 1
    finally:
        gate.open.set()
        core.prefetch.close()


def test_a_speculative_miss_without_draw_on_miss_never_asks_the_sampler(model):
    core, gate = gated_core(model, candidate_wait=0.05)
    core.prefetch = CandidatePrefetch(core.planner, model, core.planner.config.dt, draw_on_miss=False)
    gate.open.set()
    calls = []
    core.planner.generator = type("Count", (), {"generate": lambda self, *a: calls.append(a) or gate.generate(*a)})()
    try:
        core.on_forecast(forecast(model, 0))
        res = core.step(state(0))  # no speculative set yet: no draw, and only step 1's speculation asked
        theta1, _ = model.integrate(THETA0, res.command["u"], core.planner.config.dt)
        assert "the speculative set missed" in res.command["note"]
        assert len(calls) == 1 and np.array_equal(calls[0][0], theta1)
        core.on_forecast(forecast(model, 1))
        res1 = core.step(state(1, theta1))  # the speculative set: no draw at state time
        assert res1.command["note"] == "" and res1.command["candidates"].shape[0] > 2
        assert sum(np.array_equal(c[0], theta1) for c in list(calls)) == 1  # step 1 drew once: speculatively
        assert core.prefetch.stats() == {"hits": 1, "misses": 0} and core.late == 1
    finally:
        core.prefetch.close()


@pytest.mark.parametrize("offset, hit", [(0.0, True), (4e-3, True), (6e-3, False)])
def test_the_speculative_set_is_used_within_the_tolerance_only(model, offset, hit):
    planner = Planner(PlannerConfig(method="PO-HU", H=H), model=model, generator=Gate(), seed=7)
    planner.generator.open.set()
    pf = CandidatePrefetch(planner, model, planner.config.dt, tolerance=5e-3)
    try:
        u = np.zeros(9)
        pf.after_command(0, THETA0, u)
        spec = pf._spec[2]
        theta = THETA0.copy()
        theta[3] += offset
        got = pf.for_state(1, theta)
        assert (got is spec) is hit and pf.stats() == {"hits": int(hit), "misses": int(not hit)}
    finally:
        pf.close()


def test_servo_lag_is_zero_where_the_plant_follows_and_wraps_the_heading(model):
    """experiments.servo_lag: states integrated from the commands lag by 0 (to the bit); a
    heading a full turn less 0.01 rad off lags 0.01, a joint moved 0.02 lags 0.02, each in the
    step into that state and the step out of it (the next state follows the unmoved one)."""
    from experiments.servo_lag import lags, summary

    rng = np.random.default_rng(4)
    u = rng.normal(0.0, 0.2, (5, 9))
    theta = [THETA0.copy()]
    for k in range(5):
        theta.append(model.integrate(theta[-1], u[k], 0.1)[0])
    theta = np.array(theta)
    assert np.array_equal(lags(model, theta, u, 0.1), np.zeros(5))
    theta[2, 0] += 2 * np.pi - 0.01
    theta[4, 2] += 0.02
    got = lags(model, theta, u, 0.1)
    np.testing.assert_allclose(got, [0.0, 0.01, 0.01, 0.02, 0.02], atol=1e-9)
    s = summary(got, tolerances=(5e-3, 0.015, 0.03))
    assert s["outside"] == {"0.005": pytest.approx(0.8), "0.015": pytest.approx(0.4), "0.03": 0.0}
    assert s["max"] == pytest.approx(0.02) and s["median"] == pytest.approx(0.01)


def test_exact_prefetch_misses_on_the_smallest_difference(model):
    planner = Planner(PlannerConfig(method="PO-HU", H=H), model=model, generator=Gate(), seed=7)
    planner.generator.open.set()
    pf = CandidatePrefetch(planner, model, planner.config.dt)
    try:
        pf.after_command(0, THETA0, np.zeros(9))
        theta = THETA0.copy()
        theta[2] = np.nextafter(theta[2], 10.0)
        spec = pf._spec[2]
        assert pf.for_state(1, theta) is not spec and pf.stats() == {"hits": 0, "misses": 1}
    finally:
        pf.close()


# ------------------------------------------------------------------ darc up and the bench
def resolved(*flags):
    r = subprocess.run([sys.executable, "-m", "darc", "up", "--print-config", *flags], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    return tomllib.loads(r.stdout)


def test_darc_up_derives_the_candidate_budget_in_realtime_only_and_schedules_the_control_path():
    rt = resolved("--clock", "realtime", "--rate", "100", "--rt-priority", "40", "--cpus", "0")
    assert rt["planner"]["candidate_wait"] == pytest.approx(0.0025) and rt["planner"]["speculate_tol"] == SPECULATE_TOL
    for s in ("simulator", "planner", "sampler", "predictor"):
        assert rt[s]["rt_priority"] == 40 and rt[s]["cpus"] == [0], s
    rt0 = resolved("--clock", "realtime")
    assert [rt0[s]["rt_priority"] for s in ("simulator", "planner", "sampler", "predictor")] == [10, 10, 9, 9]
    assert resolved("--clock", "realtime", "--rt-priority", "0")["planner"]["rt_priority"] == 0
    ls = resolved()
    assert ls["planner"]["candidate_wait"] == 0.0 and ls["planner"]["speculate_tol"] == 0.0
    assert all(ls[s]["rt_priority"] == 0 for s in ("simulator", "planner", "sampler", "predictor"))


def cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def test_busy_load_spins_at_normal_priority_and_is_gone_after_the_block():
    from services.bench.load import busy_load

    with busy_load(2, 120) as procs:
        assert len(procs) == 2
        for p in procs:
            while cpu_ticks(p.pid) == 0:  # until it has run on a CPU (it spins: it will)
                assert p.poll() is None
            assert os.sched_getscheduler(p.pid) == os.SCHED_OTHER
            assert int(Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()[16]) == 0  # nice
    assert all(p.poll() is not None for p in procs)


def test_busy_load_ends_by_itself_at_its_deadline():
    from services.bench.load import busy_load

    with busy_load(1, 0.2) as procs:
        assert procs[0].wait(timeout=60) == 0
    with pytest.raises(ValueError, match="load: expected a number of busy processes >= 0 but found -1"):
        with busy_load(-1, 1):
            pass


def test_services_start_with_one_blas_thread_unless_the_user_set_it(monkeypatch):
    from services.launcher import service_env
    from services.runtime.affinity import BLAS_THREADS

    for k in BLAS_THREADS:
        monkeypatch.delenv(k, raising=False)
    assert all(service_env()[k] == "1" for k in BLAS_THREADS)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "4")
    assert service_env()["OPENBLAS_NUM_THREADS"] == "4"


def test_the_cpu_latency_request_writes_its_value_and_a_refusal_is_reported(tmp_path):
    from services.runtime.affinity import _LatencyRequest

    f = tmp_path / "cpu_dma_latency"
    f.write_bytes(b"")
    req = _LatencyRequest(0, path=str(f))
    assert f.read_bytes() == (0).to_bytes(4, sys.byteorder, signed=True) and req.latency_us == 0
    os.close(req.fd)
    out = in_child(
        "import os\n"
        "def refuse(*a, **k): raise PermissionError(13, 'Permission denied')\n"
        "os.open = refuse\n"
        "from services.runtime.affinity import Scheduling, apply_scheduling\n"
        "print(apply_scheduling(Scheduling(cpu_latency_us=0)).summary)")
    assert "refused: cpu latency 0 us: [Errno 13] Permission denied" in out
    with pytest.raises(ValueError, match="cpu_latency_us: expected -1 \\(none\\) or microseconds >= 0 but found -2"):
        Scheduling(cpu_latency_us=-2)


@pytest.mark.parametrize("variant, qp", [("darc", True), ("paper", False)])
def test_a_planner_is_warm_before_its_first_step(variant, qp):
    """What a step runs only sometimes (the spread pose transition, the darc variant's QP on
    DAQP) has run once when the planner is built, so its first call is not on the control
    path; the planner's state is untouched by it. The QP's joint rows for this horizon are
    cached only by a solve with the limits."""
    out = in_child(
        "import sys\n"
        "from services.planner.core import Planner, PlannerConfig\n"
        f"pl = Planner(PlannerConfig(variant={variant!r}))\n"
        "qp = sys.modules.get('services.planner.constrained')\n"
        "print(qp._joint_rows.cache_info().currsize if qp else 'no QP', 'daqp' in sys.modules, pl.step, pl.target)")
    assert out == ("1 True 0 None" if qp else "no QP False 0 None")
