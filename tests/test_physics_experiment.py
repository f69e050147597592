"""darc experiment physics: Tables 3-4 on both plants, resumable per episode."""

import json

import numpy as np

from experiments import physics


def test_physics_report_resumes_and_pairs_by_seed(tmp_path, capsys):
    argv = ["--trials", "2", "--steps", "5", "--workers", "1", "--out", str(tmp_path)]
    assert physics.main(argv) == 0
    n = len((tmp_path / "cache.jsonl").read_text().splitlines())
    assert n == len(physics.specs(2, 5, "paper")) == 2 * 2 * 4 * 2 + 2 * 2 * 6 * 2
    assert physics.main(argv) == 0  # everything cached: nothing run again
    assert len((tmp_path / "cache.jsonl").read_text().splitlines()) == n
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["meta"]["episodes_run"] == 0
    t3 = res["table3_physics"]["A_N|1500|0.3"]
    assert t3["PO-HU"]["vs_PO-HU"]["p"] == 1.0 and t3["PO-HU"]["n"] == 2
    assert set(res["table4_mm"]["A_N"]) == {"kinematic", "physics"}
    report = (tmp_path / "REPORT.md").read_text()
    assert "paper (Gazebo)" in report and "PO-HU < NPO-HU" in report


def fake_cache(trials: int, steps: int, variants=("darc", "paper"), seed: int = 0) -> dict:
    """Every episode of ``variants`` with a made-up result (costs lognormal, PO-HU lowest for darc)."""
    rng = np.random.default_rng(seed)
    done = {}
    for v in variants:
        for s in physics.specs(trials, steps, v):
            base = 100.0 if (v == "darc" and s["method"] == "PO-HU") else 150.0
            done[physics.key(s)] = {"total_cost": base * rng.lognormal(0, 0.1),
                                    "tracking_error_m": 0.01 * rng.lognormal(0, 0.1)}
    return done


def test_report_puts_the_variants_side_by_side():
    done = fake_cache(4, 5)
    results = {v: physics.summarise(done, 4, 5, v) for v in physics.VARIANTS if physics.complete(done, 4, 5, v)}
    assert set(results) == {"darc", "paper"}
    report = physics.render(results, {})
    for c in results["darc"]["table3_physics"]:
        c = c.replace("|", "/")
        for row in ("darc", "paper", "paper (Gazebo), published"):
            assert f"| {c} | {row} |" in report
    assert "| A_N | physics | darc |" in report and "| A_N | physics | paper |" in report
    assert "| PO-HU lowest of the six | 4 of 4 |" in report  # darc's PO-HU is lowest by construction
    assert results["darc"]["targets"][0]["held"] == 4
    assert "PO-HU against NPO-HU per cell" in report and "PO-HU lower" in report
    assert not physics.complete(fake_cache(4, 5, ("darc",)), 4, 5, "paper")


def test_cache_key_carries_the_scenario_version(monkeypatch):
    """Episodes of a changed scenario are not taken from the cache of the old one."""
    from services.domain import scenario

    monkeypatch.setattr(scenario, "SCENARIO_VERSION", 1, raising=False)
    one = physics.key(physics.specs(1, 5, "darc")[0])
    monkeypatch.setattr(scenario, "SCENARIO_VERSION", 2, raising=False)
    two = physics.key(physics.specs(1, 5, "darc")[0])
    none = physics.key(physics.specs(1, 5, "darc", version=None)[0])  # the episodes cached before versioning
    assert len({one, two, none}) == 3 and '"scenario_version": 2' in two and "scenario_version" not in none


def test_an_interrupted_run_reports_the_paired_prefix_of_seeds():
    """Episodes run seed by seed; the report uses the seeds complete in every cell."""
    done = fake_cache(4, 5, ("darc",))
    assert physics.trials_done(done, 4, 5, "darc") == 4
    victim = next(s for s in physics.specs(4, 5, "darc") if s["seed"] == 2 and s["table"] == "t3")
    del done[physics.key(victim)]
    assert physics.trials_done(done, 4, 5, "darc") == 2
    res = physics.summarise(done, 2, 5, "darc")
    assert res["trials"] == 2 and res["table3_physics"]["A_N|1500|0.3"]["PO-HU"]["n"] == 2


def test_max_minutes_stops_early_and_the_same_command_resumes(tmp_path):
    """A limit that has passed before the first episode ends cancels what has not started; the
    same command without it runs only the rest."""
    argv = ["--trials", "1", "--steps", "3", "--workers", "1", "--variant", "darc", "--out", str(tmp_path)]
    physics.main(argv + ["--max-minutes", "1e-9"])  # 0 or 1: seed 0 may not be complete
    first = len((tmp_path / "cache.jsonl").read_text().splitlines()) if (tmp_path / "cache.jsonl").exists() else 0
    total = len(physics.specs(1, 3, "darc"))
    assert first < total
    assert physics.main(argv) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["meta"]["episodes_run"] == total - first and res["trials"] == 1
    assert len((tmp_path / "cache.jsonl").read_text().splitlines()) == total


def test_a_variant_missing_on_the_new_scenarios_shows_its_old_run_labelled(monkeypatch):
    """darc on the current scenarios, paper only in the unversioned cache: the report has a
    "paper, scenario 1" column, not a "paper" one."""
    from services.domain import scenario

    monkeypatch.setattr(scenario, "SCENARIO_VERSION", 2, raising=False)
    done = fake_cache(3, 5, ("darc",))
    rng = np.random.default_rng(1)
    for s in physics.specs(3, 5, "paper", version=None):
        done[physics.key(s)] = {"total_cost": 150 * rng.lognormal(0, 0.1), "tracking_error_m": 0.01}
    assert physics.trials_done(done, 3, 5, "paper") == 0
    cols = physics.columns(done, 3, 5, "darc")
    assert list(cols) == ["darc", "paper, scenario 1"]
    report = physics.render(cols, {})
    assert "| A_N | physics | paper, scenario 1 |" in report and "scenario 1` ran on the scenarios before" in report


def test_report_only_runs_nothing(tmp_path, capsys):
    argv = ["--trials", "2", "--steps", "5", "--variant", "darc", "--out", str(tmp_path), "--report-only"]
    assert physics.main(argv) == 1  # nothing cached: a one-line error, no episode run
    assert "expected at least seed 0" in capsys.readouterr().err
    assert not (tmp_path / "cache.jsonl").exists() or not (tmp_path / "cache.jsonl").read_text()


def test_the_main_report_embeds_the_physics_run(tmp_path):
    """experiments/table3's REPORT.md carries the physics plant's tables when <out>/physics holds
    a run (one heading level down), and nothing without one."""
    from experiments.table3.render import _physics

    assert _physics(tmp_path) == [] and _physics(None) == []
    done = fake_cache(3, 5)
    results = {v: physics.summarise(done, 3, 5, v) for v in physics.VARIANTS}
    (tmp_path / "physics").mkdir()
    (tmp_path / "physics" / "results.json").write_text(json.dumps({"variants": results, "runs": {}}))
    text = "\n".join(_physics(tmp_path))
    assert text.startswith("## On the physics plant")
    assert "### Table 4: PO-HU mean tracking error" in text and "\n## Table 4" not in text
    assert "| A_N/1500/0.3 | darc |" in text and "| A_N/1500/0.3 | paper |" in text
