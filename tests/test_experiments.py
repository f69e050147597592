"""The Section 5.2 experiment pipeline end to end on a reduced grid (never the paper's numbers):
statistics, the episode wrapper against run_episode, the cached/resumable runner on a
Dask local cluster, report + figures, the services path, and `darc worker` (dask worker) on a
`dask scheduler` against the local run."""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from scipy import stats as sps

from experiments.episodes import make_spec, run_local, run_services
from experiments.stats import paired_t, sign_flip, t_two_sided_p
from experiments.table3 import cli as table3
from experiments.table3.grid import T5_HORIZONS
from experiments.table3.run import Cache, cell_config

PY = sys.executable


def test_t_distribution_and_paired_tests():
    assert abs(t_two_sided_p(1.0, 1) - 0.5) < 1e-12  # Cauchy
    for t in (0.3, 1.5, 4.0):  # df = 2 closed form
        assert abs(t_two_sided_p(t, 2) - (1 - t / math.sqrt(2 + t * t))) < 1e-12
    assert abs(t_two_sided_p(2.228138852, 10) - 0.05) < 1e-6
    assert paired_t([1, 2, 3], [1, 2, 3])["p"] == 1.0
    assert paired_t([2, 3, 4], [1, 2, 3])["p"] == 0.0
    r = paired_t([1, 2, 3, 4], [0, 1, 1, 1])
    assert abs(r["t"] - 1.75 / (math.sqrt(2.75 / 3) / 2)) < 1e-12 and 0.03 < r["p"] < 0.04
    assert sign_flip([1, 2, 3, 4], [0, 1, 1, 1]) == 2 / 16


def test_paired_t_equals_closed_form_and_not_a_wrong_test():
    x, y = [1, 2, 3, 4], [0, 1, 1, 1]  # d = (1, 1, 2, 3): mean 1.75, s^2 = 2.75 / 3, n = 4, df = 3
    t = 1.75 / math.sqrt(2.75 / 3 / 4)
    # Student's t with 3 degrees of freedom in closed form: P(|T| > t) = 1 - (2/pi) (atan(u) + u / (1 + u^2)), u = t / sqrt(3)
    u = t / math.sqrt(3)
    p = 1 - 2 / math.pi * (math.atan(u) + u / (1 + u * u))
    r = paired_t(x, y)
    assert r["df"] == 3 and r["mean_diff"] == 1.75
    assert abs(r["t"] - t) < 1e-12 and abs(r["p"] - p) < 1e-12
    assert abs(r["p"] - 2 * sps.t.sf(t, 3)) < 1e-14
    # ... and not what a wrong test would give on the same data
    wrong = {"one-sided": sps.t.sf(t, 3),
             "std with ddof 0": 2 * sps.t.sf(1.75 / math.sqrt(2.75 / 4 / 4), 3),
             "normal tail": 2 * sps.norm.sf(t),
             "unpaired (Student)": sps.ttest_ind(x, y).pvalue,
             "sign swapped pairs": paired_t(x, y[::-1])["p"]}
    for name, pw in wrong.items():
        assert abs(r["p"] - pw) > 1e-3, name
    # scipy's paired t-test is the one-sample test of the differences
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=30), rng.normal(0.2, 1.0, size=30)
    r = paired_t(a, b)
    assert abs(r["p"] - sps.ttest_1samp(a - b, 0.0).pvalue) < 1e-12 and 0 < r["p"] < 1


def test_episode_wrapper_equals_run_episode_and_splits_eq20():
    from services.inprocess import run_episode
    from experiments.episodes import episode_config

    a = make_spec("A", "nominal", "PO-HU", 8, 1500.0, 0.3, 2, 25)
    b = make_spec("A", "nominal", "PO-HU", 8, 1500.0, 0.3, 5, 25)
    ra, rb, ra2 = run_local(a), run_local(b), run_local(a)  # the cached planner is reused across seeds
    ref = run_episode(episode_config(a))
    assert ra["total_cost"] == ra2["total_cost"] == ref.total_cost
    assert ra["tracking_error"] == ref.tracking_error and rb["total_cost"] != ra["total_cost"]
    assert abs(ra["tracking"] + ra["control"] + ra["pose"] - ra["total_cost"]) < 1e-9
    assert ra["pose_check_abs"] < 1e-9  # pose term == kappa tau^2 |u_bar|^2
    assert ra["pose"] >= 0 and ra["control_tracking_only"] > 0 and len(ra["cost_steps"]) == 25
    assert len(ra["ee_xyz"]) == 3 and len(ra["r_xyz"][0]) == 26
    assert a["drift"] == "add" and make_spec("A", "lstm", "PO-HU", 4, 1500, 0.3, 0, 5)["drift"] == "mean"


