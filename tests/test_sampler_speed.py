"""The sampler's fast path (issue 17) against straightforward references, bit for bit.

A candidate set is a function of (theta0, seed, step): the compiled filter, the batched
self-collision check, the vectorised theta -> q map and the sampler's own f(theta0) must give
exactly (np.array_equal, not allclose) what the per-row numpy / Pinocchio code gives.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numba import njit
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.domain.candidates import CandidateSet, dls_refine
from services.domain.fastfk import FastFK, _fk, chain, ee_pose
from services.domain.robot import NTHETA, FetchModel, wrap_angle
from services.domain.scenario import THETA_GIVEN
from services.sampler.collision import BROAD_MARGIN, SelfCollision, ThetaToQ
from services.sampler.sampler import CVAESampler, _limit_state, _unwrap_offset, filter_reference

GIVEN = np.array(THETA_GIVEN, dtype=float)


@pytest.fixture(scope="module")
def fm():
    return FetchModel()


@pytest.fixture(scope="module")
def coll(fm):
    return SelfCollision(fm)


@pytest.fixture(scope="module")
def samplers(fm):
    return {"cvae": CVAESampler(fetch_model=fm, refine=True), "cvae-raw": CVAESampler(fetch_model=fm)}


def _configs(fm, rng, n):
    """Random configurations within limits, continuous joints far outside [-pi, pi] too."""
    th = fm.random_theta(rng, n)
    th[:, fm.limits.continuous] *= rng.uniform(-8, 8, (n, int(fm.limits.continuous.sum())))
    return th


def test_theta_to_q_equals_the_model_loop(fm):
    rng = np.random.default_rng(0)
    f = ThetaToQ(fm)
    for n in (1, 2, 7, 20, 100, 3000):
        th = _configs(fm, rng, n)
        assert np.array_equal(f(th), fm.theta_to_q(th))


def test_batched_collision_equals_the_per_row_loop(fm, coll):
    rng = np.random.default_rng(1)
    th = _configs(fm, rng, 3000)
    fast, ref = coll.colliding(th), coll.colliding_reference(th)
    assert 0.05 < ref.mean() < 0.95  # both colliding and free rows are compared
    assert np.array_equal(fast, ref)
    for n in (0, 1, 3, 20):
        assert np.array_equal(coll.colliding(th[:n]), coll.colliding_reference(th[:n]))
    assert coll.colliding(th[0]).shape == (1,)


@pytest.mark.parametrize("refine", [True, False])
def test_refine_batch_equals_the_statements_it_replaced(fm, refine):
    """The sampler's best-first batch is one compiled call (issue 17): DLS onto s, the limit
    check and the broad phase of rows ``rows``. It equals FastDLS, ``_within`` and
    ``SelfCollision.proven_free`` called one after the other, to the bit, on rows that collide
    and rows that refine off their limits; coal on the rows not proven free gives ``colliding``."""
    smp = CVAESampler(fetch_model=fm, refine=refine)
    rng = np.random.default_rng(4)
    cand = _configs(fm, rng, 400)
    lim = fm.limits
    b = ~lim.continuous
    cand[:50, b] = np.where(rng.random((50, int(b.sum()))) < 0.5, lim.lower[b], lim.upper[b])  # at a limit
    err = rng.normal(0, 1e-3, (400, 6))
    rows = rng.permutation(400)[:300]
    s = fm.fk(cand[7])
    th, er, ok, proven = smp._refine_batch(cand, err, rows, s)
    if refine:
        th_ref, er_ref = smp._dls(cand[rows], s, iters=smp.refine_iters)
        ok_ref = ((th_ref[:, b] >= lim.lower[b]) & (th_ref[:, b] <= lim.upper[b])).all(axis=1)  # numpy's; NaN fails
    else:
        th_ref, er_ref, ok_ref = cand[rows], err[rows], np.ones(len(rows), dtype=bool)
    assert np.array_equal(th.view(np.int64), th_ref.view(np.int64)) and np.array_equal(er.view(np.int64), er_ref.view(np.int64))
    assert np.array_equal(ok, ok_ref) and np.array_equal(proven, smp._collision.proven_free(th_ref))
    hit = smp._collision.colliding_unproven(th, proven)
    assert np.array_equal(hit, smp._collision.colliding_reference(th)) and 0.05 < hit.mean() < 0.95
    assert (not refine) or 0 < np.count_nonzero(~ok) < len(ok)


def _min_distance(coll, theta: np.ndarray) -> float:
    """Coal's smallest distance over the checked pairs of one configuration (< 0: penetration)."""
    q = coll.fm.theta_to_q(theta[None])[0]
    pin.computeDistances(coll.model, coll.data, coll.geom, coll.gdata, q)
    return min(r.min_distance for r in coll.gdata.distanceResults)


