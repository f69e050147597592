"""The kinematic plant mirrored into pybullet (DIRECT by default, GUI on request).

Integration is :class:`~services.simulator.plant.KinematicPlant`'s (eq. (2), joint limits), so
a pybullet episode equals an in-process one step for step; pybullet holds the robot's bodies
from our URDF for visualisation, contact queries and a cross-check of the kinematics
(``ee_from_pybullet`` vs Pinocchio, tested).
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from services.domain.robot import ARM_JOINTS, EE_FRAME, FetchModel
from services.simulator.plant import KinematicPlant, RobotState


class PybulletPlant(KinematicPlant):
    def __init__(self, model: FetchModel, dt: float = 0.1, gui: bool = False):
        super().__init__(model, dt)
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet: could not connect (GUI needs a display; use DIRECT)")
        self.body = pb.loadURDF(str(model.urdf), useFixedBase=False, physicsClientId=self.client)
        names = {}
        for j in range(pb.getNumJoints(self.body, physicsClientId=self.client)):
            info = pb.getJointInfo(self.body, j, physicsClientId=self.client)
            names[info[1].decode()] = j
            names["link:" + info[12].decode()] = j
        self._arm_idx = [names[n] for n in ARM_JOINTS]
        self._torso_idx = names["torso_lift_joint"]
        self._ee_link = names["link:" + EE_FRAME]
        self._com = np.array(pb.getDynamicsInfo(self.body, -1, physicsClientId=self.client)[3])

    def _sync(self) -> None:
        x, y, phi = self._base
        c, s = np.cos(phi), np.sin(phi)
        com = np.array([x, y, 0.0]) + np.array([c * self._com[0] - s * self._com[1], s * self._com[0] + c * self._com[1], self._com[2]])
        quat = pb.getQuaternionFromEuler([0.0, 0.0, phi])
        pb.resetBasePositionAndOrientation(self.body, com.tolist(), quat, physicsClientId=self.client)
        pb.resetJointState(self.body, self._torso_idx, self.model.torso, physicsClientId=self.client)
        for j, q in zip(self._arm_idx, self._arm):
            pb.resetJointState(self.body, j, float(q), physicsClientId=self.client)

    def reset(self, base, arm) -> RobotState:
        st = super().reset(base, arm)
        self._sync()
        return st

    def apply(self, u) -> RobotState:
        st = super().apply(u)
        self._sync()
        return st

    def ee_from_pybullet(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), rotation matrix (3, 3)) of the gripper link as pybullet computes it."""
        ls = pb.getLinkState(self.body, self._ee_link, computeForwardKinematics=True, physicsClientId=self.client)
        pos, quat = np.array(ls[4]), ls[5]
        return pos, np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None
