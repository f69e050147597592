"""Bounded plan requests (services/planner/pool.py, proto/README.md "plan_request"): H has a
configured maximum checked before any work, theta0 and explicit candidates must keep within
the joint limits, base[2] and theta0[0] must agree, and every refusal carries the reason the
contract names (never ``handler``). No network here; the real planner's replies are checked in
tests/test_exposure.py."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from proto import codec
from proto.schema import ProtoError
from services.domain.robot import FetchModel
from services.domain.scenario import THETA_GIVEN
from services.planner.core import PlannerConfig
from services.planner.pool import MAX_HORIZON, PlanPool, plan_reply

THETA0 = np.array(THETA_GIVEN)
CFG = PlannerConfig(H=4)


class NoWork:
    """A generator that fails the test if a request gets as far as drawing candidates."""

    def generate(self, *args):
        raise AssertionError("the request was worked on before it was checked")


@pytest.fixture(scope="module")
def model():
    return FetchModel()


def request(model, **over):
    req = {"theta0": THETA0.copy(), "base": np.zeros(3), "reference": np.tile(model.fk(THETA0), (CFG.H + 1, 1)),
           "candidates": THETA0[None] + np.linspace(-0.01, 0.01, 3)[:, None]}
    req.update(over)
    return {k: v for k, v in req.items() if v is not None}


def refused(req, forecast=None, generator=None, **kw) -> ProtoError:
    with pytest.raises(ProtoError) as e:
        plan_reply(CFG, req, forecast, generator if generator is not None else NoWork(), **kw)
    return e.value


def test_a_valid_request_is_planned(model):
    rep = plan_reply(CFG, request(model), None, NoWork())
    assert len(rep["J_star"]) == 3 and rep["u_seq"].shape == (4, 9)


def test_huge_H_without_reference_is_refused_before_any_work(model):
    fc = {"step": 0, "t": 0.0, "observed": model.fk(THETA0), "poses": np.tile(model.fk(THETA0), (6, 1))}
    err = refused(request(model, reference=None, candidates=None, H=2_000_000), forecast=fc)
    assert err.reason == "range"
    assert str(err) == f"plan_request.H: expected 1 <= H <= {MAX_HORIZON} (the planner's max_horizon) but found 2000000"


def test_H_over_a_configured_maximum_and_H_zero(model):
    ref = np.tile(model.fk(THETA0), (9, 1))
    assert refused(request(model, H=8, reference=ref), max_horizon=6).reason == "range"
    assert refused(request(model, H=0, reference=ref[:1])).reason == "range"
    assert len(plan_reply(CFG, request(model, H=8, reference=ref), None, NoWork(), max_horizon=8)["u_seq"]) == 8


def test_the_pool_applies_its_maximum(model):
    pool = PlanPool("thread", 1, CFG, generator=NoWork(), max_horizon=3)
    with pytest.raises(ProtoError, match=r"H: expected 1 <= H <= 3"):
        pool.plan(request(model), None)  # H = 4, the configured one


@pytest.mark.parametrize("j, value", [(1, 1.7), (2, -1.3), (4, 2.3), (6, -2.2)])
def test_theta0_beyond_a_joint_limit_is_range(model, j, value):
    theta0 = THETA0.copy()
    theta0[j] = value
    err = refused(request(model, theta0=theta0, candidates=theta0[None]))
    assert err.reason == "range" and f"plan_request.theta0[{j}]" in str(err) and "expected within" in str(err)


def test_continuous_joints_and_the_heading_have_no_limit(model):
    theta0 = THETA0.copy()
    theta0[[0, 3, 5, 7]] = [7.0, 4.0, -4.0, 9.0]  # heading and the three roll joints
    base = np.array([0.0, 0.0, 7.0 - 2 * math.pi])  # the same heading, wrapped
    rep = plan_reply(CFG, request(model, theta0=theta0, base=base, candidates=theta0[None]), None, NoWork())
    assert len(rep["J_star"]) == 1


def test_a_candidate_beyond_a_limit_is_range(model):
    cand = THETA0[None].repeat(4, axis=0)
    cand[2, 1] = 1.6056 + 1.75  # 1.75 rad past the shoulder pan joint's limit
    err = refused(request(model, candidates=cand))
    assert err.reason == "range" and "plan_request.candidates[2, 1] (shoulder_pan_joint)" in str(err)


@pytest.mark.parametrize("heading, ok", [(0.0, True), (2 * math.pi, True), (1e-10, True), (1e-6, False), (0.3, False)])
def test_base_heading_must_agree_with_theta0(model, heading, ok):
    req = request(model, base=np.array([0.1, -0.2, heading]))
    if ok:
        assert len(plan_reply(CFG, req, None, NoWork())["J_star"]) == 3
    else:
        err = refused(req)
        assert err.reason == "range" and str(err).startswith("plan_request.base[2]: expected the heading theta0[0]")


@pytest.mark.parametrize("field, value, says", [
    ("Q", -np.eye(6), "Q: expected positive semi-definite"),
    ("R", np.zeros((9, 9)), "R: expected positive definite"),
    ("R", np.eye(9) + np.triu(np.ones((9, 9)), 1), "R: expected a symmetric matrix"),
    ("Sigma", -np.eye(3), "Sigma: expected positive semi-definite"),
    ("kappa", -1.0, "kappa"),
    ("w_theta", -2.0, "w_theta"),
])
def test_weights_and_disturbance_violations_are_range(model, field, value, says):
    err = refused(request(model, **{field: value}))
    assert err.reason == "range" and says in str(err), str(err)


def test_reference_of_the_wrong_length_is_shape_and_none_at_all_is_missing_field(model):
    assert refused(request(model, reference=np.zeros((3, 6)))).reason == "shape"
    err = refused(request(model, reference=None))
    assert err.reason == "missing_field" and "no forecast yet" in str(err)


@pytest.mark.parametrize("field", ["kappa", "theta0", "H"])
def test_a_400_digit_integer_is_range(field):
    big = "9" * 400
    fields = {"theta0": "[0,0,0,0,0,0,0,0]", "base": "[0,0,0]", field: big}
    if field == "theta0":
        fields["theta0"] = f"[0,0,0,0,0,0,0,{big}]"
    body = '{"v":1,"kind":"plan_request",' + ",".join(f'"{k}":{v}' for k, v in fields.items()) + "}"
    with pytest.raises(ProtoError) as e:
        codec.decode_json(body.encode(), "plan_request")
    assert e.value.reason == "range" and len(str(e.value)) < 300
    json.loads(body)  # valid JSON: the refusal is the contract's, not the parser's


def test_a_request_says_what_its_reference_holds_of_the_drift(model):
    """``drift``: a nominal window sent to a planner configured for forecasts (drift 'mean')
    with drift 'add' is planned as by a planner configured with 'add' (alpha in the Riccati
    recursion, none taken out of the heading's direction); without the field it is planned as
    a forecast, which differs. A value outside add / mean is refused (range), naming both."""
    darc = PlannerConfig(H=4, variant="darc", method="PO-HU")
    fc_cfg = PlannerConfig(H=4, variant="darc", method="PO-HU", drift="mean")
    walk = model.fk(THETA0) + np.arange(5)[:, None] * np.array([0.02, 0.01, 0.0, 0.0, 0.0, 0.0])
    cand = THETA0[None] + np.array([[0.0] * 8, [0.3, 0, 0, 0, 0, 0, 0, 0], [-0.3, 0, 0, 0, 0, 0, 0, 0]])
    req = request(model, reference=walk, candidates=cand)
    as_nominal = plan_reply(fc_cfg, dict(req, drift="add"), None, NoWork())
    direct = plan_reply(darc, req, None, NoWork())
    as_forecast = plan_reply(fc_cfg, req, None, NoWork())
    np.testing.assert_array_equal(as_nominal["J_star"], direct["J_star"])
    np.testing.assert_array_equal(as_nominal["u"], direct["u"])
    assert not np.allclose(as_forecast["J_star"], direct["J_star"])
    err = refused(request(model, drift="sideways"))
    assert err.reason == "range" and "expected 'add' or 'mean' but found 'sideways'" in str(err)


def test_darc_plan_scenario_marks_its_nominal_window(model):
    import argparse

    from darc.cli import plan_request_of

    args = argparse.Namespace(json=None, scenario="A", step=3, horizon=4)
    req = plan_request_of(args)
    assert req["drift"] == "add" and req["H"] == 4 and len(req["reference"]) == 5
    own = plan_request_of(argparse.Namespace(json='{"drift": "mean"}', scenario="A", step=3, horizon=4))
    assert own["drift"] == "mean"  # what the user typed stands
