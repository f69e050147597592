"""Rerun recording of an episode (no Zenoh here): robot, human, paths, forecast, candidates,
plan, costs and limits on a ``step`` timeline, with a blueprint (:func:`blueprint`) that every
recording and live session carries, so the layout is the same on every load.

Entity paths (3D under ``world``, time series elsewhere):

| path | what |
|---|---|
| world/robot/<link> | link frame (Transform3D) and its primitive shape (Boxes3D / Cylinders3D) from our URDF; gripper_link with axes |
| world/human/handle | the human handle pose r(k): a point with axes (orientation) |
| world/human/handle/object | the carried object: a plank in the handle frame, from the handle away from the robot |
| world/grasp | the segment gripper -> handle (its length is the tracking error) |
| world/human/path, world/ee/path | the realised human and end-effector paths so far |
| world/base/path, world/base/heading | the base's path on the floor and its heading (arrow) |
| world/forecast | r(k) then the forecast r(k+1..k+F) (line + points); cleared at a step without a fresh forecast |
| world/forecast_missing | a labelled point at the handle at a step without a fresh forecast (cleared otherwise) |
| world/candidates | ghost arms: every candidate configuration's arm (heading included), colour by J* |
| world/candidates/chosen | the chosen candidate's arm, solid |
| world/plan/ee | the planner's predicted end-effector path over the horizon (u, then u_seq) |
| cost/tracking, cost/control, cost/pose, cost/total | the terms of eq. (20) at each step, and their sum |
| planner/J_star/best, median, max | J* of the chosen candidate (the minimum) and the spread over the set |
| planner/tracking_error | \\|p_ee - r\\| in mm |
| limits/command/ratio, limits/command/clipped | max_i \\|u_i\\| / u_max,i and how many of the 9 inputs the plant clips |
| limits/margin/<joint> | distance of each bounded joint to its nearer limit, in degrees |
| legend | the colours of the 3D view (a text panel) |
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import rerun as rr
import rerun.blueprint as rrb

from services.domain.robot import ARM_JOINTS, FetchModel

log = logging.getLogger(__name__)

ARM_CHAIN = ("torso_lift_link", "shoulder_pan_link", "shoulder_lift_link", "elbow_flex_link", "wrist_flex_link",
             "wrist_roll_link", "gripper_link")
"""Links whose origins the ghost arms join (after a heading tick on the floor and the base)."""

COLOURS = {"human": (230, 120, 30), "ee": (40, 110, 230), "forecast": (200, 40, 200), "plan": (0, 190, 210),
           "base": (90, 90, 90), "object": (160, 110, 60, 70), "grasp": (220, 30, 30), "missing": (200, 40, 200)}
APP_ID = "darc"
"""The Rerun application id of every DARC recording (a blueprint applies to an application)."""
FLUSH_TIMEOUT_S = 3.0
"""Longest wait for the sinks at close (a viewer that went away must not hold the process)."""
PLANK = np.array([0.45, 0.2, 0.02])
"""Size of the drawn carried object (m), along the handle frame's x, y, z."""

LEGEND = """\
**3D colours.** **orange**: human handle r(k) (sphere with axes) and its path ·
**blue**: end-effector path (gripper axes on the robot) · **red segment**: gripper → handle ·
**brown plank**: the carried object, held at the handle · **magenta**: forecast r(k+1..k+F)
(cleared, with a magenta "no fresh forecast" label, at a step without one) · **cyan**: the planner's
predicted end-effector path over the horizon · **grey on the floor**: base path, arrow = heading ·
**ghost arms**: every candidate configuration θ̄ (heading tick on the floor), thick and
translucent, **green = lowest J\\*, red = highest** at this step, around the chosen θ̄\\* (thin, solid).
The candidates keep the same end-effector pose and differ by a few degrees per joint, so their arms
lie within millimetres of each other (most visibly at the heading tick).

**Plots.** eq. (20): C = Σ e'Qe (tracking) + u'Ru (control) + κ|θ̄\\*−θ|² (pose).
J\\*: the chosen candidate's (the set's minimum) with the set's median and maximum.
"""


def rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """(3,) ZYX Euler angles [roll, pitch, yaw] -> (3, 3) ``Rz(yaw) Ry(pitch) Rx(roll)`` (URDF
    and ``services.domain.robot.rpy_from_matrix`` convention)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _floats(text: str | None, n: int, default: float = 0.0) -> np.ndarray:
    if not text:
        return np.full(n, default)
    return np.array([float(x) for x in text.split()], dtype=float)


def urdf_visuals(urdf: Path) -> dict[str, list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]]:
    """link -> [(kind 'box'|'cylinder', size (box: 3 sizes; cylinder: [radius, length]),
    origin xyz (3,), origin rotation (3, 3))] from the URDF's visual elements."""
    out: dict = {}
    for link in ET.parse(urdf).getroot().iter("link"):
        items = []
        for vis in link.iter("visual"):
            org = vis.find("origin")
            xyz = _floats(org.get("xyz") if org is not None else None, 3)
            rot = rpy_matrix(_floats(org.get("rpy") if org is not None else None, 3))
            geom = vis.find("geometry")
            box, cyl = geom.find("box"), geom.find("cylinder")
            if box is not None:
                items.append(("box", _floats(box.get("size"), 3), xyz, rot))
            elif cyl is not None:
                items.append(("cylinder", np.array([float(cyl.get("radius")), float(cyl.get("length"))]), xyz, rot))
        out[link.get("name")] = items
    return out


# ---------------------------------------------------------------------------- geometry of one step
_CHAIN: dict[int, tuple] = {}


def ghost_arm(model: FetchModel, theta: np.ndarray, base_xy: np.ndarray) -> np.ndarray:
    """(2 + len(ARM_CHAIN), 3) polyline of configuration theta (8,) with the base at base_xy
    (2,): a 0.35 m heading tick on the floor, the base centre, then the arm links' origins
    (forward kinematics of the reduced model, one Pinocchio data kept per model)."""
    if id(model) not in _CHAIN:
        _CHAIN[id(model)] = (model.model.createData(), [model.model.getFrameId(n) for n in ARM_CHAIN])
    data, frames = _CHAIN[id(model)]
    pin.framesForwardKinematics(model.model, data, model.theta_to_q(np.asarray(theta, dtype=float)[None])[0])
    phi, b = float(theta[0]), np.array([base_xy[0], base_xy[1], 0.0])
    tick = b + 0.35 * np.array([np.cos(phi), np.sin(phi), 0.0])
    return np.vstack([tick, b] + [data.oMf[f].translation + b for f in frames])


def j_colours(J: np.ndarray, alpha: int = 90) -> np.ndarray:
    """(N,) J* -> (N, 4) uint8 RGBA: green at the set's minimum through yellow to red at its
    maximum (all green when the set has one value)."""
    J = np.asarray(J, dtype=float)
    span = float(J.max() - J.min())
    x = (J - J.min()) / span if span > 0 else np.zeros_like(J)
    red = np.clip(2 * x, 0, 1) * 220
    green = np.clip(2 * (1 - x), 0, 1) * 190
    return np.stack([red, green, np.full_like(x, 40), np.full_like(x, alpha)], axis=1).astype(np.uint8)


def plan_path(model: FetchModel, theta0: np.ndarray, base: np.ndarray, u: np.ndarray, u_seq: np.ndarray | None,
              dt: float) -> np.ndarray:
    """(H+1, 3) end-effector positions the plan leads to from theta0 (8,) and base (3,): u (9,)
    on the first input (u*(0) with the pose control), u_seq[1:] (H-1, 9) after it, integrated
    as the kinematic plant does (eq. (2) under the limits)."""
    inputs = [np.asarray(u, dtype=float)] + ([np.asarray(r, dtype=float) for r in u_seq[1:]] if u_seq is not None else [])
    th, xy = [np.asarray(theta0, dtype=float)], [np.asarray(base[:2], dtype=float)]
    for row in inputs:
        nxt, uc = model.integrate(th[-1], row, dt)
        xy.append(xy[-1] + dt * uc[0] * np.array([np.cos(th[-1][0]), np.sin(th[-1][0])]))
        th.append(nxt)
    p = model.fk(np.array(th))[:, :3]
    p[:, :2] += np.array(xy)
    return p


