"""The viz service's core (services.viz.recorder) with no network and no Rerun: messages as the
simulator, predictor and planner put them on the wire, through the proto codec, gathered into
steps for a fake logger."""

from __future__ import annotations

import numpy as np
import pytest

from proto import codec
from proto.schema import SCHEMA_VERSION
from services.domain.robot import FetchModel
from services.domain.scenario import THETA_GIVEN
from services.simulator.episode import Simulation, SimulationConfig
from services.simulator.loop import EpisodeLoop
from services.simulator.service import state_msg
from services.viz.recorder import EpisodeRecorder

MODEL = FetchModel()
U = np.array([0.1, 0.05, 0.02, -0.01, 0.0, 0.03, 0.0, -0.02, 0.01])


def wire(kind: str, fields: dict) -> dict:
    return codec.decode(codec.encode({"v": SCHEMA_VERSION, "kind": kind, **fields}, kind), kind)


def episode_messages(steps: int = 3) -> tuple[list[tuple[str, dict]], Simulation]:
    """(kind, msg) in the order the simulator, predictor and planner send them, and the world."""
    loop = EpisodeLoop(Simulation(SimulationConfig(steps=steps, seed=2), MODEL), "lockstep", now=lambda: 0.0)
    out = []
    while True:
        obs = loop.observe()
        out.append(("human_pose", wire("human_pose", {"step": obs.step, "t": obs.t, "pose": obs.human})))
        out.append(("robot_state", wire("robot_state", state_msg(obs, MODEL.torso))))
        if loop.done:
            break
        k = obs.step
        out.append(("forecast", wire("forecast", {"step": k, "t": obs.t, "observed": obs.human,
                                                  "poses": np.tile(obs.human, (6, 1)) + 0.01 * k, "source": "nominal",
                                                  "warm": True})))
        cands = np.array(THETA_GIVEN) + 0.001 * np.arange(3)[:, None]
        cmd = wire("command", {"step": k, "t": obs.t, "u": (k + 1) * U, "theta_bar": cands[1], "J_star": 2.0 + k,
                               "method": "PO-HU", "candidates": cands, "J_candidates": [3.0, 2.0 + k, 4.0]})
        out.append(("command", cmd))
        loop.receive(cmd)
        loop.advance()
    summary = loop.summary()
    out.append(("episode", wire("episode", summary)))
    return out, loop.sim


class Log:
    def __init__(self):
        self.steps: list[dict] = []

    def __call__(self, **fields):
        self.steps.append(fields)


def test_steps_logged_in_order_with_the_cost_from_the_next_state():
    msgs, sim = episode_messages(3)
    log = Log()
    rec = EpisodeRecorder(log)
    for kind, m in msgs:
        rec.put(kind, m)
    assert rec.done and rec.complete
    assert rec.flush() == 3  # steps 0..2: the end state 3 waits for the final flush
    assert rec.flush(final=True) == 1
    assert [s["step"] for s in log.steps] == [0, 1, 2, 3]
    for k, s in enumerate(log.steps[:3]):
        c = s["cost_terms"]
        assert [c["tracking"], c["control"], c["pose"]] == sim.terms[k].tolist()
        assert c["total"] == sim.C[k]
        np.testing.assert_array_equal(s["theta"], sim.TH[k])
        np.testing.assert_array_equal(s["ee"], sim.EE[k])
        np.testing.assert_array_equal(s["human"], sim.r[k])
        assert s["J_best"] == 2.0 + k and s["J_candidates"].tolist() == [3.0, 2.0 + k, 4.0]
        np.testing.assert_array_equal(s["chosen"], s["candidates"][1])
        assert s["forecast"].shape == (6, 6) and s["forecast"][0, 0] == sim.r[k][0] + 0.01 * k
    end = log.steps[3]  # the end state: no cost, no command, no forecast
    assert (end["cost_terms"], end["candidates"], end["J_best"], end["forecast"]) == (None, None, None, None)
    np.testing.assert_array_equal(end["ee"], sim.EE[3])


def test_a_step_waits_for_its_human_pose_and_a_trailing_command():
    msgs, _ = episode_messages(3)
    by = {(kind, m.get("step")): m for kind, m in msgs}
    log = Log()
    rec = EpisodeRecorder(log)
    for key in [("robot_state", 0), ("robot_state", 1)]:
        rec.put(key[0], by[key])
    assert rec.flush() == 0  # no human pose 0 yet
    rec.put("human_pose", by[("human_pose", 0)])
    assert rec.flush() == 0  # no command 0 and no second later state: it may still come
    rec.put("robot_state", by[("robot_state", 2)])
    assert rec.flush() == 1 and log.steps[0]["candidates"] is None  # realtime: logged without it
    rec.put("command", by[("command", 0)])  # too late: step 0 is logged
    assert rec.dropped == 1
    rec.put("human_pose", by[("human_pose", 1)])
    rec.put("command", by[("command", 1)])
    assert rec.flush() == 1 and log.steps[1]["J_best"] == 3.0
    assert not rec.done and not rec.complete
    with pytest.raises(ValueError, match="kind: expected one of .* but found 'plan_reply'"):
        rec.put("plan_reply", {})
