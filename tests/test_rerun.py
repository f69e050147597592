"""Rerun: a short episode over the services recorded to .rrd, read back with Rerun's own
reader (``rerun rrd verify`` / ``rerun rrd print``), expected entities present with data."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from tests.test_services import free_base_port

RERUN = str(Path(sys.executable).with_name("rerun"))
ENV = {**os.environ, "CI": "1"}  # the rerun CLI sends no usage data on CI

EXPECTED = ["/world/robot/base_link", "/world/robot/gripper_link", "/world/robot/shoulder_lift_link/visual0",
            "/world/human/handle", "/world/human/path", "/world/ee/path", "/world/forecast", "/world/candidates",
            "/world/candidates/chosen", "/cost/tracking", "/cost/control", "/cost/pose", "/cost/total",
            "/planner/J_star/best", "/planner/J_star/c0", "/planner/J_star/c20", "/planner/tracking_error"]


def test_record_episode_and_read_back(tmp_path):
    rrd, trace = tmp_path / "ep.rrd", tmp_path / "tr.npz"
    steps = 12
    out = subprocess.run([sys.executable, "-m", "darc.cli", "up", "--steps", str(steps), "--record", str(rrd),
                          "--trace", str(trace), "--base-port", str(free_base_port()), "--json", "--timeout", "120"],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["steps"] == steps
    ver = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True, env=ENV, timeout=60)
    assert ver.returncode == 0, ver.stderr
    printed = subprocess.run([RERUN, "rrd", "print", "-vvv", str(rrd)], capture_output=True, text=True, env=ENV,
                             timeout=60).stdout
    rows: dict[str, int] = {}
    for n, ent in re.findall(r"with (\d+) rows \([^)]*\) - (\S+) -", printed):
        rows[ent] = rows.get(ent, 0) + int(n)
    for ent in EXPECTED:
        assert rows.get(ent, 0) > 0, f"{ent} missing from the recording"
    # the robot at the states 0..T (T: the end state); the cost of eq. (20) at the steps 0..T-1
    assert rows["/cost/total"] == steps and rows["/world/robot/gripper_link"] == steps + 1
    # the logged per-step cost equals the simulator's own record
    logged = {}
    for block in printed.split("Chunk(")[1:]:
        if " - /cost/total - " in block.split("\n", 1)[0]:
            for step, val in re.findall(r"┆ (\d+)\s+┆ \[([-+0-9.eE]+)\]", block):
                logged[int(step)] = float(val)
    cost = np.load(trace)["cost"]
    assert sorted(logged) == list(range(steps))
    np.testing.assert_allclose([logged[k] for k in range(steps)], cost, rtol=1e-12)
