"""CVAE sampler (issue 3 core): torch FK, dataset, CVAE training, sampler contract."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from services.domain.robot import NTHETA, FetchModel, wrap_angle
from services.domain.candidates import CandidateSet
from services.sampler.cvae import CVAE, cvae_loss, load_model, save_model, train
from services.sampler.dataset import load_dataset, make_dataset, save_dataset
from services.sampler.sampler import CVAESampler
from services.sampler.torch_fk import TorchFK, pose_residual

torch.set_num_threads(1)
SHIPPED = Path(__file__).resolve().parents[1] / "models" / "cvae" / "cvae.pt"
GIVEN = np.array([0.0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1])


@pytest.fixture(scope="module")
def fm():
    return FetchModel()


@pytest.fixture(scope="module")
def tiny(fm):
    """A tiny model trained for a few epochs (shared by the contract tests)."""
    data = make_dataset(8000, seed=3, fetch_model=fm)
    model, hist = train(data, epochs=4, lr=1e-3, seed=0, progress=False, fetch_model=fm)
    return model, hist


# ---------------------------------------------------------------- torch FK
def test_torch_fk_matches_pinocchio(fm):
    th = fm.random_theta(np.random.default_rng(0), 1000)
    s_pin = fm.fk(th)
    s_t = TorchFK(fm)(torch.tensor(th, dtype=torch.float64)).numpy()
    d = s_t - s_pin
    d[:, 3:] = wrap_angle(d[:, 3:])
    assert np.max(np.abs(d)) < 1e-9


def test_torch_fk_float32_and_gradients(fm):
    th = fm.random_theta(np.random.default_rng(1), 256)
    fk = TorchFK(fm)
    x = torch.tensor(th, dtype=torch.float32, requires_grad=True)
    s = fk(x)
    assert s.dtype == torch.float32 and s.shape == (256, 6)
    d = s.detach().double().numpy() - fm.fk(th)
    d[:, 3:] = wrap_angle(d[:, 3:])
    assert np.max(np.abs(d)) < 1e-4
    (pose_residual(s, torch.zeros_like(s)) ** 2).sum().backward()
    assert torch.all(torch.isfinite(x.grad)) and torch.any(x.grad != 0)
    # Gradient agrees with the Pinocchio Jacobian (position rows).
    x64 = torch.tensor(th[:5], dtype=torch.float64)
    Jt = torch.autograd.functional.jacobian(lambda t: fk(t).sum(0), x64).numpy()  # (6, 5, 8)
    J = fm.jacobian(th[:5])
    assert np.allclose(np.transpose(Jt, (1, 0, 2)), J, atol=1e-8)


def test_torch_fk_bad_shape(fm):
    with pytest.raises(ValueError, match="theta"):
        TorchFK(fm)(torch.zeros(3, 7))


# ---------------------------------------------------------------- dataset
def test_dataset_shapes_limits_seeding(fm, tmp_path):
    d = make_dataset(500, seed=7, perturb=0.1, fetch_model=fm)
    assert d["theta0"].shape == (500, NTHETA) and d["theta"].shape == (500, NTHETA) and d["s"].shape == (500, 6)
    lim = fm.limits
    assert np.all(d["theta0"] >= lim.lower) and np.all(d["theta0"] <= lim.upper)
    assert np.all(fm.within_limits(d["theta"]))
    assert np.allclose(d["s"], fm.fk(d["theta"]))
    dev = d["theta"] - d["theta0"]
    assert 0.07 < dev.std() < 0.11 and np.abs(dev).max() < 0.7
    d2 = make_dataset(500, seed=7, fetch_model=fm)
    d3 = make_dataset(500, seed=8, fetch_model=fm)
    assert np.array_equal(d["theta"], d2["theta"]) and not np.array_equal(d["theta"], d3["theta"])
    p = save_dataset(tmp_path / "d.npz", d)
    back = load_dataset(p)
    for k in ("theta0", "theta", "s"):
        assert np.array_equal(back[k], d[k])
    with pytest.raises(ValueError, match="n:"):
        make_dataset(0, seed=1)
    with pytest.raises(ValueError, match="perturb"):
        make_dataset(10, seed=1, perturb=-1.0)


# ---------------------------------------------------------------- CVAE
def test_cvae_architecture():
    m = CVAE()
    enc = [l for l in m.encoder if isinstance(l, torch.nn.Linear)]
    dec = [l for l in m.decoder if isinstance(l, torch.nn.Linear)]
    assert [(l.in_features, l.out_features) for l in enc] == [(14, 128), (128, 64)]
    assert (m.mu_head.in_features, m.mu_head.out_features) == (64, 20)
    assert (m.logvar_head.in_features, m.logvar_head.out_features) == (64, 20)
    assert [(l.in_features, l.out_features) for l in dec] == [(34, 64), (64, 128), (128, 8)]


def test_tiny_training_decreases_loss(tiny, fm, tmp_path):
    t0 = time.time()
    model, hist = tiny
    assert len(hist) == 4
    assert hist[-1]["train"] < hist[0]["train"]
    assert all(np.isfinite(h["val"]) and np.isfinite(h["train"]) for h in hist)
    # Held-out loss (same noise) below that of the untrained network.
    held = make_dataset(2000, seed=99, fetch_model=fm)
    f = lambda k: torch.tensor(held[k], dtype=torch.float32)
    fresh = CVAE()
    fresh.set_normalisation(held["theta"], held["s"])
    fk = TorchFK(fm).float()
    with torch.no_grad():
        torch.manual_seed(0)
        l0 = float(cvae_loss(fresh, fk, f("theta0"), f("theta"), f("s"), 1e-3, 1.0)[0])
        torch.manual_seed(0)
        l1 = float(cvae_loss(model, fk, f("theta0"), f("theta"), f("s"), 1e-3, 1.0)[0])
    assert l1 < l0
    # Save / load round trip gives the same decoder output.
    save_model(model, tmp_path, {"test": True})
    back = load_model(tmp_path)
    xi, s, th0 = torch.randn(5, 20), torch.randn(5, 6), torch.randn(5, 8)
    with torch.no_grad():
        assert torch.allclose(model.decode(xi, s, th0), back.decode(xi, s, th0))
    assert time.time() - t0 < 60


def test_absolute_encoder_variant_trains(fm):
    data = make_dataset(2000, seed=4, fetch_model=fm)
    model, hist = train(data, epochs=2, lr=1e-3, seed=0, progress=False, fetch_model=fm,
                        model=CVAE(encoder_input="absolute"))
    assert model.config()["encoder_input"] == "absolute" and all(np.isfinite(h["val"]) for h in hist)
    with pytest.raises(ValueError, match="encoder_input"):
        CVAE(encoder_input="both")


def test_loss_terms_nonnegative(fm):
    d = make_dataset(64, seed=0, fetch_model=fm)
    f = lambda k: torch.tensor(d[k], dtype=torch.float32)
    tot, rec, kl, pose = cvae_loss(CVAE(), TorchFK(fm).float(), f("theta0"), f("theta"), f("s"), 1e-3, 1.0)
    tot, rec, kl, pose = (float(v.detach()) for v in (tot, rec, kl, pose))
    assert rec >= 0 and kl >= 0 and pose >= 0
    assert np.isclose(tot, rec + 1e-3 * kl + pose, rtol=1e-5)


# ---------------------------------------------------------------- sampler contract
def _pose_mse(fm, th, s):
    e = fm.fk(th) - s
    e[:, 3:] = wrap_angle(e[:, 3:])
    return np.mean(e**2, axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sampler_contract(tiny, fm, seed):
    rng = np.random.default_rng(seed)
    smp = CVAESampler(tiny[0], fetch_model=fm, n_samples=100, k=20)
    theta0 = fm.random_theta(rng, 1, margin=0.2)[0]
    cs = smp.generate(theta0, 20, rng)
    assert isinstance(cs, CandidateSet)
    assert 1 <= len(cs.theta) <= 20 and cs.theta.shape[1] == NTHETA
    assert len(cs.pose_error) == len(cs.theta)
    assert np.all(fm.within_limits(cs.theta))
    if not cs.fallback:
        assert np.all(_pose_mse(fm, cs.theta, fm.fk(theta0)) <= 0.02)
    cs5 = smp.generate(theta0, 5, rng)
    assert len(cs5.theta) <= 5


def test_sampler_refine_and_continuous_offset(tiny, fm):
    smp = CVAESampler(tiny[0], fetch_model=fm, refine=True, refine_iters=4)
    theta0 = GIVEN.copy()
    theta0[0] += 4 * np.pi  # heading far outside [-pi, pi]: candidates must stay next to it
    cs = smp.generate(theta0, 10, np.random.default_rng(0))
    assert np.all(np.abs(cs.theta[:, 0] - theta0[0]) < 1.0)
    if not cs.fallback:
        assert np.max(cs.pose_error) < 1e-6


def test_sampler_seed_and_default_k(tiny, fm):
    smp = CVAESampler(tiny[0], fetch_model=fm, k=7)
    a = smp.generate(list(GIVEN), None, 123)  # int seed (as the sampler service passes it), K from k
    b = smp.generate(GIVEN, 7, np.random.default_rng(123))
    assert len(a.theta) <= 7 and np.array_equal(a.theta, b.theta)
    assert len(smp.generate(GIVEN, 3, None).theta) <= 3


def test_sampler_fallback_never_empty(tiny, fm):
    smp = CVAESampler(tiny[0], fetch_model=fm, mse_tol=1e-30)
    cs = smp.generate(GIVEN, 20, np.random.default_rng(0))
    assert cs.fallback and cs.theta.shape == (1, NTHETA) and np.array_equal(cs.theta[0], GIVEN)
    assert "no CVAE sample" in cs.note


def test_sampler_bad_inputs(tiny, fm):
    smp = CVAESampler(tiny[0], fetch_model=fm, n_samples=10)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="n_samples: expected >= K = 20 but found 10"):
        smp.generate(GIVEN, 20, rng)
    bad = GIVEN.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="theta0: expected finite"):
        smp.generate(bad, 5, rng)
    bad = GIVEN.copy()
    bad[1] = 2.0  # shoulder_pan limit 1.6056
    with pytest.raises(ValueError, match=r"theta0: expected joint 1 within"):
        smp.generate(bad, 5, rng)
    with pytest.raises(ValueError, match="theta0: expected shape"):
        smp.generate(GIVEN[:7], 5, rng)
    with pytest.raises(ValueError, match="s_target: expected a position within"):
        smp.generate(GIVEN, 5, rng, s_target=np.array([5.0, 0, 1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="K:"):
        smp.generate(GIVEN, 0, rng)
    with pytest.raises(ValueError, match="mse_tol"):
        CVAESampler(tiny[0], fetch_model=fm, mse_tol=0.0)


# ---------------------------------------------------------------- shipped weights
@pytest.mark.skipif(not SHIPPED.is_file(), reason="shipped CVAE weights not present (models/cvae/cvae.pt)")
def test_shipped_model_given_configuration(fm):
    assert SHIPPED.stat().st_size < 1_000_000
    rng = np.random.default_rng(0)
    smp = CVAESampler(fetch_model=fm, n_samples=100, k=20)
    cs = smp.generate(GIVEN, 20, rng)
    assert not cs.fallback, cs.note
    assert np.all(_pose_mse(fm, cs.theta, fm.fk(GIVEN)) <= 0.02)
    assert np.all(fm.within_limits(cs.theta))
    # 3 DLS steps (the default) leave up to ~4e-6 on the worst of 20; 4 steps reach < 1e-9.
    ref3 = CVAESampler(fetch_model=fm, refine=True, refine_iters=3).generate(GIVEN, 20, np.random.default_rng(0))
    assert not ref3.fallback and np.max(ref3.pose_error) < 1e-4
    ref = CVAESampler(fetch_model=fm, refine=True, refine_iters=4).generate(GIVEN, 20, np.random.default_rng(0))
    assert not ref.fallback and np.max(ref.pose_error) < 1e-6
    # Diversity: the candidates are not all theta0 (Table 1 spreads ~0.05 rad per joint).
    assert np.mean(np.std(cs.theta - GIVEN, axis=0)) > 0.01


def test_theta0_a_hair_past_a_limit_is_drawn_around_the_limit():
    """A measured state (physics plant sag) 1 mrad past a limit still gets candidates within the
    limits; 0.1 rad past it is an error naming the joint."""
    from services.domain.errors import DarcValueError
    from services.domain.scenario import THETA_GIVEN
    from services.sampler.sampler import LIMIT_TOLERANCE, CVAESampler

    model = FetchModel()
    s = CVAESampler(fetch_model=model)
    th = np.array(THETA_GIVEN, dtype=float)
    th[2] = model.limits.lower[2] - 0.001
    cs = s.generate(th, 5, 0)
    assert np.all(model.within_limits(cs.theta))
    th[2] = model.limits.lower[2] - 5 * LIMIT_TOLERANCE
    with pytest.raises(DarcValueError, match="theta0: expected joint 2 within"):
        s.generate(th, 5, 0)