def test_broad_phase_proves_only_configurations_that_are_apart(fm, coll):
    """A row the broad phase proves free has every checked pair apart by coal's distance; rows of
    both kinds occur, so 'proven' is neither always nor never; near the Given configuration
    (where the CVAE draws) every row is proven."""
    rng = np.random.default_rng(3)
    th = np.vstack([_configs(fm, rng, 1500), GIVEN + 0.5 * (fm.random_theta(rng, 500) - GIVEN)])
    proven = coll.proven_free(th)
    assert 0.2 < proven.mean() < 0.98
    d = np.array([_min_distance(coll, t) for t in th])
    assert np.all(d[proven] > BROAD_MARGIN - 1e-9)
    assert np.any(d[~proven] < 0.0)  # the rest holds real collisions, which go to coal
    assert coll.proven_free(GIVEN + 0.05 * rng.standard_normal((200, NTHETA))).all()


def test_an_answer_does_not_depend_on_the_queries_before_it(fm, coll):
    """Row 9623 of 20 000 random rows (seed 0) has the gripper 9.4 mm inside the torso. With coal's
    cached GJK guess it was reported free after the rows before it and colliding alone; every
    request starts from coal's default guess now (collision.history_free)."""
    th = fm.random_theta(np.random.default_rng(0), 9624)
    assert _min_distance(coll, th[-1]) < -5e-3  # a real penetration
    assert coll.colliding(th[-1:])[0]
    assert coll.colliding(th)[-1]
    assert coll.colliding_reference(th)[-1]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40), scale=st.floats(0.0, 1.0))
def test_collision_property(fm, coll, seed, n, scale):
    """Rows drawn between the Given configuration and random ones (scale), so that near-contact
    configurations come up as well as clear ones."""
    rng = np.random.default_rng(seed)
    th = GIVEN + scale * (fm.random_theta(rng, n) - GIVEN)
    assert np.array_equal(coll.colliding(th), coll.colliding_reference(th))


def _decoded(smp, rng, theta0, n=100):
    """Decoder output as the filter sees it, with non-finite and off-limit rows mixed in."""
    s = smp.model.fk(theta0)
    cand = smp.decode(theta0, s, n, rng)
    k = rng.integers(0, n, size=6)
    cand[k[0], 3] = np.nan
    cand[k[1], 0] = np.inf
    cand[k[2], 5] = -np.inf
    cand[k[3], 1] = smp.model.limits.upper[1] + 1e-9
    cand[k[4], 2] = smp.model.limits.lower[2]  # on the bound: kept by the limits
    cand[k[5], 7] += 40.0  # a continuous joint far out: kept by the limits
    return cand, s