def test_pipeline_reduced_grid_cached_and_resumable(tmp_path):
    argv = ["--trials", "2", "--steps", "12", "--methods", "PO-HU,NPO-HU,NPO-NHU", "--trajs", "A_N,B_P",
            "--qs", "1500", "--etas", "0.3", "--workers", "2", "--t5-repeats", "3", "--out", str(tmp_path),
            "--no-progress"]
    assert table3.main(argv) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    cells = res["table3"]["cells"]
    assert set(cells) == {"A_N|1500|0.3", "B_P|1500|0.3"}
    st = cells["A_N|1500|0.3"]["NPO-HU"]
    assert st["total_cost"]["n"] == 2 and "vs_PO-HU" in st and 0 <= st["vs_PO-HU"]["p"] <= 1
    # P mode, forecast-as-mean: NPO-HU and NPO-NHU are the same controller (Sigma only shifts J*)
    p = cells["B_P|1500|0.3"]
    assert p["NPO-HU"]["total_cost"]["mean"] == p["NPO-NHU"]["total_cost"]["mean"]
    assert set(res["table4"]["cells"]) == {"A_N", "B_P"} and set(res["table4"]["cells"]["A_N"]) == {"1", "4", "6", "8"}
    assert set(res["table5"]["cells"]) == {str(h) for h in T5_HORIZONS}
    assert res["timing"]["episodes_run"] == 2 * 3 * 2  # the paper variant's; darc's beside it
    assert res["table3_darc"]["variant"] == "darc" and set(res["table3_darc"]["cells"]) == set(cells)
    assert res["table3_darc"]["timing"]["episodes_run"] == 2 * 3 * 2 and len(res["table3_darc"]["targets"]) == 5
    report = (tmp_path / "REPORT.md").read_text()
    assert "Trials per cell: 2" in report and "Table 3" in report and "Claims" in report
    assert "The `darc` variant beside the paper's" in report and "Issue 14's targets" in report
    assert "figures per cell: **darc** / paper" in report and "| A_N, Q 1500, eta 0.3 |" in report
    assert "Episodes computed by run 1:" in report and "2 worker process(es) (Dask LocalCluster" in report
    assert res["meta"]["runs"][0]["complete"] and res["meta"]["runs"][0]["episodes_run"] == res["grid"]["episodes_run"]
    for f in ("fig5_tracking.png", "fig6_cost.png"):
        assert (tmp_path / "figures" / f).stat().st_size > 10_000
    # relative to --out (absolute here, as the default is): no directory of the machine in results.json
    assert {"figures/fig5_tracking.png", "figures/fig6_cost.png"} <= set(res["figures"])
    # local run of the same spec equals what the Dask workers produced and cached
    loc = run_local(make_spec("A", "nominal", "NPO-HU", 8, 1500.0, 0.3, 1, 12))
    cache = Cache(tmp_path / "cache")
    spec = make_spec("A", "nominal", "NPO-HU", 8, 1500.0, 0.3, 1, 12)
    assert cache.cell(cell_config(spec, "local"))["results"]["1"]["total_cost"] == loc["total_cost"]
    # a second run takes everything from the cache (more trials would only run the new seeds)
    assert table3.main(argv + ["--parts", "table3"]) == 0
    res2 = json.loads((tmp_path / "results.json").read_text())
    assert res2["timing"]["episodes_run"] == 0
    assert res2["table3"]["cells"] == {k: v for k, v in res["table3"]["cells"].items()}


