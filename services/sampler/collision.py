"""Self-collision of candidate configurations on our URDF's primitive shapes (Pinocchio +
coal). Pairs of links joined by one joint touch by construction and are not checked.

A batch of configurations is checked in one Pinocchio call (``computeCollisionsInParallel`` on
one thread, the same coal calls as a loop of ``computeCollisions``); the narrow phase of the 48
pairs (about 4-8 us per configuration) is what is left of the cost.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from services.domain.robot import FetchModel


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
        self.theta_to_q = ThetaToQ(model)
        if self.model.nq != model.model.nq:
            raise RuntimeError(f"collision model: expected nq = {model.model.nq} but found {self.model.nq}")

    def colliding(self, theta: np.ndarray) -> np.ndarray:
        """(N, 8) -> (N,) bool: any checked pair in collision, one batched Pinocchio call
        (equal to :meth:`colliding_reference`, tested)."""
        th = np.atleast_2d(np.asarray(theta, dtype=float))
        if len(th) == 0:
            return np.zeros(0, dtype=bool)
        q = self.theta_to_q(th)
        return np.asarray(pin.computeCollisionsInParallel(1, self._pool, q.T, True, False), dtype=bool)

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