@pytest.mark.parametrize("mse_tol", [0.02, 2e-4, 1e-30])
def test_compiled_filter_equals_the_numpy_statements(fm, mse_tol):
    smp = CVAESampler(fetch_model=fm, mse_tol=mse_tol)
    rng = np.random.default_rng(2)
    n_kept = 0
    for theta0 in [GIVEN] + list(fm.random_theta(rng, 60, margin=0.05)):
        cand, s = _decoded(smp, rng, theta0)
        fast = smp._filter(cand, s, theta0)
        ref = filter_reference(smp, cand, s, theta0)
        for a, b in zip(fast[:3], ref[:3]):
            assert a.shape == b.shape and np.array_equal(a, b)
        assert fast[3] == ref[3]
        n_kept += len(ref[0])
    if mse_tol == 0.02:
        assert n_kept > 500  # the scores of many kept rows were compared


def test_compiled_filter_at_the_tolerance_boundary(fm):
    """mse_tol set to a row's own MSE as numpy computes it: the row is kept (<=) by both."""
    smp = CVAESampler(fetch_model=fm)
    rng = np.random.default_rng(3)
    cand, s = _decoded(smp, rng, GIVEN)
    ok = np.all(np.isfinite(cand), axis=1) & fm.within_limits(cand)
    err = FastFK(fm)(cand[ok]) - s
    err[:, 3:] = wrap_angle(err[:, 3:])
    for tol in np.mean(err**2, axis=1)[:10]:
        smp.mse_tol = float(tol)
        fast, ref = smp._filter(cand, s, GIVEN), filter_reference(smp, cand, s, GIVEN)
        assert np.array_equal(fast[0], ref[0]) and np.array_equal(fast[2], ref[2])


def test_own_pose_equals_model_fk(fm, samplers):
    smp = samplers["cvae"]
    for th in _configs(fm, np.random.default_rng(4), 200):
        assert np.array_equal(smp._pose(th), fm.fk(th))


def _reference_generate(smp: CVAESampler, theta0, K, seed) -> CandidateSet:
    """The candidate draw written plainly (the code before issue 17's speed-up): FetchModel.fk,
    numpy filter, dls_refine, FetchModel.within_limits and the per-row collision loop."""
    lim = smp.model.limits
    theta0 = np.array(theta0, dtype=float)
    b = ~lim.continuous
    theta0[b] = np.clip(theta0[b], lim.lower[b], lim.upper[b])
    rng = np.random.default_rng(seed)
    s = smp.model.fk(theta0)
    cand = smp.decode(theta0, s, smp.n_samples, rng)
    ok = np.all(np.isfinite(cand), axis=1) & smp.model.within_limits(cand)
    n_lim = int(np.sum(~ok))
    cand = cand[ok]
    err = FastFK(smp.model)(cand) - s
    err[:, 3:] = wrap_angle(err[:, 3:])
    keep = np.mean(err**2, axis=1) <= smp.mse_tol
    cand, err = cand[keep], err[keep]
    n_pose = smp.n_samples - n_lim - len(cand)
    if len(cand) == 0:
        return CandidateSet(theta0[None].copy(), np.zeros(1), True, "no CVAE sample")
    order = np.argsort(np.sum((cand - theta0) ** 2, axis=1) + np.sum(err**2, axis=1), kind="stable")
    th_out, er_out, n_coll, n_ref, pos = [], [], 0, 0, 0
    while sum(len(t) for t in th_out) < K and pos < len(order):
        batch = order[pos: pos + K - sum(len(t) for t in th_out)]
        pos += len(batch)
        th, er = cand[batch], err[batch]
        if smp.refine:
            th, er = dls_refine(smp.model, th, s, iters=smp.refine_iters)
            ok = smp.model.within_limits(th)
            n_ref += int(np.sum(~ok))
            th, er = th[ok], er[ok]
        if len(th):
            free = ~smp._collision.colliding_reference(th)
            n_coll += int(np.sum(~free))
            th, er = th[free], er[free]
        th_out.append(th)
        er_out.append(er)
    cand, err = np.concatenate(th_out), np.concatenate(er_out)
    if len(cand) == 0:
        return CandidateSet(theta0[None].copy(), np.zeros(1), True, "none of the")
    return CandidateSet(cand, np.max(np.abs(err), axis=1), False,
                        f"{len(cand)} of {smp.n_samples} CVAE samples kept ({n_lim} off limits, "
                        f"{n_pose} pose MSE > {smp.mse_tol}, {n_coll} in self-collision")


