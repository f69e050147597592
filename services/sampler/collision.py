"""Self-collision of candidate configurations on our URDF's primitive shapes (Pinocchio +
coal). Pairs of links joined by one joint touch by construction and are not checked.

A batch of configurations is checked in one Pinocchio call (``computeCollisionsInParallel`` on
one thread, the same coal calls as a loop of ``computeCollisions``); the narrow phase of the 48
pairs (about 4-8 us per configuration) is what is left of the cost.

Before that call a compiled broad phase proves most configurations free (issue 17): each shape
is enclosed in an oriented box (a box is its own; a cylinder its bounding box) and a pair is
free if the two boxes' bounding spheres, or else one of the 15 separating axes of the two
boxes, leave a gap above :data:`BROAD_MARGIN`. Only configurations with a pair not proven
apart go to coal, so the answer is coal's on every row (tested against the plain loop).
"""

from __future__ import annotations

import math
import warnings

import coal
import numpy as np
import pinocchio as pin

from services.domain.fastfk import joint_chain
from services.domain.jit import njit
from services.domain.robot import FetchModel

BROAD_MARGIN = 1e-4
"""m: a pair counts as proven apart only with at least this gap between its enclosing boxes
(far above the rounding of the box arithmetic, ~1e-15 m)."""


@njit(cache=True, nogil=True)
def _joint_frames(th, Rs, ps, ax, JR, Jp):  # pragma: no cover - compiled
    """World frames of the chain's joints for one configuration th (8,): JR (9, 3, 3), Jp (9, 3),
    index 0 the universe (FastFK's chain walk)."""
    for i in range(3):
        Jp[0, i] = 0.0
        for j in range(3):
            JR[0, i, j] = 1.0 if i == j else 0.0
    T = np.empty((3, 3))
    for k in range(Rs.shape[0]):
        for i in range(3):
            Jp[k + 1, i] = Jp[k, i] + JR[k, i, 0] * ps[k, 0] + JR[k, i, 1] * ps[k, 1] + JR[k, i, 2] * ps[k, 2]
            for j in range(3):
                T[i, j] = JR[k, i, 0] * Rs[k, 0, j] + JR[k, i, 1] * Rs[k, 1, j] + JR[k, i, 2] * Rs[k, 2, j]
        c, s = math.cos(th[k]), math.sin(th[k])
        a = ax[k]
        b, d = (a + 1) % 3, (a + 2) % 3
        for i in range(3):
            JR[k + 1, i, a] = T[i, a]
            JR[k + 1, i, b] = T[i, b] * c + T[i, d] * s
            JR[k + 1, i, d] = -T[i, b] * s + T[i, d] * c


@njit(cache=True, nogil=True)
def _boxes_apart(Ra, ha, Rb, hb, t, margin):  # pragma: no cover - compiled
    """Whether two oriented boxes (rotations Ra, Rb (3, 3), half-extents ha, hb (3,), centre
    offset t = cb - ca (3,)) are apart by more than ``margin`` along one of the 15 separating
    axes (the 9 edge-edge axes unnormalised: a gap > margin there is one > margin / |L|)."""
    C = np.empty((3, 3))
    A = np.empty((3, 3))
    ta = np.empty(3)
    for i in range(3):
        ta[i] = Ra[0, i] * t[0] + Ra[1, i] * t[1] + Ra[2, i] * t[2]
        for j in range(3):
            C[i, j] = Ra[0, i] * Rb[0, j] + Ra[1, i] * Rb[1, j] + Ra[2, i] * Rb[2, j]
            A[i, j] = abs(C[i, j]) + 1e-12
    for i in range(3):  # the axes of a
        if abs(ta[i]) > ha[i] + hb[0] * A[i, 0] + hb[1] * A[i, 1] + hb[2] * A[i, 2] + margin:
            return True
    for j in range(3):  # the axes of b
        tb = ta[0] * C[0, j] + ta[1] * C[1, j] + ta[2] * C[2, j]
        if abs(tb) > ha[0] * A[0, j] + ha[1] * A[1, j] + ha[2] * A[2, j] + hb[j] + margin:
            return True
    for i in range(3):  # a_i x b_j
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            ra = ha[i1] * A[i2, j] + ha[i2] * A[i1, j]
            rb = hb[j1] * A[i, j2] + hb[j2] * A[i, j1]
            if abs(ta[i2] * C[i1, j] - ta[i1] * C[i2, j]) > ra + rb + margin:
                return True
    return False


