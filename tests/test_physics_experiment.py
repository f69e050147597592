"""darc experiment physics: Tables 3-4 on both plants, resumable per episode."""

import json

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