@pytest.mark.parametrize("name", ["cvae", "cvae-raw"])
def test_generate_equals_the_plain_reference(fm, samplers, name):
    """Episode-like and near-limit theta0 (fallbacks included): theta, pose_error, fallback and
    the start of the note are those of the plain code, bit for bit."""
    smp = samplers[name]
    rng = np.random.default_rng(5)
    lim = fm.limits
    inputs = [GIVEN + rng.normal(0, 0.05, NTHETA) for _ in range(25)] + list(fm.random_theta(rng, 25))
    for _ in range(20):  # bounded joints on, a hair past (within LIMIT_TOLERANCE) or inside a bound
        th = GIVEN + rng.normal(0, 0.05, NTHETA)
        j = int(rng.choice(np.flatnonzero(~lim.continuous)))
        th[j] = (lim.upper[j] + rng.choice([0.0, 0.01, -0.02])) if rng.random() < 0.5 else \
            (lim.lower[j] - rng.choice([0.0, 0.01, -0.02]))
        inputs.append(th)
    n_fallback = 0
    for i, th in enumerate(inputs):
        seed = int(rng.integers(2**32))
        K = int(rng.choice([1, 5, 20, 50]))
        got, ref = smp.generate(th, K, seed), _reference_generate(smp, th, K, seed)
        assert got.fallback == ref.fallback, i
        assert got.theta.shape == ref.theta.shape and np.array_equal(got.theta, ref.theta), i
        assert np.array_equal(got.pose_error, ref.pose_error), i
        assert got.note.startswith(ref.note), (got.note, ref.note)
        n_fallback += got.fallback
    assert 0 < n_fallback < len(inputs)  # both branches compared


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), spread=st.sampled_from([0.1, 3.0, 40.0, 1e6]))
def test_decode_unwrap_equals_the_numpy_statements(fm, seed, spread):
    """decode()'s compiled offset of the continuous joints against the numpy statements it
    replaced, bit for bit, with angles from near zero to far outside [-pi, pi] and odd multiples of pi."""
    rng = np.random.default_rng(seed)
    cont = fm.limits.continuous
    theta0 = GIVEN + rng.normal(0, spread, NTHETA)
    theta0[rng.integers(0, NTHETA)] = rng.integers(-9, 10) * np.pi
    offset_ref = np.where(cont, theta0 - wrap_angle(theta0), 0.0)
    offset, th0w = np.empty(NTHETA), np.empty(NTHETA)
    _unwrap_offset(theta0, cont, offset, th0w)
    assert np.array_equal(offset, offset_ref)
    assert np.array_equal(th0w, theta0 - offset_ref)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_limit_clip_equals_np_clip(seed):
    """The sampler's compiled clip of theta0 against np.clip, bit for bit, on values at, beyond
    and within bounds that include signed zeros."""
    rng = np.random.default_rng(seed)
    lo = rng.choice([-1.0, -0.0, 0.0, -2.5], NTHETA)
    hi = lo + rng.choice([0.0, 1e-300, 1.0, 3.0], NTHETA)
    bounded = rng.random(NTHETA) < 0.7
    x = np.where(rng.random(NTHETA) < 0.5, rng.choice([lo, hi, -lo, -hi], axis=0), rng.uniform(-4, 4, NTHETA))
    got = x.copy()
    assert _limit_state(got, bounded, lo, hi, np.full(NTHETA, -np.inf), np.full(NTHETA, np.inf)) == -1
    ref = x.copy()
    ref[bounded] = np.clip(ref[bounded], lo[bounded], hi[bounded])
    assert np.array_equal(got.view(np.int64), ref.view(np.int64))


