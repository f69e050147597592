"""Differentiable, batched forward kinematics of the Fetch model in torch.

The kinematic chain is read from the Pinocchio model of :class:`FetchModel` (joint placements,
joint axes and the end-effector frame placement), so it matches ``FetchModel.fk`` exactly:
``theta (B, 8) -> s (B, 6) = [x, y, z, roll, pitch, yaw]`` in frame Xi with
``R = Rz(yaw) Ry(pitch) Rx(roll)`` (same formulas as ``robot.rpy_from_matrix``).
Works in float32 and float64 (the dtype of ``theta``) and is differentiable everywhere except
at the gimbal-lock pitch = +-pi/2.
"""

from __future__ import annotations

import numpy as np
import torch

from services.domain.robot import NTHETA, FetchModel

_AXIS_OF = {"RX": 0, "RY": 1, "RZ": 2, "RUBX": 0, "RUBY": 1, "RUBZ": 2}


def _joint_axis(joint) -> np.ndarray:
    """Unit axis (3,) of a revolute Pinocchio joint model."""
    name = joint.shortname().replace("JointModel", "")
    ax = np.zeros(3)
    if name in _AXIS_OF:
        ax[_AXIS_OF[name]] = 1.0
        return ax
    if name in ("RevoluteUnaligned", "RevoluteUnboundedUnaligned"):
        return np.asarray(joint.extract().axis, dtype=float)
    raise ValueError(f"joint: expected a revolute joint model but found {joint.shortname()}")


def rpy_from_matrix_torch(R: torch.Tensor) -> torch.Tensor:
    """ZYX Euler angles of rotation matrices; (B, 3, 3) -> (B, 3) [roll, pitch, yaw]."""
    r = torch.atan2(R[:, 2, 1], R[:, 2, 2])
    p = torch.atan2(-R[:, 2, 0], torch.hypot(R[:, 0, 0], R[:, 1, 0]))
    y = torch.atan2(R[:, 1, 0], R[:, 0, 0])
    return torch.stack([r, p, y], dim=1)


class TorchFK(torch.nn.Module):
    """Forward kinematics ``f(theta)`` as a torch module (no trainable parameters).

    Parameters
    ----------
    fetch_model : FetchModel, optional
        Source of the chain; a default :class:`FetchModel` if omitted.
    """

    def __init__(self, fetch_model: FetchModel | None = None):
        super().__init__()
        m = fetch_model or FetchModel()
        pm = m.model
        rots, trans, axes, idx_v, parents = [], [], [], [], []
        for j in range(1, pm.njoints):
            M = pm.jointPlacements[j]
            rots.append(np.asarray(M.rotation))
            trans.append(np.asarray(M.translation))
            axes.append(_joint_axis(pm.joints[j]))
            idx_v.append(pm.joints[j].idx_v)
            if pm.joints[j].nv != 1:
                raise ValueError(f"joint {pm.names[j]}: expected nv = 1 but found {pm.joints[j].nv}")
            parents.append(pm.parents[j])
        if sorted(idx_v) != list(range(NTHETA)):
            raise ValueError(f"model: expected joint velocity indices 0..{NTHETA - 1} but found {idx_v}")
        self.parents = parents  # parent joint index (0 = universe) of joint j = 1..njoints-1
        frame = pm.frames[m.ee_frame]
        self.ee_parent = int(frame.parentJoint)
        self.idx_v = idx_v
        self.register_buffer("R_place", torch.tensor(np.stack(rots), dtype=torch.float64))
        self.register_buffer("p_place", torch.tensor(np.stack(trans), dtype=torch.float64))
        self.register_buffer("axes", torch.tensor(np.stack(axes), dtype=torch.float64))
        self.register_buffer("R_ee", torch.tensor(np.asarray(frame.placement.rotation), dtype=torch.float64))
        self.register_buffer("p_ee", torch.tensor(np.asarray(frame.placement.translation), dtype=torch.float64))

    @staticmethod
    def _axis_rotation(axis: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Rodrigues rotation about a unit axis (3,) by angles q (B,) -> (B, 3, 3)."""
        c, s = torch.cos(q), torch.sin(q)
        x, y, z = axis[0], axis[1], axis[2]
        C = 1.0 - c
        rows = [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
        return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)

    def placements(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector position (B, 3) and rotation (B, 3, 3)."""
        if theta.ndim != 2 or theta.shape[1] != NTHETA:
            raise ValueError(f"theta: expected shape (B, {NTHETA}) but found {tuple(theta.shape)}")
        dt = theta.dtype
        B = theta.shape[0]
        eye = torch.eye(3, dtype=dt, device=theta.device).expand(B, 3, 3)
        zero = torch.zeros(B, 3, dtype=dt, device=theta.device)
        Rs, ps = [eye], [zero]  # index 0 = universe
        for k, parent in enumerate(self.parents):
            Rp, pp = Rs[parent], ps[parent]
            Rpl = self.R_place[k].to(dt)
            ppl = self.p_place[k].to(dt)
            Rq = self._axis_rotation(self.axes[k].to(dt), theta[:, self.idx_v[k]])
            ps.append(pp + Rp @ ppl)
            Rs.append((Rp @ Rpl) @ Rq)
        Rj, pj = Rs[self.ee_parent], ps[self.ee_parent]
        p = pj + Rj @ self.p_ee.to(dt)
        R = Rj @ self.R_ee.to(dt)
        return p, R

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        """``s = f(theta)``: (B, 8) -> (B, 6)."""
        p, R = self.placements(theta)
        return torch.cat([p, rpy_from_matrix_torch(R)], dim=1)


def pose_residual(s_hat: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``s_hat - s`` with orientation differences wrapped via atan2(sin, cos); (B, 6)."""
    d = s_hat - s
    ang = torch.atan2(torch.sin(d[:, 3:]), torch.cos(d[:, 3:]))
    return torch.cat([d[:, :3], ang], dim=1)