def limit_margins(model: FetchModel, theta: np.ndarray) -> dict[str, float]:
    """joint -> distance (deg) of theta's bounded arm joints to their nearer position limit."""
    lim, th = model.limits, np.asarray(theta, dtype=float)
    out = {}
    for i, name in enumerate(ARM_JOINTS, start=1):
        if not lim.continuous[i]:
            out[name.removesuffix("_joint")] = float(np.degrees(min(th[i] - lim.lower[i], lim.upper[i] - th[i])))
    return out


def command_use(model: FetchModel, u: np.ndarray) -> tuple[float, int]:
    """(max_i |u_i| / u_max,i, number of the 9 inputs beyond their limit: the plant clips them)."""
    ratio = np.abs(np.asarray(u, dtype=float)) / model.limits.u_max
    return float(ratio.max()), int(np.sum(ratio > 1.0))


# ---------------------------------------------------------------------------- the layout
def _series(name: str, origin: str, legend: bool = True) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=rrb.PlotLegend(corner="LeftTop", visible=legend))


def blueprint() -> rrb.Blueprint:
    """The default layout: the 3D view large on the left above the colour legend; on the right
    the tracking error (mm), the terms of eq. (20), J* (chosen and the set's spread), the
    command against its limits and the joint-limit margins."""
    view3d = rrb.Spatial3DView(
        origin="/world", name="3D: robot, human handle, candidates (ghost arms), forecast and plan",
        eye_controls=rrb.EyeControls3D(position=(-0.5, -1.9, 1.8), look_target=(0.75, 0.1, 0.85),
                                       eye_up=(0, 0, 1), tracking_entity="/world/robot/base_link"),
        line_grid=rrb.LineGrid3D(visible=True, spacing=0.5))
    left = rrb.Vertical(view3d, rrb.TextDocumentView(origin="/legend", name="Legend"), row_shares=[4, 1])
    right = rrb.Vertical(
        _series("Tracking error |p_ee − r| (mm)", "/planner/tracking_error", legend=False),
        _series("Stage cost, eq. (20): e'Qe + u'Ru + κ|θ̄*−θ|²", "/cost"),
        _series("J* of the candidates: chosen (= min), median, max", "/planner/J_star"),
        _series("Command vs velocity limits (> 1: clipped)", "/limits/command"),
        _series("Joint-limit margins (deg)", "/limits/margin"))
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline="step"),
                         auto_layout=False, auto_views=False)