@njit(cache=False)
def _fk_full_products(theta, Rs, ps, ax, Ree, pee, out):  # pragma: no cover - compiled
    """The batch FK as full 3 x 3 products: p += R p_k, T = R R_k, R = T Rot(axis, q) (the
    reference the short form of services.domain.fastfk._fk must equal)."""
    R, T, A, p = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
    for n in range(theta.shape[0]):
        R[:] = np.eye(3)
        p[:] = 0.0
        for k in range(Rs.shape[0]):
            for i in range(3):
                p[i] += R[i, 0] * ps[k, 0] + R[i, 1] * ps[k, 1] + R[i, 2] * ps[k, 2]
            for i in range(3):
                for j in range(3):
                    T[i, j] = R[i, 0] * Rs[k, 0, j] + R[i, 1] * Rs[k, 1, j] + R[i, 2] * Rs[k, 2, j]
            c, s = math.cos(theta[n, k]), math.sin(theta[n, k])
            a = ax[k]
            b, d = (a + 1) % 3, (a + 2) % 3
            A[:] = 0.0
            A[a, a], A[b, b], A[b, d], A[d, b], A[d, d] = 1.0, c, -s, s, c
            for i in range(3):
                for j in range(3):
                    R[i, j] = T[i, 0] * A[0, j] + T[i, 1] * A[1, j] + T[i, 2] * A[2, j]
        ee_pose(R, p, Ree, pee, T, out[n])  # the end-effector part is shared


@pytest.mark.parametrize("placements", ["ours", "rotated"])
def test_batch_fk_equals_the_full_products(fm, placements):
    """The filter's FK drops the terms of its products with an exact 0 or 1 factor. On our chain
    (identity placement rotations) and on one with rotated placements it equals the full products
    to the bit on random rows. Where joint angles are exactly 0 or multiples of pi / 2, an exactly
    zero rotation entry may take the other sign of zero, and so may an angle of 0 or pi that
    atan2 gives from it (+-0, +-pi); nothing else differs (the decoded candidates the filter
    sees are never exact)."""
    Rs, ps, ax, Ree, pee = chain(fm)
    rng = np.random.default_rng(11)
    if placements == "rotated":
        Rs = np.array([pin.exp3(rng.normal(size=3)) for _ in Rs])
        Ree = pin.exp3(rng.normal(size=3))
    th = rng.uniform(-7.0, 7.0, (200_000, NTHETA))
    got, ref = np.empty((len(th), 6)), np.empty((len(th), 6))
    _fk(th, Rs, ps, ax, Ree, pee, got)
    _fk_full_products(th, Rs, ps, ax, Ree, pee, ref)
    assert np.array_equal(got.view(np.int64), ref.view(np.int64))
    th[rng.random(th.shape) < 0.3] = 0.0
    special = rng.random(th.shape) < 0.2
    th[special] = rng.integers(-4, 5, int(special.sum())) * (np.pi / 2)
    _fk(th, Rs, ps, ax, Ree, pee, got)
    _fk_full_products(th, Rs, ps, ax, Ree, pee, ref)
    assert np.array_equal(got[:, :3], ref[:, :3])
    differ = got.view(np.int64) != ref.view(np.int64)
    assert np.all((np.abs(ref[differ]) == np.pi) | (ref[differ] == 0.0))
    assert np.array_equal(np.abs(got), np.abs(ref))


def test_single_configuration_fk_equals_the_batch_of_one(fm):
    """``FetchModel.fk`` of one (8,) configuration (the plant's every step) takes its own short
    path; it must give what the batch path gives for that configuration, to the bit."""
    rng = np.random.default_rng(7)
    th = _configs(fm, rng, 2000)
    batch = fm.fk(th)
    single = np.array([fm.fk(t) for t in th])
    assert np.array_equal(single, batch)
    assert np.array_equal(np.array([fm.fk_unchecked(t) for t in th]), batch)


