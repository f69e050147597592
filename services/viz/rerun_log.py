"""Rerun recording of an episode (no Zenoh here): robot, human, paths, forecast, candidates,
costs, on a ``step`` timeline.

Entity paths:

| path | what |
|---|---|
| world/robot/<link> | link frame (Transform3D) and its primitive shape (Boxes3D / Cylinders3D) from our URDF |
| world/human/handle | the human handle pose r(k) (point + axes) |
| world/human/path | the realised human path so far (line strip) |
| world/ee/path | the end-effector path so far |
| world/forecast | the forecast poses r(k+1..k+F) (points + line) |
| world/candidates | end-effector positions of the candidate configurations (points) |
| world/candidates/chosen | the chosen candidate's end-effector position |
| cost/tracking, cost/control, cost/pose, cost/total | per-step terms of eq. (20) |
| planner/J_star/best, planner/J_star/c<i> | J* of the chosen and of every candidate i |
| planner/tracking_error | |p_ee - p_human| (m) |
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import rerun as rr

from services.domain.robot import FetchModel


def _floats(text: str | None, n: int, default: float = 0.0) -> np.ndarray:
    if not text:
        return np.full(n, default)
    return np.array([float(x) for x in text.split()], dtype=float)


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def urdf_visuals(urdf: Path) -> dict[str, list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]]:
    """link -> [(kind 'box'|'cylinder', size (box: 3 sizes; cylinder: [radius, length]),
    origin xyz (3,), origin rotation (3, 3))] from the URDF's visual elements."""
    out: dict = {}
    for link in ET.parse(urdf).getroot().iter("link"):
        items = []
        for vis in link.iter("visual"):
            org = vis.find("origin")
            xyz = _floats(org.get("xyz") if org is not None else None, 3)
            rot = _rpy_matrix(_floats(org.get("rpy") if org is not None else None, 3))
            geom = vis.find("geometry")
            box, cyl = geom.find("box"), geom.find("cylinder")
            if box is not None:
                items.append(("box", _floats(box.get("size"), 3), xyz, rot))
            elif cyl is not None:
                items.append(("cylinder", np.array([float(cyl.get("radius")), float(cyl.get("length"))]), xyz, rot))
        out[link.get("name")] = items
    return out


class RerunLogger:
    """Log an episode to a .rrd file (``path``) and/or a spawned viewer (``spawn``)."""

    def __init__(self, model: FetchModel, path: str | None = None, spawn: bool = False, app_id: str = "darc"):
        if not path and not spawn:
            raise ValueError("rerun: expected a file path or spawn=True but found neither")
        self.model = model
        self.rec = rr.RecordingStream(app_id)
        if spawn:
            self.rec.spawn()
        if path:
            self.rec.save(path)
        self.visuals = urdf_visuals(model.urdf)
        self.human_path: list[np.ndarray] = []
        self.ee_path: list[np.ndarray] = []
        self._static_shapes()

    def _static_shapes(self) -> None:
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for link, items in self.visuals.items():
            for i, (kind, size, xyz, rot) in enumerate(items):
                ent = f"world/robot/{link}/visual{i}"
                rec.log(ent, rr.Transform3D(translation=xyz, mat3x3=rot), static=True)
                if kind == "box":
                    rec.log(ent, rr.Boxes3D(half_sizes=[size / 2], colors=[[150, 150, 170]]), static=True)
                else:
                    rec.log(ent, rr.Cylinders3D(lengths=[size[1]], radii=[size[0]], colors=[[120, 120, 140]]), static=True)

    def log_step(self, step: int, theta: np.ndarray, base: np.ndarray, human: np.ndarray, ee: np.ndarray,
                 cost_terms: dict | None = None, forecast: np.ndarray | None = None,
                 candidates: np.ndarray | None = None, J_candidates: np.ndarray | None = None,
                 chosen: np.ndarray | None = None, J_best: float | None = None) -> None:
        """One step. theta (8,), base (3,), human (6,), ee (6,); optional forecast (F, 6),
        candidates (N, 8) with their J* (N,), chosen configuration (8,)."""
        rec = self.rec
        rec.set_time("step", sequence=int(step))
        for link, (R, p) in self.model.link_placements(theta, base[:2]).items():
            rec.log(f"world/robot/{link}", rr.Transform3D(translation=p, mat3x3=R))
        self.human_path.append(np.asarray(human[:3], dtype=float))
        self.ee_path.append(np.asarray(ee[:3], dtype=float))
        rec.log("world/human/handle", rr.Points3D([human[:3]], radii=0.02, colors=[[230, 120, 30]]))
        rec.log("world/human/path", rr.LineStrips3D([np.array(self.human_path)], colors=[[230, 120, 30]]))
        rec.log("world/ee/path", rr.LineStrips3D([np.array(self.ee_path)], colors=[[40, 140, 230]]))
        err = float(np.linalg.norm(np.asarray(ee[:3]) - np.asarray(human[:3])))
        rec.log("planner/tracking_error", rr.Scalars(err))
        if forecast is not None and len(forecast):
            rec.log("world/forecast", rr.Points3D(np.asarray(forecast)[:, :3], radii=0.01, colors=[[240, 200, 40]]))
        if cost_terms:
            for k, v in cost_terms.items():
                rec.log(f"cost/{k}", rr.Scalars(float(v)))
        if candidates is not None and len(candidates):
            s = self.model.fk(np.asarray(candidates))
            s[:, :2] += base[:2]
            rec.log("world/candidates", rr.Points3D(s[:, :3], radii=0.008, colors=[[120, 200, 120]]))
            if J_candidates is not None:
                for i, j in enumerate(np.asarray(J_candidates)):
                    rec.log(f"planner/J_star/c{i}", rr.Scalars(float(j)))
        if chosen is not None:
            s = self.model.fk(np.asarray(chosen))
            s[:2] += base[:2]
            rec.log("world/candidates/chosen", rr.Points3D([s[:3]], radii=0.015, colors=[[20, 220, 20]]))
        if J_best is not None:
            rec.log("planner/J_star/best", rr.Scalars(float(J_best)))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
