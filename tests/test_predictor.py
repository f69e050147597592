"""Predictor: scenario files, training paths (A/B held out), the Appendix A LSTM, the forecast
interface and its backends, evaluation and bench output."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from services.domain.errors import DarcValueError
from services.predictor import lstm as L
from services.predictor.forecast import (DEFAULT_MODEL_DIR, ConstantVelocityPredictor, Forecast, HoldPredictor,
                                         LSTMPredictor, NominalPredictor, make_predictor)
from services.predictor.paths import (HOLDOUT_MARGIN, distance_to_scenarios, initial_ee, load_scenario,
                                      random_expected_path, realised_scenario, training_paths, write_scenarios)
from services.domain.scenario import reference_window
from services.domain.scenario import expected_path

SHIPPED = (DEFAULT_MODEL_DIR / "lstm.pt").is_file()
needs_weights = pytest.mark.skipif(not SHIPPED, reason="no shipped LSTM weights in models/lstm")


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    tr, _ = training_paths(4, seed=3, steps=120)
    Xp, Yf = L.to_relative(*L.make_windows(tr))
    return L.ForecastLSTM(), L.MinMax.fit(Xp, Yf)


# ---------------------------------------------------------------------- scenario files
@pytest.mark.parametrize("name", ["A", "B"])
def test_shipped_scenarios_equal_expected_path(name):
    shipped = load_scenario(name)
    assert shipped.shape == (500, 6)
    np.testing.assert_allclose(shipped, expected_path(name, initial_ee(), 500, 0.1), rtol=0, atol=1e-12)


def test_write_and_load_scenarios_roundtrip_and_checks(tmp_path):
    files = write_scenarios(tmp_path)
    assert sorted(p.name for p in files) == ["A.csv", "B.csv"]
    np.testing.assert_array_equal(load_scenario("A", tmp_path), load_scenario("A"))
    lines = (tmp_path / "A.csv").read_text().splitlines()
    (tmp_path / "A.csv").write_text("\n".join(lines[:-1]) + "\n")  # a row short
    with pytest.raises(DarcValueError, match=r"A.csv: expected shape \(500, 6\) but found \(499, 6\)"):
        load_scenario("A", tmp_path)
    lines[5] = "nan," + lines[5].split(",", 1)[1]
    (tmp_path / "A.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DarcValueError, match="expected finite values"):
        load_scenario("A", tmp_path)
    with pytest.raises(DarcValueError, match="scenario: expected one of"):
        load_scenario("C")


# ---------------------------------------------------------------------- training paths
def test_training_paths_are_far_from_A_and_B():
    paths, etas = training_paths(60, seed=123)
    assert len(paths) == 60 and np.all((etas >= 0) & (etas <= 0.8))
    for p in paths:
        assert p.shape == (500, 6) and np.all(np.isfinite(p))
        # the realised path (disturbance included) is far from A and B too, starts aligned
        assert min(distance_to_scenarios(p).values()) > HOLDOUT_MARGIN
        assert np.all(np.abs(p[0, :3] - initial_ee()[:3]) < 0.3 + 0.05)


def test_training_paths_seeded_and_in_range():
    a, ea = training_paths(5, seed=1)
    b, eb = training_paths(5, seed=1)
    c, _ = training_paths(5, seed=2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and np.array_equal(ea, eb)
    assert not np.array_equal(a[0], c[0])
    rng = np.random.default_rng(0)
    speeds = []
    for _ in range(40):
        e = random_expected_path(rng)
        v = np.linalg.norm(np.diff(e[:, :3], axis=0), axis=1) / 0.1
        speeds.append(v.max())
        assert np.all(np.abs(np.diff(e[:, 3:], axis=0)) < 0.01)  # smooth, small orientation changes
    # peak walking speeds span the range of A (0.16 m/s) and B (0.17 m/s)
    assert min(speeds) < 0.12 and max(speeds) > 0.19 and max(speeds) < 0.35


# ---------------------------------------------------------------------- network
def test_normalisation_roundtrip_and_range():
    paths, _ = training_paths(3, seed=0, steps=100)
    Xp, Yf = L.to_relative(*L.make_windows(paths))
    norm = L.MinMax.fit(Xp, Yf)
    for a in (Xp, Yf):
        e = norm.encode(a)
        assert e.min() >= -1e-12 and e.max() <= 1 + 1e-12
        np.testing.assert_allclose(norm.decode(e), a, atol=1e-12)
    n2 = L.MinMax(**{k: np.array(v) for k, v in norm.to_dict().items()})
    np.testing.assert_array_equal(n2.encode(Xp), norm.encode(Xp))
    flat = L.MinMax(np.zeros(6), np.zeros(6))  # zero range does not divide by zero
    assert np.all(np.isfinite(flat.encode(np.ones((2, 6)))))


def test_relative_frame_roundtrip_with_angle_wrap():
    rng = np.random.default_rng(0)
    past = rng.normal(size=(4, 10, 6))
    fut = rng.normal(size=(4, 6, 6))
    past[..., 5] = np.pi - 0.01
    fut[..., 5] = -np.pi + 0.01  # crossing the +-pi seam
    rp, rf = L.to_relative(past, fut)
    assert np.all(rp[:, -1] == 0) and np.allclose(rf[..., 5], 0.02)
    back = L.from_relative(past[:, -1], rf)
    np.testing.assert_allclose(back[..., :3], fut[..., :3], atol=1e-12)
    np.testing.assert_allclose(L.wrap(back[..., 3:] - fut[..., 3:]), 0, atol=1e-12)
    assert np.all(np.abs(back[..., 3:]) <= np.pi)


def test_windows_and_model_shapes():
    p = np.arange(30 * 6, dtype=float).reshape(30, 6)
    X, Y = L.make_windows([p, p[:10]])  # the short path gives no window
    assert X.shape == (15, 10, 6) and Y.shape == (15, 6, 6)
    np.testing.assert_array_equal(X[3], p[3:13])
    np.testing.assert_array_equal(Y[3], p[13:19])
    m = L.ForecastLSTM()
    assert m.lstm.hidden_size == 128 and m.lstm.num_layers == 1 and m.head.out_features == 36
    assert m(torch.zeros(5, 10, 6)).shape == (5, 6, 6)


def test_tiny_training_loss_decreases():
    torch.set_num_threads(1)
    tr, _ = training_paths(12, seed=5, steps=200)
    va, _ = training_paths(2, seed=6, steps=200)
    t0 = time.time()
    _, norm, hist = L.train(tr, va, epochs=4, seed=0, batch=128, progress=False)
    assert time.time() - t0 < 60
    assert len(hist) == 4
    assert hist[-1]["train"] < hist[0]["train"] and hist[-1]["val"] < hist[0]["val"]
    assert norm.lo.shape == (6,)


def test_save_load_roundtrip(tmp_path, tiny_model):
    m, norm = tiny_model
    L.save_model(m, norm, tmp_path, {"note": "test"})
    m2, n2, card = L.load_model(tmp_path)
    assert card == {"note": "test"}
    np.testing.assert_array_equal(n2.lo, norm.lo)
    x = torch.rand(3, 10, 6)
    with torch.no_grad():
        assert torch.equal(m(x), m2(x))
    with pytest.raises(DarcValueError, match="model_dir: expected"):
        L.load_model(tmp_path / "missing")


def _torch64(model):
    m = L.ForecastLSTM(model.hidden)
    m.load_state_dict(model.state_dict())
    return m.double().eval()


@pytest.mark.parametrize("shipped", [False, True])
def test_numpy_forward_equals_torch(shipped, tiny_model):
    if shipped:
        if not SHIPPED:
            pytest.skip("no shipped weights")
        model = L.load_model(DEFAULT_MODEL_DIR)[0]
    else:
        model = tiny_model[0]
    npf = L.NumpyLSTM(L.numpy_weights(model))
    m64 = _torch64(model)
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = rng.uniform(-0.2, 1.2, (10, 6))
        with torch.no_grad():
            ref = m64(torch.tensor(x[None]))[0].numpy()
            ref32 = model(torch.tensor(x[None], dtype=torch.float32))[0].double().numpy()
        np.testing.assert_allclose(npf(x), ref, rtol=0, atol=1e-6)
        np.testing.assert_allclose(npf(x), ref32, rtol=0, atol=1e-5)  # torch in float32


# ---------------------------------------------------------------------- forecast interface
def _line(n=12, v=(0.01, -0.02, 0.005, 0.001, 0.0, -0.002)):
    start = np.array([1.0, 0.2, 1.1, 1.4, 0.0, 3.1])
    return start + np.arange(n)[:, None] * np.array(v)


def test_constant_velocity_closed_form_on_straight_line():
    h = _line()
    f = ConstantVelocityPredictor().forecast(h)
    ref = _line(18)[12:]
    ref[:, 3:] = L.wrap(ref[:, 3:])  # yaw crosses pi
    np.testing.assert_allclose(f.poses, ref, atol=1e-12)
    assert f.warm and f.source == "constant_velocity"
    f1 = ConstantVelocityPredictor().forecast(h[:1])
    assert not f1.warm and "fallback" in f1.source
    np.testing.assert_array_equal(f1.poses, np.tile(h[0], (6, 1)))


def test_hold():
    h = _line(3)
    f = HoldPredictor().forecast(h)
    assert f == Forecast(f.poses, "hold", True)
    np.testing.assert_array_equal(f.poses, np.tile(h[-1], (6, 1)))


def test_nominal_returns_known_future_exactly():
    path = expected_path("B", initial_ee(), 60, 0.1)
    r = path + 0.05  # an observation offset from the nominal
    t = 20
    unanchored = NominalPredictor(path, anchored=False).forecast(r[:t + 1], t)
    np.testing.assert_array_equal(unanchored.poses, path[t + 1:t + 7])
    anchored = NominalPredictor(path, horizon=8).forecast(r[:t + 1])  # t defaults to n - 1
    np.testing.assert_allclose(anchored.poses, reference_window(path, r[t], t, 8)[1:], atol=1e-15)
    np.testing.assert_allclose(anchored.poses, path[t + 1:t + 9] + 0.05, atol=1e-12)
    # same call with only the recent poses and explicit t
    np.testing.assert_array_equal(NominalPredictor(path, horizon=8).forecast(r[t - 9:t + 1], t).poses, anchored.poses)
    end = NominalPredictor(path, anchored=False).forecast(r[:58], 57)  # held past the end
    np.testing.assert_array_equal(end.poses, path[[58, 59, 59, 59, 59, 59]])
    alpha = np.array([0.0035, 0.0055, 0.0027])
    drift = NominalPredictor(path, drift=alpha).forecast(r[:t + 1], t)
    np.testing.assert_allclose(drift.poses[:, :3] - anchored.poses[:6, :3], np.arange(1, 7)[:, None] * alpha)
    with pytest.raises(DarcValueError, match="t: expected < 60"):
        NominalPredictor(path).forecast(r[:5], 60)


def test_bad_input_errors():
    preds = [HoldPredictor(), ConstantVelocityPredictor(), NominalPredictor(_line(30))]
    if SHIPPED:
        preds.append(LSTMPredictor())
    for p in preds:
        with pytest.raises(ValueError, match=r"history: expected shape \(N, 6\) but found \(5, 7\)"):
            p.forecast(np.zeros((5, 7)))
        with pytest.raises(ValueError, match=r"history: expected shape \(N, 6\) but found \(6,\)"):
            p.forecast(np.zeros(6))
        bad = _line()
        bad[4, 2] = np.nan
        with pytest.raises(ValueError, match=r"history: expected finite values but found nan at index \(4, 2\)"):
            p.forecast(bad)
        with pytest.raises(ValueError, match="history: expected at least 1 pose"):
            p.forecast(np.zeros((0, 6)))
        with pytest.raises(ValueError, match="t: expected an integer >= 0"):
            p.forecast(_line(), -1)
    with pytest.raises(ValueError, match="backend: expected one of"):
        make_predictor("kalman")
    with pytest.raises(ValueError, match="nominal: expected a"):
        make_predictor("nominal")


@needs_weights
def test_lstm_warmup_fallback_and_shapes():
    p = LSTMPredictor()
    h = realised_scenario("A", 0.3, 99)[:30]
    for n in (1, 5, 9):
        f = p.forecast(h[:n])
        assert not f.warm and f.source == f"lstm (fallback: hold, {n} of 10 poses)"
        np.testing.assert_array_equal(f.poses, np.tile(h[n - 1], (6, 1)))
    f = p.forecast(h)
    assert f.warm and f.source == "lstm" and f.poses.shape == (6, 6)
    # only the last 10 poses matter; numpy and torch engines agree; batch path agrees
    np.testing.assert_array_equal(f.poses, p.forecast(h[-10:]).poses)
    ft = LSTMPredictor(engine="torch").forecast(h)
    np.testing.assert_allclose(f.poses, ft.poses, atol=1e-5)
    np.testing.assert_allclose(p.predict_windows(h[None, -10:])[0], ft.poses, atol=1e-9)


@needs_weights
def test_shipped_lstm_beats_hold_on_held_out_A():
    r = realised_scenario("A", 0.3, seed=1000)
    past, fut = L.make_windows([r])
    pred = LSTMPredictor().predict_windows(past)
    rmse_lstm = np.sqrt(np.mean(np.sum((pred[:, 5, :3] - fut[:, 5, :3]) ** 2, axis=-1)))
    rmse_hold = np.sqrt(np.mean(np.sum((past[:, -1, :3] - fut[:, 5, :3]) ** 2, axis=-1)))
    assert rmse_lstm < rmse_hold
    card = LSTMPredictor().card
    assert card["training"]["finished"] and "retrain" in card


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 40), st.floats(-1, 1), st.floats(-1, 1))
def test_all_backends_return_six_poses(n, a, b):
    h = _line(n, v=(a * 0.01, b * 0.01, 0, 0, 0, 0))
    for p in (HoldPredictor(), ConstantVelocityPredictor(), NominalPredictor(_line(50))):
        f = p.forecast(h)
        assert isinstance(f, Forecast) and f.poses.shape == (6, 6) and np.all(np.isfinite(f.poses))


# ---------------------------------------------------------------------- evaluation and bench
@needs_weights
def test_experiment_predictor_output():
    from experiments.predictor_eval import experiment_predictor

    res = experiment_predictor(seeds=(0,), etas=(0.3,), scenarios=("B",))
    (c,) = res["cells"]
    assert set(c["rmse_m"]) == {"lstm", "constant_velocity", "hold", "window_velocity", "known_mean"}
    assert all(len(v) == 6 for v in c["rmse_m"].values())
    assert isinstance(res["lstm_beats_constant_velocity"], bool) and "lstm_beats_constant_velocity" in c
    assert "| lstm |" in res["markdown"] and "beats constant velocity" in res["markdown"]
    # the known path's conditional mean is the floor: no backend is far below it
    assert c["rmse_m"]["known_mean"][5] < c["rmse_m"]["hold"][5]


@needs_weights
def test_bench_output():
    from services.predictor.bench import bench_predictor

    res = bench_predictor(repeats=20, torch_too=False)
    assert [r["backend"] for r in res["results"]] == ["lstm", "nominal", "constant_velocity", "hold"]
    assert all(r["p99_ms"] >= r["p50_ms"] > 0 for r in res["results"])