class RerunLogger:
    """Log an episode to a .rrd file (``path``) and/or a gRPC server on 127.0.0.1:``serve_port``
    that a viewer connects to (:attr:`uri`); the blueprint goes with both."""

    def __init__(self, model: FetchModel, path: str | None = None, serve_port: int | None = None,
                 app_id: str = APP_ID, dt: float = 0.1):
        if not path and not serve_port:
            raise ValueError("rerun: expected a file path or a serve port but found neither")
        self.model, self.dt = model, dt
        self.rec = rr.RecordingStream(app_id)
        sinks, self.uri = [], None
        if serve_port:
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(serve_port))
            self.uri = f"rerun+http://127.0.0.1:{int(serve_port)}/proxy"
            sinks.append(server)
        if path:
            sinks.append(rr.FileSink(path))
        self.rec.set_sinks(*sinks)
        self.rec.send_blueprint(blueprint(), make_active=True, make_default=True)  # this layout on every load
        self.visuals = urdf_visuals(model.urdf)
        self.paths: dict[str, list[np.ndarray]] = {"human": [], "ee": [], "base": []}
        self._static()

    def _static(self) -> None:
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
        rec.log("world/robot/gripper_link", rr.TransformAxes3D(0.1), static=True)
        rec.log("world/human/handle", rr.TransformAxes3D(0.15), static=True)
        rec.log("world/human/handle/object", rr.Boxes3D(centers=[[PLANK[0] / 2, 0, 0]], half_sizes=[PLANK / 2],
                                                        colors=[COLOURS["object"]], fill_mode="solid"), static=True)
        rec.log("legend", rr.TextDocument(LEGEND, media_type=rr.MediaType.MARKDOWN), static=True)
        self._series_styles()

    def _series_styles(self) -> None:
        styles = {"cost/tracking": ("tracking e'Qe", (230, 120, 30), 2.0),
                  "cost/control": ("control u'Ru", (40, 110, 230), 2.0),
                  "cost/pose": ("pose κ|θ̄*−θ|²", (30, 160, 60), 2.0),
                  "cost/total": ("sum (stage cost)", (120, 120, 120), 1.0),
                  "planner/J_star/best": ("J* chosen (= min)", (30, 160, 60), 2.5),
                  "planner/J_star/median": ("median", (200, 170, 40), 1.0),
                  "planner/J_star/max": ("max", (220, 40, 40), 1.0),
                  "planner/tracking_error": ("|p_ee − r| (mm)", (40, 110, 230), 2.0),
                  "limits/command/ratio": ("max_i |u_i| / u_max,i", (40, 110, 230), 2.0),
                  "limits/command/clipped": ("inputs clipped (of 9)", (220, 40, 40), 1.5)}
        palette = [(230, 120, 30), (40, 110, 230), (30, 160, 60), (200, 40, 200)]
        for i, joint in enumerate(limit_margins(self.model, np.zeros(8))):
            styles[f"limits/margin/{joint}"] = (joint, palette[i % len(palette)], 1.5)
        for ent, (name, colour, width) in styles.items():
            self.rec.log(ent, rr.SeriesLines(names=name, colors=[colour], widths=width), static=True)

    # ------------------------------------------------------------------ one step
    def log_step(self, step: int, theta: np.ndarray, base: np.ndarray, human: np.ndarray, ee: np.ndarray,
                 cost_terms: dict | None = None, forecast: np.ndarray | None = None,
                 candidates: np.ndarray | None = None, J_candidates: np.ndarray | None = None,
                 chosen: np.ndarray | None = None, J_best: float | None = None, u: np.ndarray | None = None,
                 u_seq: np.ndarray | None = None) -> None:
        """One step. theta (8,), base (3,), human (6,), ee (6,); optional cost_terms, forecast
        (F, 6), candidates (N, 8) with their J* (N,), chosen configuration (8,) and J_best,
        the command u (9,) and the plan's u*(0:H-1) u_seq (H, 9). What a step lacks is cleared."""
        self.rec.set_time("step", sequence=int(step))
        self._robot(theta, base, ee)
        self._human(np.asarray(human, dtype=float), np.asarray(ee, dtype=float))
        self._forecast(human, forecast)
        self._candidates(base, candidates, J_candidates, chosen)
        self._plan(theta, base, u, u_seq)
        self._scalars(theta, human, ee, cost_terms, J_candidates, J_best, u)

    def _robot(self, theta, base, ee) -> None:
        rec = self.rec
        for link, (R, p) in self.model.link_placements(theta, base[:2]).items():
            rec.log(f"world/robot/{link}", rr.Transform3D(translation=p, mat3x3=R))
        self.paths["ee"].append(np.asarray(ee[:3], dtype=float))
        self.paths["base"].append(np.array([base[0], base[1], 0.003]))
        rec.log("world/ee/path", rr.LineStrips3D([np.array(self.paths["ee"])], radii=0.002, colors=[COLOURS["ee"]]))
        rec.log("world/base/path", rr.LineStrips3D([np.array(self.paths["base"])], radii=0.01, colors=[COLOURS["base"]]))
        rec.log("world/base/heading", rr.Arrows3D(origins=[[base[0], base[1], 0.003]], radii=0.015,
                                                  vectors=[[0.5 * np.cos(base[2]), 0.5 * np.sin(base[2]), 0.0]],
                                                  colors=[COLOURS["base"]]))

    def _human(self, human: np.ndarray, ee: np.ndarray) -> None:
        rec = self.rec
        rec.log("world/human/handle", rr.Transform3D(translation=human[:3], mat3x3=rpy_matrix(human[3:])),
                rr.Points3D([[0.0, 0.0, 0.0]], radii=0.02, colors=[COLOURS["human"]]))
        self.paths["human"].append(human[:3].copy())
        rec.log("world/human/path", rr.LineStrips3D([np.array(self.paths["human"])], radii=0.004,
                                                    colors=[COLOURS["human"]]))
        rec.log("world/grasp", rr.LineStrips3D([[ee[:3], human[:3]]], radii=0.003, colors=[COLOURS["grasp"]]))

    def _forecast(self, human, forecast) -> None:
        rec = self.rec
        if forecast is None or not len(forecast):
            rec.log("world/forecast", rr.Clear(recursive=False))
            rec.log("world/forecast_missing", rr.Points3D([np.asarray(human[:3]) + [0, 0, 0.12]], radii=0.012,
                                                          colors=[COLOURS["missing"]], labels=["no fresh forecast"],
                                                          show_labels=True))
            return
        pts = np.vstack([np.asarray(human)[None, :3], np.asarray(forecast)[:, :3]])
        rec.log("world/forecast", rr.LineStrips3D([pts], radii=0.003, colors=[COLOURS["forecast"]]),
                rr.Points3D(pts[1:], radii=0.008, colors=[COLOURS["forecast"]]))
        rec.log("world/forecast_missing", rr.Clear(recursive=False))

    def _candidates(self, base, candidates, J_candidates, chosen) -> None:
        rec, xy = self.rec, np.asarray(base[:2], dtype=float)
        if candidates is None or not len(candidates):
            rec.log("world/candidates", rr.Clear(recursive=False))
            rec.log("world/candidates/chosen", rr.Clear(recursive=False))
            return
        strips = [ghost_arm(self.model, th, xy) for th in np.asarray(candidates)]
        J = np.asarray(J_candidates) if J_candidates is not None else np.zeros(len(strips))
        rec.log("world/candidates", rr.LineStrips3D(strips, radii=0.014, colors=j_colours(J, 45)))
        if chosen is not None:
            rec.log("world/candidates/chosen", rr.LineStrips3D([ghost_arm(self.model, np.asarray(chosen), xy)],
                                                               radii=0.008, colors=[j_colours(J.min(keepdims=True), 255)[0]],
                                                               labels=["chosen θ̄*"]))
        else:
            rec.log("world/candidates/chosen", rr.Clear(recursive=False))

    def _plan(self, theta, base, u, u_seq) -> None:
        if u is None:
            self.rec.log("world/plan/ee", rr.Clear(recursive=False))
            return
        pts = plan_path(self.model, theta, base, u, u_seq, self.dt)
        self.rec.log("world/plan/ee", rr.LineStrips3D([pts], radii=0.003, colors=[COLOURS["plan"]]),
                     rr.Points3D(pts[1:], radii=0.006, colors=[COLOURS["plan"]]))

    def _scalars(self, theta, human, ee, cost_terms, J_candidates, J_best, u) -> None:
        rec = self.rec
        err_mm = 1000.0 * float(np.linalg.norm(np.asarray(ee[:3]) - np.asarray(human[:3])))
        rec.log("planner/tracking_error", rr.Scalars(err_mm))
        for k, v in (cost_terms or {}).items():
            rec.log(f"cost/{k}", rr.Scalars(float(v)))
        if J_best is not None:
            rec.log("planner/J_star/best", rr.Scalars(float(J_best)))
        if J_candidates is not None and len(J_candidates):
            rec.log("planner/J_star/median", rr.Scalars(float(np.median(J_candidates))))
            rec.log("planner/J_star/max", rr.Scalars(float(np.max(J_candidates))))
        if u is not None:
            ratio, clipped = command_use(self.model, u)
            rec.log("limits/command/ratio", rr.Scalars(ratio))
            rec.log("limits/command/clipped", rr.Scalars(float(clipped)))
        for joint, deg in limit_margins(self.model, theta).items():
            rec.log(f"limits/margin/{joint}", rr.Scalars(deg))

    def close(self) -> None:
        """Flush (bounded by :data:`FLUSH_TIMEOUT_S`) and close every sink; never blocks on a
        viewer that is gone (the server sink does not wait for clients)."""
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as exc:
            log.warning("rerun flush: %s", exc)
        self.rec.disconnect()