def _commands(rng, lim, n: int) -> np.ndarray:
    """(n, 9) commands inside, exactly at and past +-u_max, with +-0 and a few NaN."""
    u = rng.uniform(-2, 2, (n, 9)) * lim.u_max
    at = rng.random(u.shape) < 0.1
    u[at] = (np.where(rng.random(u.shape) < 0.5, -1.0, 1.0) * lim.u_max)[at]
    u[rng.random(u.shape) < 0.05] = 0.0
    u[rng.random(u.shape) < 0.05] = -0.0
    u[rng.random(u.shape) < 0.01] = np.nan
    return u


def test_integrate_equals_the_statement_it_replaced(fm):
    """``FetchModel.integrate`` of one configuration (compiled, issue 17): equal to
    ``clip_theta(concatenate(...))`` of the clipped command to the bit, with saturating and
    non-saturating commands, +-0, NaN, and joints driven past their limits."""
    rng = np.random.default_rng(8)
    lim = fm.limits
    bits = lambda a: a.view(np.int64)  # noqa: E731
    for u in _commands(rng, lim, 2000):
        th = _configs(fm, rng, 1)[0]
        uc = np.clip(u, -lim.u_max, lim.u_max)
        ref = fm.clip_theta(np.concatenate([[th[0] + 0.1 * uc[1]], th[1:] + 0.1 * uc[2:]]))
        got, got_uc = fm.integrate(th, u, 0.1)
        assert np.array_equal(bits(got), bits(ref)) and np.array_equal(bits(got_uc), bits(uc))
        assert np.array_equal(bits(fm.saturate(u)), bits(uc))  # what the plants and the planner's lag memory apply
    U = rng.uniform(-2, 2, (50, 9)) * lim.u_max
    assert np.array_equal(fm.saturate(U), np.vstack([fm.saturate(u) for u in U]))


def test_kinematic_plant_step_equals_eq2_in_numpy(fm):
    """``KinematicPlant.apply`` (one compiled pass, issue 17) equals the numpy statements it
    replaced to the bit: ``integrate`` for the joints, ``x + dt v cos(phi)`` and
    ``y + dt v sin(phi)`` with the heading before the step, saturated = ``(uc != u).any()``,
    ee = f(theta) moved by the base."""
    from services.simulator.plant import KinematicPlant

    rng = np.random.default_rng(10)
    lim = fm.limits
    plant = KinematicPlant(fm, dt=0.1)
    th = _configs(fm, rng, 1)[0]
    st = plant.reset(np.array([0.3, -0.2, th[0]]), th[1:])
    U = _commands(rng, lim, 400)
    U[np.isnan(U)] = 0.5 * lim.u_max[np.isnan(U).nonzero()[1]]  # the plant takes finite commands
    for u in U:
        x, y, phi = st.base
        th1, uc = fm.integrate(list(st.theta), u, 0.1)  # a list: integrate's numpy statements
        base = np.array([x + 0.1 * uc[0] * np.cos(phi), y + 0.1 * uc[0] * np.sin(phi), th1[0]])
        ee = fm.fk(th1)
        ee[:2] += base[:2]
        st = plant.apply(u)
        for a, b in ((st.base, base), (st.theta, th1), (st.ee, ee)):
            assert np.array_equal(a.view(np.int64), b.view(np.int64))
        assert st.saturated == bool((uc != u).any())
    keep = plant.state().theta.copy()
    st.theta[:] = 9.0  # a caller writing into a state it was given does not move the plant
    assert np.array_equal(plant.state().theta, keep)