@njit(cache=True, nogil=True)
def _proven_free(theta, Rs, ps, ax, gj, gR, gp, gh, grad, pairs, margin, out):  # pragma: no cover - compiled
    """out[n] = every pair of configuration theta[n] proven apart by its enclosing boxes.

    theta (N, 8); per shape g: parent joint gj (G,), placement in it gR (G, 3, 3), gp (G, 3),
    half-extents gh (G, 3), bounding radius grad (G,); pairs (P, 2)."""
    G = gj.shape[0]
    JR, Jp = np.empty((Rs.shape[0] + 1, 3, 3)), np.empty((Rs.shape[0] + 1, 3))
    WR, Wp = np.empty((G, 3, 3)), np.empty((G, 3))
    t = np.empty(3)
    for n in range(theta.shape[0]):
        _joint_frames(theta[n], Rs, ps, ax, JR, Jp)
        for g in range(G):
            j = gj[g]
            for i in range(3):
                Wp[g, i] = Jp[j, i] + JR[j, i, 0] * gp[g, 0] + JR[j, i, 1] * gp[g, 1] + JR[j, i, 2] * gp[g, 2]
                for k in range(3):
                    WR[g, i, k] = JR[j, i, 0] * gR[g, 0, k] + JR[j, i, 1] * gR[g, 1, k] + JR[j, i, 2] * gR[g, 2, k]
        free = True
        for p in range(pairs.shape[0]):
            a, b = pairs[p, 0], pairs[p, 1]
            for i in range(3):
                t[i] = Wp[b, i] - Wp[a, i]
            if math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2]) > grad[a] + grad[b] + margin:
                continue
            if not _boxes_apart(WR[a], gh[a], WR[b], gh[b], t, margin):
                free = False
                break
        out[n] = free


def _enclosing_box(geometry) -> np.ndarray:
    """Half-extents (3,) of the box enclosing a coal shape in its own frame (a cylinder's axis is z)."""
    if isinstance(geometry, coal.Box):
        return np.array(geometry.halfSide, dtype=float)
    if isinstance(geometry, coal.Cylinder):
        return np.array([geometry.radius, geometry.radius, geometry.halfLength])
    if isinstance(geometry, coal.Sphere):
        return np.full(3, geometry.radius)
    raise RuntimeError(f"collision broad phase: unsupported shape {type(geometry).__name__}")


class ThetaToQ:
    """``FetchModel.theta_to_q`` with one numpy call per joint kind (no loop over joints):
    ``ThetaToQ(model)(theta (N, 8)) -> q (N, nq)``, equal to it bit for bit (tested)."""

    def __init__(self, model: FetchModel):
        m = model.model
        nq = np.array([m.joints[j].nq for j in range(1, m.njoints)])
        iq = np.array([m.joints[j].idx_q for j in range(1, m.njoints)])
        self.nq = m.nq
        self.th1, self.q1 = np.flatnonzero(nq == 1), iq[nq == 1]
        self.th2, self.q2 = np.flatnonzero(nq == 2), iq[nq == 2]
        self.q2s = self.q2 + 1

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        q = np.empty((theta.shape[0], self.nq))
        q[:, self.q1] = theta[:, self.th1]
        c = theta[:, self.th2]
        q[:, self.q2] = np.cos(c)
        q[:, self.q2s] = np.sin(c)
        return q


