"""Key expressions of the DARC contract: everything lives under ``darc/<robot>/``.

| key | kind | who writes | who reads |
|---|---|---|---|
| darc/<robot>/state | robot_state (put) | simulator or bridge | planner, predictor |
| darc/<robot>/human | human_pose (put) | simulator or bridge | predictor, planner |
| darc/<robot>/forecast | forecast (put) | predictor | planner |
| darc/<robot>/cmd | command (put) | planner | simulator or bridge |
| darc/<robot>/episode | episode (put) | simulator | launcher, tools |
| darc/<robot>/sampler/candidates | candidate_request -> candidate_reply (query) | any -> sampler | |
| darc/<robot>/planner/plan | plan_request -> plan_reply (query) | any -> planner | |
| darc/<robot>/<service>/health | health (query, empty payload) | any -> every service | |
| darc/<robot>/alive/<service> | liveliness token | every service | launcher, tools |
"""

from __future__ import annotations

import re

from proto.schema import ProtoError

SERVICES = ("simulator", "predictor", "sampler", "planner", "bridge")
_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def check_robot(robot: str) -> str:
    if not isinstance(robot, str) or not _NAME.match(robot):
        raise ProtoError("key", f"robot: expected 1-64 characters of [A-Za-z0-9_-] but found {robot!r}")
    return robot


def state(robot: str) -> str:
    return f"darc/{check_robot(robot)}/state"


def human(robot: str) -> str:
    return f"darc/{check_robot(robot)}/human"


def forecast(robot: str) -> str:
    return f"darc/{check_robot(robot)}/forecast"


def command(robot: str) -> str:
    return f"darc/{check_robot(robot)}/cmd"


def episode(robot: str) -> str:
    return f"darc/{check_robot(robot)}/episode"


def candidates(robot: str) -> str:
    return f"darc/{check_robot(robot)}/sampler/candidates"


def plan(robot: str) -> str:
    return f"darc/{check_robot(robot)}/planner/plan"


def health(robot: str, service: str) -> str:
    return f"darc/{check_robot(robot)}/{service}/health"


def alive(robot: str, service: str = "*") -> str:
    return f"darc/{check_robot(robot)}/alive/{service}"