def test_pose_error_of_one_pose_equals_the_batch_path():
    """``pose_error`` of one (6,) pose (the simulator's every step: compiled) equals its numpy
    statements, which the batch path runs, to the bit: angles near and at +-pi, whole turns."""
    from services.domain.cost import pose_error

    rng = np.random.default_rng(11)
    S = rng.uniform(-4 * np.pi, 4 * np.pi, (3000, 6))
    R = S + rng.normal(0, 1, S.shape) * (rng.random(S.shape) < 0.7)
    R[rng.random(S.shape) < 0.1] = np.pi
    S[rng.random(S.shape) < 0.1] = -np.pi
    single = np.array([pose_error(a, b) for a, b in zip(S, R)])
    assert np.array_equal(single.view(np.int64), pose_error(S, R).view(np.int64))


@pytest.mark.parametrize("tol", [0.0, 1e-3])
def test_within_limits_equals_its_numpy_statements(fm, tol):
    """``within_limits`` of float64 rows (compiled, issue 17) gives the numpy statements'
    answer: inside, exactly at, just past the limits (by tol), NaN; one row, many, none."""
    rng = np.random.default_rng(12)
    lim = fm.limits
    b = ~lim.continuous
    th = _configs(fm, rng, 2000)
    at = rng.random(th.shape) < 0.05
    edge = np.where(rng.random(th.shape) < 0.5, lim.lower - tol, lim.upper + tol)
    th[at] = edge[at]
    past = rng.random(th.shape) < 0.02
    th[past] = (edge + np.where(edge < 0, -1e-12, 1e-12))[past]
    th[rng.random(th.shape) < 0.005] = np.nan
    ref = ((th[:, b] >= lim.lower[b] - tol) & (th[:, b] <= lim.upper[b] + tol)).all(axis=1)
    assert 0.05 < ref.mean() < 0.95
    assert np.array_equal(fm.within_limits(th, tol), ref)
    assert np.array_equal(np.concatenate([fm.within_limits(t, tol) for t in th]), ref)
    assert fm.within_limits(th[:0], tol).shape == (0,)


def test_numpy_decoder_equals_its_numpy_statements(fm):
    """The CVAE decoder's elementwise steps are compiled (issue 17): the input row, bias + ReLU,
    the head. Its output equals the numpy statements they replace to the bit (the products stay
    numpy's float32 matmuls), over configurations across the joint space."""
    smp = CVAESampler(fetch_model=fm)
    D = smp._np_decoder

    def reference(xi, s, theta0):
        cond = np.concatenate([(s - D.s_mean) / D.s_std, (theta0 - D.t_mean) / D.t_std])
        h = np.empty((len(xi), xi.shape[1] + len(cond)), dtype=np.float32)
        h[:, : xi.shape[1]], h[:, xi.shape[1]:] = xi, cond
        for W, b in zip(D.W[:2], D.b[:2]):
            h = h @ W
            h += b
            np.maximum(h, 0.0, out=h)
        return theta0 + D.delta_scale * (h @ D.W[2] + D.b[2]).astype(np.float64)

    from services.sampler.sampler import _bias_relu

    h = np.array([[-0.0, 0.0, -1e-30, 1e-30, np.nan, -np.inf, 3.0, -0.0]], dtype=np.float32)
    b = np.array([-0.0, -0.0, 0.0, 0.0, 1.0, 1.0, -3.0, 0.0], dtype=np.float32)
    ref = h + b
    np.maximum(ref, 0.0, out=ref)
    _bias_relu(h, b)  # signed zeros, NaN, -inf: numpy's maximum to the bit
    assert np.array_equal(h.view(np.int32), ref.view(np.int32))
    rng = np.random.default_rng(13)
    for _ in range(200):
        th0 = fm.random_theta(rng, 1)[0]
        xi = rng.standard_normal((100, D.W[0].shape[0] - 14)) * rng.uniform(0.1, 3)
        s = fm.fk(th0)
        assert np.array_equal(D(xi, s, th0).view(np.int64), reference(xi, s, th0).view(np.int64))


