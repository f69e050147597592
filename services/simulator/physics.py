"""The physics plant: pybullet dynamics behind the :class:`~services.simulator.plant.Plant`
interface (DESIGN decision 10).

The world is a ground plane with friction, gravity and the robot of our URDF with the masses,
centres of mass and inertias of ``shared/fetch_kinematics.md``. The command
``u = [v, phi_dot, q2_dot..q8_dot]`` (9,) is saturated to the model's ``u_max`` and held over
the control period ``dt``, which is split into ``substeps`` physics steps of at most 1/240 s:

- the base is driven through its two wheel joints as a differential drive,
  ``omega_r,l = (v +- phi_dot * track / 2) / radius`` (rad/s), under the wheels' speed limit
  (both scaled by one factor, so the path's curvature is kept) and torque limit;
- the seven arm joints are velocity-controlled under the effort limits of the URDF;
- the torso is held at the model's height by a position motor.

Servos. Each velocity-controlled joint (arm and wheels) has a velocity servo with integral
action (PI on speed, i.e. PD on the integral of the command), critically damped, of bandwidth
``omega`` = ``servo_bandwidth`` (rad/s). Every physics step of length ``h`` its motor is asked
for the speed ``v' = v + kd (w - v) + kp (r - q) / h``, ``kd = 2 omega h``, ``kp = (omega h)^2``,
where ``w`` is the commanded joint speed and ``r`` its running integral (kept within
``servo_window`` of the joint, and within its position limits, where a speed into the limit is
cut), clipped to the joint's speed limit, with the effort limit as the motor's force bound. The
arm's servos also get the gravity torque of the planner's model as feed-forward (the motor
keeps the rest of the effort limit). A speed limiter sets a joint found past its speed limit
after a step back to it, and the wheel pair back within the base's (v, phi_dot) limits.

Why the integral, the feed-forward and the limiter: pybullet's iterative solver does not
converge on this chain (a 70 kg base on wheels under a 0.14 kg wrist). Measured, at the 'Given'
pose: plain velocity motors creep 14 mrad in 5 s of standing still with 50 solver iterations
and 1.3 rad with 10; with the servo and the feed-forward the arm holds a static deflection of
at most 2 mrad with 10 iterations and does not creep; motors overshot their target speeds by
up to 7 % in a full-speed step before the limiter.

Wheels. Spheres of the wheel radius as the wheels' collision shapes (they touch the ground in
one point below the axle, so the track is the distance of the wheel joints) and two
frictionless casters: see :func:`physics_urdf` for the measurement against the URDF's
cylinders.

The state is read back from the simulation: the base pose from the chassis, the joints from the
joint states; ``ee`` is ``FetchModel.fk`` of that read-back state plus the base position, so it
is consistent with the planner's model. Contacts between the robot's own links and between the
ground and any link other than the wheels and casters are counted (:meth:`PhysicsPlant.contacts`).

Speed. One period at dt = 0.1 s is 24 physics steps; pybullet's step (about 54 us on this
machine, idle) is four fifths of it, and per step our Python adds one joint-state read, the
servo law, the limiter check, one contact read and two motor calls (about 12 us; it was 17 us
before they were tightened, with the same trajectory bit for bit). The step's own parameters
stay: measured, fewer solver iterations save about 1.5 us each per step but the arm's static
deflection at the 'Given' pose grows from 1.85 mrad (10 iterations) to 2.32 (8), 2.91 (7) and
3.67 mrad (5), past the 2.5 mrad the tests hold it to; pyramid instead of cone friction saves
about 5 us and lets the chassis' yaw run 2 % past the wheels' limit in a full-speed turn (the
step test fails); the joint-limit rows of the arm cost about 5 us, and a real arm has its stops.

The robot is loaded from a physics URDF generated at construction from
``services/domain/urdf/fetch.urdf`` (:func:`physics_urdf`): the same links, joints and
inertials, plus the casters and the wheel spheres. The kinematic model and the sampler's
collision model keep the shipped URDF untouched.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from collections import deque
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pinocchio as pin
import pybullet as pb

from services.domain.errors import DarcValueError, check_array
from services.domain.robot import ARM_JOINTS, NTHETA, NU, FetchModel, rpy_from_matrix
from services.simulator.plant import RobotState

log = logging.getLogger(__name__)

WHEEL_JOINTS = ("r_wheel_joint", "l_wheel_joint")
CASTER_LINKS = ("front_caster_link", "rear_caster_link")
MAX_STEP = 1.0 / 240.0
"""Largest physics step (s)."""
GRAVITY = 9.81
"""m/s^2."""
TOUCH = 5e-4
"""Two bodies whose closest points are within this distance (m) touch."""


@dataclass(frozen=True)
class PhysicsConfig:
    """Options of the physics plant.

    Attributes
    ----------
    gui : open a pybullet window instead of the headless DIRECT engine.
    max_step : largest physics step (s), at most 1/240; the period dt is split into
        ``max(2, ceil(dt / max_step))`` equal steps.
    latency : actuation latency in control periods (0: a command acts in its own period).
    encoder_noise : standard deviation (rad) of Gaussian noise on the seven arm-joint readings;
        the simulated robot itself is not disturbed.
    seed : seed of the encoder noise (the dynamics are deterministic by themselves).
    servo_bandwidth : bandwidth omega (rad/s) of the joint and wheel velocity servos; not a
        vendor figure. At most 0.5 / max_step.
    servo_window : anti-windup bound (rad) on the servo's integral error.
    friction : Coulomb coefficient between the wheels and the ground (the casters have none).
    wheel_shape : "sphere" (one contact point below the axle) or "cylinder" (the URDF's).
    caster_radius, caster_x : the two casters (m): spheres on the base's x axis at +-caster_x.
    solver_iterations : iterations of pybullet's constraint solver per step.
    settle : time (s) the robot stands under gravity at reset before the first period.
    self_collision : simulate the contacts between the robot's own links.
    """

    gui: bool = False
    max_step: float = MAX_STEP
    latency: int = 0
    encoder_noise: float = 0.0
    seed: int = 0
    servo_bandwidth: float = 60.0
    servo_window: float = 0.05
    friction: float = 1.0
    wheel_shape: str = "sphere"
    caster_radius: float = 0.03
    caster_x: float = 0.2
    solver_iterations: int = 10
    settle: float = 0.1
    self_collision: bool = True

    def __post_init__(self):
        if not 0.0 < self.max_step <= MAX_STEP * (1 + 1e-12):
            raise DarcValueError(f"max_step: expected a step within (0, 1/240] s but found {self.max_step}")
        if int(self.latency) != self.latency or self.latency < 0:
            raise DarcValueError(f"latency: expected a whole number of periods >= 0 but found {self.latency}")
        for name in ("encoder_noise", "friction", "settle", "servo_window"):
            if not getattr(self, name) >= 0.0:
                raise DarcValueError(f"{name}: expected >= 0 but found {getattr(self, name)}")
        if not 0.0 < self.servo_bandwidth * self.max_step <= 0.5:
            raise DarcValueError(f"servo_bandwidth: expected within (0, {0.5 / self.max_step:g}] rad/s "
                                 f"(0.5 / max_step) but found {self.servo_bandwidth}")
        if self.wheel_shape not in ("sphere", "cylinder"):
            raise DarcValueError(f"wheel_shape: expected 'sphere' or 'cylinder' but found {self.wheel_shape!r}")
        if not (0.0 < self.caster_radius < 0.1 and 0.0 < self.caster_x < 0.28):
            raise DarcValueError(f"casters: expected 0 < radius < 0.1 and 0 < x < 0.28 m (inside the base) but found "
                                 f"radius {self.caster_radius}, x {self.caster_x}")
        if self.solver_iterations < 1:
            raise DarcValueError(f"solver_iterations: expected >= 1 but found {self.solver_iterations}")

    @classmethod
    def from_options(cls, **options) -> "PhysicsConfig":
        """A config from keyword options, naming any unknown one."""
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise DarcValueError(f"physics plant: expected options among {known} but found {unknown}")
        return cls(**options)


@dataclass(frozen=True)
class WheelGeometry:
    """radius : wheel radius (m); track : distance between the wheels' ground contacts (m);
    axle_height : height of the wheel axles above base_link (m); omega_max : wheel speed limit
    (rad/s); torque_max : wheel torque limit (N m)."""

    radius: float
    track: float
    axle_height: float
    omega_max: float
    torque_max: float

    @property
    def clearance(self) -> float:
        """Height of base_link above the ground when the wheels stand on it (m)."""
        return self.radius - self.axle_height


def wheel_geometry(root: ET.Element) -> WheelGeometry:
    """Wheel figures from a URDF tree: the radius from the wheels' collision cylinders, track and
    axle height from the wheel joints' origins, limits from the joints' ``<limit>``."""
    joints = {j.get("name"): j for j in root.iter("joint")}
    links = {ln.get("name"): ln for ln in root.iter("link")}
    ys, zs, radii, omegas, torques = [], [], [], [], []
    for name in WHEEL_JOINTS:
        if name not in joints:
            raise DarcValueError(f"URDF: expected a joint {name!r} but found {sorted(joints)}")
        j = joints[name]
        xyz = [float(c) for c in j.find("origin").get("xyz").split()]
        ys.append(xyz[1])
        zs.append(xyz[2])
        omegas.append(float(j.find("limit").get("velocity")))
        torques.append(float(j.find("limit").get("effort")))
        cyl = links[j.find("child").get("link")].find("collision/geometry/cylinder")
        if cyl is None:
            raise DarcValueError(f"URDF: expected a collision cylinder on the wheel of {name} but found none")
        radii.append(float(cyl.get("radius")))
    if not (math.isclose(radii[0], radii[1]) and math.isclose(zs[0], zs[1]) and math.isclose(-ys[0], ys[1])):
        raise DarcValueError(f"URDF: expected symmetric wheels but found radii {radii}, y {ys}, z {zs}")
    return WheelGeometry(radii[0], ys[1] - ys[0], zs[0], min(omegas), min(torques))


def physics_urdf(src: str | Path, cfg: PhysicsConfig) -> tuple[str, WheelGeometry]:
    """The physics URDF (text) generated from the kinematic URDF ``src``, and its wheels.

    Adds two caster links on fixed joints (spheres of ``cfg.caster_radius`` at
    ``x = +-cfg.caster_x``, touching the ground when the wheels do; 0.1 kg each, not in the
    figures). With ``cfg.wheel_shape == "sphere"`` each wheel's collision cylinder becomes a
    sphere of the wheel radius, which touches the ground in one point below the axle, so the
    track is the distance between the wheel joints (a cylinder touches at its rim's edges).

    Measured (default config, 'Given' arm, 2 s after 1 s of run-up, commands held): spheres
    spin at 0.4988 rad/s for 0.5 commanded, drive straight at 0.5000 m/s for 0.5 with a yaw
    drift of 0.1 mrad/s, chassis level (pitch 0.02 mrad) and every wheel and caster on the
    ground at the end of every period; the URDF's cylinders spin at 0.478 rad/s (-4.3 %), drift
    18 mrad/s in yaw driving straight, pitch the chassis 4.4 mrad, and end 30 of 30 periods
    with a wheel or caster off the ground.
    """
    root = ET.parse(str(src)).getroot()
    wheels = wheel_geometry(root)
    rc, z = cfg.caster_radius, cfg.caster_radius - wheels.clearance
    inertia = 0.4 * 0.1 * rc**2
    for name, x in zip(CASTER_LINKS, (cfg.caster_x, -cfg.caster_x)):
        root.append(ET.fromstring(
            f'<link name="{name}"><inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.1"/>'
            f'<inertia ixx="{inertia}" ixy="0" ixz="0" iyy="{inertia}" iyz="0" izz="{inertia}"/></inertial>'
            f'<collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry><sphere radius="{rc}"/></geometry></collision>'
            f'</link>'))
        root.append(ET.fromstring(
            f'<joint name="{name[:-5]}_joint" type="fixed"><parent link="base_link"/><child link="{name}"/>'
            f'<origin xyz="{x} 0 {z}" rpy="0 0 0"/></joint>'))
    if cfg.wheel_shape == "sphere":
        links = {ln.get("name"): ln for ln in root.iter("link")}
        for j in root.iter("joint"):
            if j.get("name") in WHEEL_JOINTS:
                coll = links[j.find("child").get("link")].find("collision")
                coll.find("origin").set("rpy", "0 0 0")
                geom = coll.find("geometry")
                geom.clear()
                ET.SubElement(geom, "sphere", radius=repr(wheels.radius))
    return ET.tostring(root, encoding="unicode"), wheels


def wheel_speeds(v: float, phi_dot: float, wheels: WheelGeometry) -> tuple[float, float, bool]:
    """Differential drive: (omega_r, omega_l) in rad/s for (v m/s, phi_dot rad/s), and whether
    they were scaled down (by one common factor) to the wheels' speed limit."""
    half = 0.5 * wheels.track * phi_dot
    wr, wl = (v + half) / wheels.radius, (v - half) / wheels.radius
    peak = max(abs(wr), abs(wl))
    if peak > wheels.omega_max:
        k = wheels.omega_max / peak
        return wr * k, wl * k, True
    return wr, wl, False


def _collision_groups(body: int, client: int) -> tuple[dict[int, int], dict[int, int | None]]:
    """(group, parent): link index -> index of the moving joint it rides on, as in the
    planner's reduced model (fixed joints and the locked torso and wheels join their parent's
    group; the base's group is -1), and group -> its parent group (None for the base)."""
    group, parent = {-1: -1}, {-1: None}
    for j in range(pb.getNumJoints(body, physicsClientId=client)):
        info = pb.getJointInfo(body, j, physicsClientId=client)
        name, kind, up = info[1].decode(), info[2], info[16]
        if kind != pb.JOINT_FIXED and name not in WHEEL_JOINTS + ("torso_lift_joint",):
            group[j], parent[j] = j, group[up]
        else:
            group[j] = group[up]
    return group, parent


def _excluded_pairs(body: int, client: int) -> list[tuple[int, int]]:
    """Link pairs never checked for self-collision: the same group, or a parent and a child
    group (the rule of ``services.sampler.collision.SelfCollision``: they touch by design)."""
    group, parent = _collision_groups(body, client)
    links = sorted(group)
    return [(a, b) for i, a in enumerate(links) for b in links[i + 1:]
            if group[a] == group[b] or parent[group[a]] == group[b] or parent[group[b]] == group[a]]


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class PhysicsPlant:
    """pybullet dynamics of the Fetch, driven by velocity commands (see the module docstring).

    Parameters
    ----------
    model : FetchModel
        The planner's kinematic model: URDF, torso height, limits ``u_max``, ``fk`` and the
        gravity torques of the servos' feed-forward.
    dt : float
        Control period (s); a command is held over it.
    config : PhysicsConfig, optional
        World and actuation options; or give them as keyword ``options`` (``gui=True``, ...).

    Besides the :class:`~services.simulator.plant.Plant` interface: :meth:`contacts`,
    :meth:`velocities`, :meth:`odometry`, :meth:`chassis`, :meth:`energy`, :meth:`close` (also
    as a context manager); ``probe``: None, or a callable run with the plant after every physics
    step; counters since reset ``saturations`` (periods whose command was saturated) and
    ``limited`` (physics steps in which the speed limiter acted); ``substeps`` and ``h`` (s):
    the physics steps of a period; ``wheels``: the :class:`WheelGeometry` used.
    """

    def __init__(self, model: FetchModel, dt: float = 0.1, config: PhysicsConfig | None = None, **options):
        if config is not None and options:
            raise DarcValueError(f"physics plant: expected a config or options but found both ({sorted(options)})")
        self.cfg = config or PhysicsConfig.from_options(**options)
        if not dt > 0.0:
            raise DarcValueError(f"dt: expected a period > 0 s but found {dt}")
        self.model, self.dt = model, float(dt)
        self.substeps = max(2, math.ceil(self.dt / self.cfg.max_step - 1e-9))
        self.h = self.dt / self.substeps
        wh = self.cfg.servo_bandwidth * self.h
        self._kp, self._kd = wh * wh, 2.0 * wh  # critically damped: see the module docstring
        self._kp_h = self._kp / self.h
        self.probe = None
        self.client = pb.connect(pb.GUI if self.cfg.gui else pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet: expected a connection but found none (GUI needs a display; use DIRECT)")
        try:
            self._build()
        except Exception:
            self.close()
            raise
        self._fresh = pb.saveState(physicsClientId=self.client)
        self.reset(np.zeros(3), np.zeros(NTHETA - 1))
        log.debug("physics plant: %d steps of %.5f s per period, %d solver iterations, %s",
                  self.substeps, self.h, self.cfg.solver_iterations, "GUI" if self.cfg.gui else "DIRECT")

    # ------------------------------------------------------------------ world
    def _build(self) -> None:
        c = self.client
        pb.setPhysicsEngineParameter(fixedTimeStep=self.h, numSubSteps=0, deterministicOverlappingPairs=1,
                                     numSolverIterations=self.cfg.solver_iterations, physicsClientId=c)
        pb.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=c)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        self.ground = pb.createMultiBody(0.0, plane, physicsClientId=c)
        pb.changeDynamics(self.ground, -1, lateralFriction=1.0, physicsClientId=c)
        text, self.wheels = physics_urdf(self.model.urdf, self.cfg)
        fd, path = tempfile.mkstemp(suffix=".urdf", prefix="darc_physics_")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            flags = pb.URDF_USE_INERTIA_FROM_FILE | (pb.URDF_USE_SELF_COLLISION if self.cfg.self_collision else 0)
            self.body = pb.loadURDF(path, useFixedBase=False, flags=flags, physicsClientId=c)
        finally:
            os.unlink(path)
        self._index()
        self._set_dynamics()

    def _index(self) -> None:
        """Joint indices, limits, efforts, the base's centre of mass (in base_link) and the
        slots of the arm joints in the planner model's configuration vector."""
        c, b = self.client, self.body
        joint, link, info = {}, {}, {}
        for j in range(pb.getNumJoints(b, physicsClientId=c)):
            info[j] = pb.getJointInfo(b, j, physicsClientId=c)
            joint[info[j][1].decode()], link[info[j][12].decode()] = j, j
        self._arm = [joint[n] for n in ARM_JOINTS]
        self._wheel = [joint[n] for n in WHEEL_JOINTS]
        self._servo = self._arm + self._wheel
        self._torso = joint["torso_lift_joint"]
        self._support = frozenset(self._wheel) | {link[n] for n in CASTER_LINKS}
        lim, arm = self.model.limits, slice(1, NTHETA)
        self._lo = np.concatenate([np.where(lim.continuous[arm], -np.inf, lim.lower[arm]), [-np.inf] * 2])
        self._hi = np.concatenate([np.where(lim.continuous[arm], np.inf, lim.upper[arm]), [np.inf] * 2])
        self._effort = np.array([info[j][10] for j in self._arm] + [self.wheels.torque_max] * 2)
        vmax = [info[j][11] for j in self._arm] + [self.wheels.omega_max] * 2
        self._lo_l, self._hi_l, self._vmax_l = self._lo.tolist(), self._hi.tolist(), [float(v) for v in vmax]
        self._torso_effort = info[self._torso][10]
        self._wheel_consts = (self.wheels.radius, self.wheels.track, *map(float, self.model.limits.u_max[:2]),
                              self.wheels.omega_max)
        self.link_names = {-1: "base_link", **{j: n for n, j in link.items()}}
        self._com = np.array(pb.getDynamicsInfo(b, -1, physicsClientId=c)[3])
        m = self.model.model
        slots = [(i, m.joints[k].idx_q, m.joints[k].nq) for i, k in enumerate(range(2, m.njoints))]
        # (arm index, slot in Pinocchio's q) of the one-slot joints and of the (cos, sin) ones
        self._pin_one = tuple(np.array(x, dtype=int) for x in zip(*[(i, q) for i, q, n in slots if n == 1]))
        self._pin_two = tuple(np.array(x, dtype=int) for x in zip(*[(i, q) for i, q, n in slots if n == 2]))
        self._qpin, self._pdata = pin.neutral(m), m.createData()
        fk = [(i, m.joints[k].idx_q, m.joints[k].nq) for i, k in enumerate(range(1, m.njoints))]
        self._fk_one = tuple(np.array(x, dtype=int) for x in zip(*[(i, q) for i, q, n in fk if n == 1]))
        self._fk_two = tuple(np.array(x, dtype=int) for x in zip(*[(i, q) for i, q, n in fk if n == 2]))
        self._qfk, self._fkdata = pin.neutral(m), m.createData()
        self._eff_arm, self._lo_arm, self._hi_arm = self._effort[:7].copy(), self._lo[:7].copy(), self._hi[:7].copy()
        self._ramps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._last_scan: tuple[list, frozenset] = ([None], frozenset())

    def _set_dynamics(self) -> None:
        """No artificial damping; wheel, caster and link friction; the self-collision filter."""
        c, b = self.client, self.body
        pb.changeDynamics(b, -1, linearDamping=0.0, angularDamping=0.0, lateralFriction=0.5, physicsClientId=c)
        for j in range(pb.getNumJoints(b, physicsClientId=c)):
            pb.changeDynamics(b, j, lateralFriction=0.5, jointDamping=0.0, physicsClientId=c)
        for j in self._support:
            mu = self.cfg.friction if j in self._wheel else 0.0
            pb.changeDynamics(b, j, lateralFriction=mu, rollingFriction=0.0, spinningFriction=0.0,
                              physicsClientId=c)
        if self.cfg.self_collision:
            for a, k in _excluded_pairs(b, c):
                pb.setCollisionFilterPair(b, b, a, k, 0, physicsClientId=c)

    def close(self) -> None:
        """Disconnect from pybullet (idempotent)."""
        if getattr(self, "client", None) is not None and self.client >= 0 and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __enter__(self) -> "PhysicsPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: pybullet may be gone already
            pass

    # ------------------------------------------------------------------ Plant interface
    def reset(self, base: np.ndarray, arm: np.ndarray) -> RobotState:
        """Place the robot at rest: base (3,) [x, y, phi] (m, m, rad) on the ground, arm (7,)
        q2..q8 (rad), torso at the model's height; stand still for ``cfg.settle`` s under
        gravity; zero the counters; return the read-back state.

        The world is first restored to its state right after loading, so an episode depends
        only on its arguments and the seed, not on what the plant ran before.
        """
        base = check_array("base", base, (3,))
        arm = check_array("arm", arm, (NTHETA - 1,))
        c, b = self.client, self.body
        pb.restoreState(stateId=self._fresh, physicsClientId=c)
        com = np.array([base[0], base[1], self.wheels.clearance]) + _rz(base[2]) @ self._com
        quat = pb.getQuaternionFromEuler([0.0, 0.0, float(base[2])])
        pb.resetBasePositionAndOrientation(b, com.tolist(), quat, physicsClientId=c)
        pb.resetBaseVelocity(b, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=c)
        pb.resetJointState(b, self._torso, self.model.torso, 0.0, physicsClientId=c)
        pb.setJointMotorControl2(b, self._torso, pb.POSITION_CONTROL, targetPosition=self.model.torso,
                                 force=self._torso_effort, physicsClientId=c)
        start = np.concatenate([arm, [0.0, 0.0]])
        for j, q in zip(self._servo, start):
            pb.resetJointState(b, j, float(q), 0.0, physicsClientId=c)
        self._phi, self._r, self._q = float(base[2]), start.tolist(), start.copy()
        self._rng = np.random.default_rng(self.cfg.seed)
        self._queue = deque(np.zeros(NU) for _ in range(self.cfg.latency))
        self._counts = dict.fromkeys(("self", "ground", "self_periods", "ground_periods", "support_lost"), 0)
        self._touching = frozenset()
        self._w, self.limited = [0.0] * len(self._servo), 0
        self._advance(round(self.cfg.settle / self.h))
        self._counts = dict.fromkeys(self._counts, 0)
        self.saturations, self._saturated, self.limited = 0, False, 0
        self._read()
        return self.state()

    def apply(self, u: np.ndarray) -> RobotState:
        """Hold the command u (9,) [v m/s, phi_dot rad/s, q2_dot..q8_dot rad/s] over one period
        (``cfg.latency`` periods after it was given) and return the read-back state."""
        u = check_array("u", u, (NU,))
        self._queue.append(u)
        self._saturated = self._drive(self._queue.popleft())
        self.saturations += int(self._saturated)
        seen = self._advance(self.substeps)
        self._counts["self_periods"] += int(any(k[0] == "self" for k in seen))
        self._counts["ground_periods"] += int(any(k[0] == "ground" for k in seen))
        self._counts["support_lost"] += int(sum(k[0] == "support" for k in self._touching) < len(self._support))
        self._read()
        return self.state()

    def state(self) -> RobotState:
        """The last read-back state: base (3,), theta (8,) [phi, q2..q8], ee (6,), saturated."""
        th = np.concatenate([[self._phi], self._q_read])
        ee = self._fk(th)
        ee[:2] += self._base[:2]
        return RobotState(self._base.copy(), th, ee, self._saturated)

    def contacts(self) -> dict[str, int]:
        """Counters since reset: ``self`` / ``ground``: contacts begun between two of the robot's
        links / between the ground and a link other than the wheels and casters (each touching
        pair counted once per onset, checked every physics step); ``self_periods`` /
        ``ground_periods``: periods with such a contact; ``support_lost``: periods that ended
        with a wheel or caster off the ground."""
        return dict(self._counts)

    # ------------------------------------------------------------------ diagnostics
    def velocities(self) -> np.ndarray:
        """Speeds now, read from the simulation, in the command's coordinates (9,):
        [v (m/s, base_link along its heading), phi_dot (rad/s), q2_dot..q8_dot (rad/s)]."""
        c, b = self.client, self.body
        lin, ang = pb.getBaseVelocity(b, physicsClientId=c)
        _, orn = pb.getBasePositionAndOrientation(b, physicsClientId=c)
        R = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        v = np.array(lin) - np.cross(ang, R @ self._com)  # base_link origin, not the centre of mass
        qd = [s[1] for s in pb.getJointStates(b, self._arm, physicsClientId=c)]
        return np.array([v @ R[:, 0], ang[2], *qd])

    def odometry(self) -> np.ndarray:
        """(v m/s, phi_dot rad/s) (2,) now, from the wheels' joint speeds (what the drive does;
        the chassis may differ by the wheels' slip and its rocking on the casters)."""
        wr, wl = (s[1] for s in pb.getJointStates(self.body, self._wheel, physicsClientId=self.client))
        return np.array([0.5 * self.wheels.radius * (wr + wl), self.wheels.radius * (wr - wl) / self.wheels.track])

    def chassis(self) -> tuple[np.ndarray, np.ndarray]:
        """base_link at the last read-back: (position (3,) m, [roll, pitch, yaw] (3,) rad)."""
        origin, R = self._chassis
        rpy = np.array([math.atan2(R[2, 1], R[2, 2]), math.asin(max(-1.0, min(1.0, -R[2, 0]))),
                        math.atan2(R[1, 0], R[0, 0])])
        return origin.copy(), rpy

    def energy(self) -> tuple[float, float]:
        """(kinetic, potential) energy of the robot now (J); potential from the ground up."""
        c, b = self.client, self.body
        lin, ang = pb.getBaseVelocity(b, physicsClientId=c)
        pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=c)
        links = sorted(self.link_names)[1:]
        states = [(pos, orn, lin, ang)] + [(s[0], s[1], s[6], s[7]) for s in
                                           pb.getLinkStates(b, links, computeLinkVelocity=1, physicsClientId=c)]
        kin = pot = 0.0
        for link, (p, q, v, w) in zip([-1] + links, states):
            mass, _, inertia = pb.getDynamicsInfo(b, link, physicsClientId=c)[:3]
            wl = np.array(pb.getMatrixFromQuaternion(q)).reshape(3, 3).T @ np.array(w)  # in the inertia frame
            kin += 0.5 * mass * float(np.dot(v, v)) + 0.5 * float(wl @ (np.array(inertia) * wl))
            pot += mass * GRAVITY * p[2]
        return kin, pot

    # ------------------------------------------------------------------ internals
    def _drive(self, u: np.ndarray) -> bool:
        """Set the servos' speeds w (9,) [arm (rad/s), right and left wheel (rad/s)] for u (9,);
        True if u was saturated (to ``u_max``, or the wheels to their speed limit)."""
        uc = self.model.saturate(u)
        wr, wl, scaled = wheel_speeds(float(uc[0]), float(uc[1]), self.wheels)
        self._w = [*uc[2:].tolist(), wr, wl]
        return bool(scaled or np.any(uc != u))

    def _advance(self, steps: int) -> set:
        """Take ``steps`` physics steps of the servos on the held speeds w, counting contact
        onsets; return every contact item seen (see the module docstring for the servo).

        Per step: one torque call (the feed-forward), one velocity-motor call for all nine
        servos, the step, one joint-state read and one contact read; everything else is plain
        Python on the read tuples (numpy's per-call overhead on (9,) arrays costs more: see
        :meth:`_targets`)."""
        c, b, arm, servo = self.client, self.body, self._arm, self._servo
        motors, step, read = pb.setJointMotorControlArray, pb.stepSimulation, pb.getJointStates
        torque, velocity = pb.TORQUE_CONTROL, pb.VELOCITY_CONTROL
        targets, limit, scan, counts = self._targets, self._limit_speeds, self._scan, self._counts
        G, F = self._feedforward(steps)
        seen: set = set()
        states = read(b, servo, physicsClientId=c)
        for k in range(steps):
            motors(b, arm, torque, forces=G[k], physicsClientId=c)
            # pybullet's velocity gain defaults to 1: the motor aims at the target speed itself
            motors(b, servo, velocity, targetVelocities=targets(states), forces=F[k], physicsClientId=c)
            step(physicsClientId=c)
            states = limit(read(b, servo, physicsClientId=c))
            now = scan()
            if now != self._touching:
                for item in now - self._touching:
                    if item[0] != "support":
                        counts[item[0]] += 1
                self._touching = now
                seen |= now
            elif not k:
                seen |= now
            if self.probe is not None:
                self.probe(self)
        self._states = states
        return seen

    def _targets(self, states) -> list[float]:
        """The servos' motor speeds (9,) for one step, from the joint states (q, v) now:
        ``v + kd (w - v) + kp (r - q) / h`` within each joint's speed limit, the wheels' pair
        within the base's limits too; then r += h w. r is kept within ``servo_window`` of the
        joint; at a position limit it stops and a speed into the limit is cut.

        Plain Python over the nine joints: the same law on (9,) numpy arrays (two conversions
        from the state tuples, a dozen ufunc calls, one ``tolist``) gives the same speeds bit for
        bit and took 3.5-4.7x as long (timeit, best of 9 x 5000 calls, load average 6-12)."""
        h, win, kp_h, kd = self.h, self.cfg.servo_window, self._kp_h, self._kd
        out, r = [], []
        for s, wi, ri, lo, hi, vmax in zip(states, self._w, self._r, self._lo_l, self._hi_l, self._vmax_l):
            q, v = s[0], s[1]
            ri = q - win if ri < q - win else (q + win if ri > q + win else ri)
            if ri >= hi:
                ri, wi = hi, (wi if wi < 0.0 else 0.0)
            elif ri <= lo:
                ri, wi = lo, (wi if wi > 0.0 else 0.0)
            t = v + kd * (wi - v) + kp_h * (ri - q)
            out.append(vmax if t > vmax else (-vmax if t < -vmax else t))
            r.append(ri + h * wi)
        self._r = r
        out[-2], out[-1] = self._wheel_limit(out[-2], out[-1])
        return out

    def _limit_speeds(self, states):
        """The drives' speed limiter: a joint found beyond its speed limit after a step (the
        iterative solver can leave a motor a few per cent past its target), or a wheel pair
        beyond the base's limits (v, phi_dot), is set back to the limit. Returns the joint
        states as they now are."""
        for s, vmax in zip(states, self._vmax_l):
            if s[1] > vmax or s[1] < -vmax:
                break
        else:
            wr, wl = states[-2][1], states[-1][1]
            if self._wheel_limit(wr, wl) == (wr, wl):
                return states
        speeds = [min(max(s[1], -vmax), vmax) for s, vmax in zip(states, self._vmax_l)]
        speeds[-2], speeds[-1] = self._wheel_limit(speeds[-2], speeds[-1])
        states = list(states)
        for i, (s, v) in enumerate(zip(states, speeds)):
            if s[1] != v:
                pb.resetJointState(self.body, self._servo[i], s[0], v, physicsClientId=self.client)
                states[i] = (s[0], v) + tuple(s[2:])
        self.limited += 1
        return states

    def _wheel_limit(self, wr: float, wl: float) -> tuple[float, float]:
        """Wheel speeds (rad/s) within the base's (v, phi_dot) limits and the wheels' own."""
        radius, track, vmax, wmax, omax = self._wheel_consts
        v, phi_dot = 0.5 * radius * (wr + wl), radius * (wr - wl) / track
        if -vmax <= v <= vmax and -wmax <= phi_dot <= wmax and -omax <= wr <= omax and -omax <= wl <= omax:
            return wr, wl
        v, phi_dot = min(max(v, -vmax), vmax), min(max(phi_dot, -wmax), wmax)
        wr, wl = (v + 0.5 * track * phi_dot) / radius, (v - 0.5 * track * phi_dot) / radius
        peak = max(abs(wr), abs(wl))
        return (wr * omax / peak, wl * omax / peak) if peak > omax else (wr, wl)

    def _feedforward(self, steps: int) -> tuple[list, list]:
        """Gravity feed-forward G (steps, 7) (N m) of the arm, interpolated between the joints
        now and where the held speeds take them by the period's end (within the position
        limits), and the motors' share F (steps, 9) of the effort limits (N m), as lists."""
        eff, lo, hi = self._eff_arm, self._lo_arm, self._hi_arm
        q0 = self._q[:7]
        q1 = np.minimum(np.maximum(q0 + steps * self.h * np.array(self._w[:7]), lo), hi)
        g0, g1 = self._gravity(q0), self._gravity(q1)
        if steps not in self._ramps:
            F = np.empty((steps, 9))
            F[:, 7:] = self._effort[7:]
            self._ramps[steps] = (np.arange(steps)[:, None] / max(steps, 1), F)
        ramp, F = self._ramps[steps]
        G = np.minimum(np.maximum(g0 + ramp * (g1 - g0), -eff), eff)
        F[:, :7] = eff - np.abs(G)
        return G.tolist(), F.tolist()

    def _gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torques (7,) (N m) of the planner's model at arm joints q (7,) (rad): what
        each joint needs to hold the arm still; the base is level and its heading does not
        matter."""
        qp, (i1, s1), (i2, s2) = self._qpin, self._pin_one, self._pin_two
        qp[s1] = q[i1]
        qp[s2], qp[np.add(s2, 1)] = np.cos(q[i2]), np.sin(q[i2])
        return pin.computeGeneralizedGravity(self.model.model, self._pdata, qp)[1:].copy()

    def _fk(self, theta: np.ndarray) -> np.ndarray:
        """``FetchModel.fk`` of one configuration theta (8,) -> (6,), on the plant's own
        Pinocchio data and configuration buffer (the same arithmetic, without the batch
        handling: a third of the model's call time)."""
        qp, (i1, s1), (i2, s2) = self._qfk, self._fk_one, self._fk_two
        qp[s1] = theta[i1]
        qp[s2], qp[s2 + 1] = np.cos(theta[i2]), np.sin(theta[i2])
        pin.framesForwardKinematics(self.model.model, self._fkdata, qp)
        M = self._fkdata.oMf[self.model.ee_frame]
        return np.concatenate([M.translation, rpy_from_matrix(M.rotation[None])[0]])

    def _scan(self) -> frozenset:
        """Contacts now (closest points within ``TOUCH`` m): ("self", link, link), ("ground",
        link) and ("support", link) items; pybullet also reports pairs a little apart. The items
        are a function of the touching (body, link, link) triples: built again only when those
        change (most steps they are the four supports of the step before)."""
        pts = [(p[2], p[3], p[4]) for p in pb.getContactPoints(bodyA=self.body, physicsClientId=self.client)
               if p[8] <= TOUCH]
        if pts == self._last_scan[0]:
            return self._last_scan[1]
        now, body, ground, support = set(), self.body, self.ground, self._support
        for other, la, lb in pts:
            if other == body:
                now.add(("self", min(la, lb), max(la, lb)))
            elif other == ground:
                now.add(("support", la) if la in support else ("ground", la))
        self._last_scan = (pts, frozenset(now))
        return self._last_scan[1]

    def _read(self) -> None:
        """Base pose from the chassis, joints from the joint states of the last physics step
        (arm plus encoder noise)."""
        c, b = self.client, self.body
        pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=c)
        R = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        origin = np.array(pos) - R @ self._com
        yaw = math.atan2(R[1, 0], R[0, 0])
        self._phi += (yaw - self._phi + math.pi) % (2.0 * math.pi) - math.pi  # continuous heading
        self._base = np.array([origin[0], origin[1], self._phi])
        self._chassis = (origin, R)
        self._q = np.array([s[0] for s in self._states])  # the last step's joint states
        q = self._q[: len(self._arm)]
        if self.cfg.encoder_noise > 0.0:
            q = q + self._rng.normal(0.0, self.cfg.encoder_noise, q.shape)
        self._q_read = q