def history_free(gdata: pin.GeometryData) -> None:
    """Make every collision request of ``gdata`` start GJK from coal's default guess.

    By default coal starts each pair's GJK from the separating direction that pair's previous
    query cached, so an answer depended on the queries before it: of 20 000 random rows
    (seed 0), row 9623, with the gripper 9.4 mm inside the torso, was reported free after the
    rows before it and colliding alone. Each request's cached-guess switch is turned off too
    (coal 3 still honours it, though deprecated, whatever ``gjk_initial_guess`` says)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        for req in gdata.collisionRequests:
            req.gjk_initial_guess = coal.GJKInitialGuess.DefaultGuess
            req.enable_cached_gjk_guess = False


class SelfCollision:
    """``SelfCollision(model).colliding(theta (N, 8)) -> (N,) bool``."""

    def __init__(self, model: FetchModel):
        self.fm = model
        full = model.full_model
        geom = pin.buildGeomFromUrdf(full, str(model.urdf), pin.GeometryType.COLLISION)
        tid = full.getJointId("torso_lift_joint")
        q = pin.neutral(full)
        q[full.idx_qs[tid]] = model.torso
        locked = [full.getJointId(n) for n in ("l_wheel_joint", "r_wheel_joint", "torso_lift_joint")]
        self.model, self.geom = pin.buildReducedModel(full, geom, locked, q)
        self.geom.addAllCollisionPairs()
        par = self.model.parents
        for cp in list(self.geom.collisionPairs):
            a = self.geom.geometryObjects[cp.first].parentJoint
            b = self.geom.geometryObjects[cp.second].parentJoint
            if a == b or par[a] == b or par[b] == a:
                self.geom.removeCollisionPair(cp)
        self.data = self.model.createData()
        self.gdata = pin.GeometryData(self.geom)
        self.pairs = [(self.geom.geometryObjects[cp.first].name, self.geom.geometryObjects[cp.second].name)
                      for cp in self.geom.collisionPairs]
        # The batch path: one C++ call over all rows (same coal calls as the per-row loop).
        self._pool = pin.GeometryPool(self.model, self.geom, 1)
        for gd in (self.gdata, *self._pool.getGeometryDatas()):
            history_free(gd)
        self.theta_to_q = ThetaToQ(model)
        self.broad = self._broad_phase_data()  # what _proven_free reads after theta
        self.proven_free(np.zeros((1, 8)))  # compile / load the cache now
        if self.model.nq != model.model.nq:
            raise RuntimeError(f"collision model: expected nq = {model.model.nq} but found {self.model.nq}")

    def colliding(self, theta: np.ndarray) -> np.ndarray:
        """(N, 8) -> (N,) bool: any checked pair in collision, one batched Pinocchio call
        (equal to :meth:`colliding_reference`, tested)."""
        th = np.atleast_2d(np.asarray(theta, dtype=float))
        if len(th) == 0:
            return np.zeros(0, dtype=bool)
        return self.colliding_unproven(th, self._proven_free(np.ascontiguousarray(th)))

    def colliding_unproven(self, th: np.ndarray, free: np.ndarray) -> np.ndarray:
        """:meth:`colliding` of th (N, 8) float64 whose broad phase ``free`` (N,) bool is known
        (:func:`_proven_free` on :attr:`broad` and :data:`BROAD_MARGIN`): coal decides the rows
        not proven free."""
        out = np.zeros(len(th), dtype=bool)
        rest = np.flatnonzero(~free)
        if len(rest):
            q = self.theta_to_q(th[rest])
            out[rest] = np.asarray(pin.computeCollisionsInParallel(1, self._pool, q.T, True, False), dtype=bool)
        return out

    def proven_free(self, theta: np.ndarray) -> np.ndarray:
        """(N, 8) -> (N,) bool: rows the broad phase proves free (every pair's enclosing boxes
        apart by more than :data:`BROAD_MARGIN`); False means 'ask coal', not 'colliding'."""
        return self._proven_free(np.ascontiguousarray(np.atleast_2d(theta), dtype=np.float64))

    def _proven_free(self, th: np.ndarray) -> np.ndarray:
        """:meth:`proven_free` of th (N, 8), float64 and C-contiguous already."""
        out = np.empty(len(th), dtype=np.bool_)
        _proven_free(th, *self.broad, BROAD_MARGIN, out)
        return out

    def _broad_phase_data(self) -> tuple:
        """The arrays :func:`_proven_free` reads: the chain, then each shape's parent joint,
        placement, enclosing half-extents and bounding radius, and the checked pairs."""
        objs = self.geom.geometryObjects
        gj = np.array([o.parentJoint for o in objs], dtype=np.int64)
        gR = np.array([o.placement.rotation for o in objs], dtype=float)
        gp = np.array([o.placement.translation for o in objs], dtype=float)
        gh = np.array([_enclosing_box(o.geometry) for o in objs])
        pairs = np.array([(cp.first, cp.second) for cp in self.geom.collisionPairs], dtype=np.int64).reshape(-1, 2)
        return (*joint_chain(self.model), gj, gR, gp, gh, np.linalg.norm(gh, axis=1), pairs)

    def colliding_reference(self, theta: np.ndarray) -> np.ndarray:
        """:meth:`colliding` as a Python loop of ``pin.computeCollisions`` per row (the reference)."""
        q = self.fm.theta_to_q(np.atleast_2d(theta))
        out = np.empty(len(q), dtype=bool)
        for n in range(len(q)):
            out[n] = pin.computeCollisions(self.model, self.data, self.geom, self.gdata, q[n], True)
        return out

    def first_free(self, theta: np.ndarray, k: int) -> tuple[np.ndarray, int]:
        """Indices of the first ``k`` collision-free rows of ``theta`` (N, 8), in order, and the
        number of colliding rows passed over."""
        q = self.fm.theta_to_q(np.atleast_2d(theta))
        free, n_coll = [], 0
        cc, model, data, geom, gdata = pin.computeCollisions, self.model, self.data, self.geom, self.gdata
        for n in range(len(q)):
            if cc(model, data, geom, gdata, q[n], True):
                n_coll += 1
            else:
                free.append(n)
                if len(free) == k:
                    break
        return np.array(free, dtype=int), n_coll

    def colliding_pairs(self, theta: np.ndarray) -> list[tuple[str, str]]:
        q = self.fm.theta_to_q(np.atleast_2d(theta))[0]
        pin.computeCollisions(self.model, self.data, self.geom, self.gdata, q, False)
        return [p for k, p in enumerate(self.pairs) if self.gdata.collisionResults[k].isCollision()]