def test_cli_flags_help_and_bad_input(capsys):
    import argparse

    from experiments.common import command_line

    p = argparse.ArgumentParser()
    table3.add_args(p)
    for a in p._actions:
        assert a.help, a.option_strings
    for argv, flag in ((["--parts", "table3,tabel4"], "--parts"), (["--methods", "PO-HUU"], "--methods"),
                       (["--trajs", "C_N"], "--trajs"), (["--qs", "1500,x"], "--qs"), (["--steps", "0"], "--steps")):
        assert table3.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and flag in err[0], err
    assert table3.main(["--scheduler", "h:8786"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tcp://HOST:8786" in err[0] and "'h:8786'" in err[0], err
    args = p.parse_args(["--trials", "2", "--no-cache", "--scheduler", "tcp://h:8786"])
    assert command_line("darc experiment table3", args, table3.add_args) == (
        "darc experiment table3 --trials 2 --scheduler tcp://h:8786 --no-cache")


def test_via_services_equals_local():
    for spec in (make_spec("A", "nominal", "PO-HU", 8, 1500.0, 0.3, 3, 12),
                 make_spec("B", "lstm", "NPO-HU", 4, 1100.0, 0.6, 1, 12)):
        srv, loc = run_services(spec), run_local(spec)
        assert abs(srv["total_cost"] - loc["total_cost"]) <= 1e-9 * max(1.0, loc["total_cost"])
        assert abs(srv["tracking_error"] - loc["tracking_error"]) < 1e-12


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Until ``port`` accepts a connection (or ``proc`` exits: AssertionError)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, f"exited {proc.returncode}"
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing listening on {port} within {timeout} s")


def test_darc_worker_alias_and_scheduler_equal_local(tmp_path):
    """The README's two-host recipe on one host: dask scheduler, darc worker, --scheduler."""
    from experiments.worker import command

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    a = argparse.Namespace(scheduler=addr, nworkers=2, dask_args=["--", "--name", "w"])
    assert command(a)[1:] == ["-m", "distributed.cli.dask_worker", addr, "--nthreads", "1", "--nworkers", "2",
                              "--name", "w"]
    log = open(tmp_path / "dask.log", "w")
    procs = [subprocess.Popen([PY, "-m", "distributed.cli.dask_scheduler", "--port", str(port), "--no-dashboard",
                               "--host", "127.0.0.1"], stdout=log, stderr=log, start_new_session=True)]
    try:
        _wait_listening(port, procs[0])
        procs.append(subprocess.Popen([PY, "-m", "darc.cli", "worker", addr, "--nworkers", "1"], stdout=log,
                                      stderr=log, start_new_session=True))
        argv = ["--trials", "2", "--steps", "10", "--methods", "PO-HU,NPO-HU", "--trajs", "A_N", "--qs", "1500",
                "--etas", "0.3", "--parts", "table3", "--scheduler", addr, "--no-cache", "--no-progress",
                "--out", str(tmp_path / "out")]
        assert table3.main(argv) == 0, (tmp_path / "dask.log").read_text()
        res = json.loads((tmp_path / "out" / "results.json").read_text())
        assert res["meta"]["executor"] == f"Dask scheduler {addr}"
        for variant, key in (("paper", "table3"), ("darc", "table3_darc")):
            for m in ("PO-HU", "NPO-HU"):
                loc = [run_local(make_spec("A", "nominal", m, 8, 1500.0, 0.3, s, 10, variant=variant))["total_cost"]
                       for s in range(2)]
                st = res[key]["cells"]["A_N|1500|0.3"][m]["total_cost"]
                assert st["mean"] == float(np.mean(loc)) and st["std"] == float(np.std(loc, ddof=1))
    finally:
        for p in procs[::-1]:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def test_single_thread_limits_the_blas_numpy_loaded_already():
    """``single_thread()`` in a process that loaded numpy's OpenBLAS with its default pool (no
    thread variable set, more than one core) leaves it one thread, and the decoder then gives
    the bits of a process started with one thread (the grid's workers and the services)."""
    code = (
        "import numpy as np, threadpoolctl\n"
        "def blas(): return max(i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas')\n"
        "before = blas()\n"
        "from experiments.episodes import single_thread\n"
        "single_thread()\n"
        "from services.domain.robot import FetchModel\n"
        "from services.sampler.sampler import CVAESampler\n"
        "s = CVAESampler(fetch_model=FetchModel())\n"
        "th = np.array([0.1, 0.3, 1.2, 0.1, -1.5, 0.2, 1.0, 0.3])\n"
        "out = s._np_decoder(np.random.default_rng(1).standard_normal((100, s.net.latent)), s._pose(th), th)\n"
        "print(before, blas(), out.tobytes().hex())\n")
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one core: OpenBLAS starts with one thread anyway")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    runs = {}
    for name, extra in (("default", {}), ("one", {"OPENBLAS_NUM_THREADS": "1"})):
        res = subprocess.run([sys.executable, "-c", code], env={**env, **extra, "PYTHONPATH": root}, cwd=root,
                             capture_output=True, text=True, timeout=300, check=True)
        runs[name] = res.stdout.split()
    assert int(runs["default"][0]) > 1 and runs["default"][1] == "1"  # it had a pool and now has one thread
    assert runs["one"][0] == runs["one"][1] == "1"
    assert runs["default"][2] == runs["one"][2]
