"""The experiment grid on Dask distributed: nothing lost, nothing twice.

A local cluster of 2 worker processes loses one of them (SIGKILL, right after the first result
arrives) and still completes the grid, with results equal to an undisturbed in-process run; an
interrupted run leaves every episode it finished in the cache, and the resumed run computes only
the ones missing. Small grids (tens of steps): the tests check bookkeeping, not the paper's numbers.
"""

from __future__ import annotations

import os
import signal

import pytest

from experiments.episodes import ForecastMemo, make_spec, run_bundle, run_local
from experiments.table3.grid import table3_specs
from experiments.table3.run import Cache, Executor, bundles, cell_config, cell_hash

TIMINGS = ("wall_s", "plan_mean_ms")  # measured, not computed: the only fields that may differ


def grid(trials: int, steps: int) -> list[dict]:
    """Both variants, an LSTM and a nominal trajectory, two methods (bundles of 4)."""
    kw = dict(methods=("PO-HU", "NPO-HU"), trajs=("A_N", "B_P"), qs=(1500.0,), etas=(0.3,))
    return table3_specs(trials, steps, variant="paper", **kw) + table3_specs(trials, steps, variant="darc", **kw)


def computed(results: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in results]


def test_bundle_shares_forecasts_and_equals_separate_episodes():
    specs = [make_spec("B", "lstm", m, 4, 1500.0, 0.3, 1, 20, variant=v)
             for m in ("PO-HU", "NPO-HU") for v in ("paper", "darc")]
    assert [len(b) for b in bundles(specs + [make_spec("A", "nominal", "PO-HU", 8, 1500.0, 0.3, 1, 20)])] == [4, 1]
    assert computed(run_bundle(specs)) == computed([run_local(s) for s in specs])
    nominal = [make_spec("B", "nominal", m, H, 1500.0, 0.3, 1, 20, variant="darc") for m in ("PO-HU", "NPO-HU") for H in (4, 8)]
    assert computed(run_bundle(nominal)) == computed([run_local(s) for s in nominal])  # one window memo per H
    assert [len(b) for b in bundles(nominal)] == [4]  # the grid bundles a nominal path's episodes too
    memo = ForecastMemo("lstm")
    for s in specs:
        run_local(s, forecasts=memo)
    assert memo.hits == 3 * 20 and len(memo.memo) == 20  # one LSTM pass per step of the path


@pytest.mark.parametrize("variant", ["paper", "darc"])
def test_bundle_runs_npo_nhu_once_where_it_is_npo_hu(variant):
    """Under drift 'mean' (P) NPO-NHU is NPO-HU's controller (experiments.episodes.twin_spec):
    the bundle copies the twin's result, which equals NPO-NHU's own episode in every computed
    field; under drift 'add' (N) the two differ and both run. Seed 12 at q 1500, eta 0.3: both
    keep the same traces (per-step costs, no paths)."""
    from experiments.episodes import twin_spec

    hu, nhu = (make_spec("B", "lstm", m, 4, 1500.0, 0.3, 12, 40, variant=variant) for m in ("NPO-HU", "NPO-NHU"))
    a, b = run_bundle([hu, nhu])
    assert twin_spec(nhu) == hu and b["wall_s"] == a["wall_s"]  # copied, not run again
    assert computed([b]) == computed([run_local(nhu)])
    hu_n, nhu_n = (make_spec("B", "nominal", m, 8, 1500.0, 0.3, 12, 40, variant=variant) for m in ("NPO-HU", "NPO-NHU"))
    assert twin_spec(nhu_n) == nhu_n
    c, d = run_bundle([hu_n, nhu_n])
    assert computed([d]) == computed([run_local(nhu_n)]) and d["total_cost"] != c["total_cost"]


def test_embedded_cluster_workers_run_without_the_statistical_profiler():
    """The local cluster's workers get LOCAL_WORKER_CONFIG from their Nannies: no profiler thread
    sampling the episodes' stacks every 10 ms (a worker started by hand keeps Dask's default)."""
    import dask

    ex = Executor(workers=2, progress=False)
    try:
        ex._start()
        got = ex.client.run(lambda: dask.config.get("distributed.worker.profile.enabled"))
    finally:
        ex.close()
    assert len(got) == 2 and set(got.values()) == {False}


def test_killed_worker_grid_completes_equal_to_in_process(tmp_path):
    from distributed import LocalCluster

    specs = grid(3, 15)
    ref = Executor(workers=1, progress=False).run(specs, Cache(None))
    killed, arrived, busy_at_kill = [], [], []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Executor(scheduler=cluster.scheduler_address, progress=False) as ex:

        def on_result(n: int) -> None:
            arrived.append(n)
            if not killed:  # the first result is in: kill a worker that is running an episode now
                pids = ex.client.run(os.getpid)  # {worker address: pid}
                busy = [w for w, keys in ex.client.processing().items() if keys and w in pids]
                busy_at_kill.append(bool(busy))
                victim = busy[0] if busy else next(iter(pids))
                os.kill(pids[victim], signal.SIGKILL)
                killed.append(victim)

        got = ex.run(specs, Cache(tmp_path / "cache"), on_result=on_result)
        assert ex.n_workers == 2
    assert killed and busy_at_kill == [True]  # the worker died with an episode bundle in hand
    assert arrived == list(range(1, len(specs) + 1))  # every episode recorded once
    assert computed(got) == computed(ref)
    fresh = Cache(tmp_path / "cache")  # and on disk, journals folded into the cell files
    assert computed([fresh.get(s, "local") for s in specs]) == computed(ref)
    assert [p.name for p in (tmp_path / "cache").glob("*.jsonl")] == ["runs.jsonl"]  # the run log only
    assert [r["episodes_run"] for r in fresh.runs()] == [len(specs)]


class Interrupted(Exception):
    pass


def test_interrupted_grid_resumes_without_recomputing(tmp_path):
    specs = grid(2, 10)
    root = tmp_path / "cache"
    ref = Executor(workers=1, progress=False).run(specs, Cache(None))
    stop_after = 5

    def interrupt(n: int) -> None:
        assert sum(Cache(root).has(s, "local") for s in specs) == n  # on disk the moment it arrives
        if n == stop_after:
            raise Interrupted

    with pytest.raises(Interrupted):
        Executor(workers=1, progress=False).run(specs, Cache(root), on_result=interrupt)
    cache = Cache(root)
    have = [s for s in specs if cache.has(s, "local")]
    assert len(have) == stop_after
    marked = dict(cache.get(have[0], "local"), total_cost=-1.0)  # a recomputed episode would lose the mark
    cache.add(have[0], "local", marked)
    with open(root / f"{cell_hash(cell_config(specs[-1], 'local'))}.jsonl", "a") as fh:
        fh.write('["1", {"total_co')  # a line cut short by a crash: skipped, that episode reruns
    ran = []
    got = Executor(workers=1, progress=False).run(specs, Cache(root), on_result=ran.append)
    assert len(ran) == len(specs) - stop_after
    i = specs.index(have[0])
    assert got[i]["total_cost"] == -1.0
    assert computed(got[:i] + got[i + 1:]) == computed(ref[:i] + ref[i + 1:])
