"""Self-collision of candidate configurations on our URDF's primitive shapes (Pinocchio +
coal). Pairs of links joined by one joint touch by construction and are not checked."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from services.domain.robot import FetchModel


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

    def colliding(self, theta: np.ndarray) -> np.ndarray:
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