def test_clip_theta_of_one_configuration_equals_np_clip(fm):
    """``clip_theta`` of one (8,) configuration takes a compiled pass; it equals np.clip on the
    bounded joints (the statement it replaces, which the batch path still runs) to the bit, with
    joints inside, exactly at and past their limits and NaN, and leaves the continuous ones."""
    rng = np.random.default_rng(9)
    lim = fm.limits
    b = ~lim.continuous
    span = np.where(b, lim.upper - lim.lower, 2 * np.pi)
    th = rng.uniform(np.where(b, lim.lower, -np.pi) - 0.3 * span, np.where(b, lim.upper, np.pi) + 0.3 * span, (3000, NTHETA))
    at = rng.random(th.shape) < 0.1
    th[at] = np.where(rng.random(th.shape) < 0.5, lim.lower, lim.upper)[at]
    th[rng.random(th.shape) < 0.01] = np.nan
    ref = th.copy()
    ref[:, b] = np.clip(ref[:, b], lim.lower[b], lim.upper[b])
    got = np.array([fm.clip_theta(t) for t in th])
    assert np.array_equal(got.view(np.int64), ref.view(np.int64))
    assert np.array_equal(fm.clip_theta(th).view(np.int64), ref.view(np.int64))


def test_draw_rng_gives_default_rngs_stream_in_every_thread():
    """The sampler's seeded draw restores a cached PCG64 state: the same numbers as
    ``np.random.default_rng(seed)``, also when two threads draw for different seeds at once."""
    from concurrent.futures import ThreadPoolExecutor

    from services.domain.candidates import draw_rng

    seeds = [0, 1, 2**31 + 5, np.uint32(4_000_000_000), np.int64(77)] * 40

    def draws(seed):
        return draw_rng(seed).standard_normal(64), np.random.default_rng(seed).standard_normal(64)

    with ThreadPoolExecutor(2) as ex:
        for got, ref in ex.map(draws, seeds):
            assert np.array_equal(got, ref)
    g = np.random.default_rng(3)
    assert draw_rng(g) is g
    assert isinstance(draw_rng(None), np.random.Generator)
    with pytest.raises(ValueError):
        draw_rng(-1)


def test_seeded_normals_are_the_seeds_stream_and_cannot_be_changed():
    """The latent draws' memo gives ``default_rng(seed).standard_normal`` to the bit, on a first
    draw, on a memo hit and after the entry was evicted; its arrays are read-only (a caller that
    wrote into one would change every later draw of that seed); a Generator is drawn from."""
    from services.domain.candidates import NORMALS_CACHE, _normals, seeded_normals

    _normals.cache_clear()
    ref = np.random.default_rng(123).standard_normal((100, 20))
    first = seeded_normals(123, 100, 20)
    assert np.array_equal(first, ref) and seeded_normals(np.int64(123), 100, 20) is first
    with pytest.raises(ValueError):
        first[0, 0] = 0.0
    for seed in range(NORMALS_CACHE + 1):  # evicts 123
        seeded_normals(10_000 + seed, 2, 3)
    again = seeded_normals(123, 100, 20)
    assert again is not first and np.array_equal(again, ref)
    g = np.random.default_rng(123)
    assert np.array_equal(seeded_normals(g, 100, 20), ref)
    assert not np.array_equal(seeded_normals(g, 100, 20), ref)  # the Generator moved on


@pytest.mark.parametrize("name", ["cvae", "cvae-raw"])
def test_generate_from_a_seed_equals_generate_from_its_generator(samplers, name):
    """A draw from an int seed (latent draws from the memo, also on a hit) equals the draw from
    ``default_rng(seed)`` (no memo), candidates and note."""
    smp = samplers[name]
    rng = np.random.default_rng(5)
    for i in range(6):
        theta0 = GIVEN + 0.05 * rng.standard_normal(NTHETA)
        for _ in range(2):
            a = smp.generate(theta0, 20, 900 + i)
            b = smp.generate(theta0, 20, np.random.default_rng(900 + i))
            assert np.array_equal(a.theta, b.theta) and np.array_equal(a.pose_error, b.pose_error)
            assert a.note == b.note
