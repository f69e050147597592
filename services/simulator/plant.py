"""Robot plants behind one interface (DESIGN decision 10): the kinematic plant (this module,
eq. (2) integrated exactly) and the physics plant (:mod:`services.simulator.physics`, pybullet
dynamics); :func:`make_plant` builds either by name. A hardware bridge takes their place.

A plant holds the robot's state, applies velocity commands ``u = [v, phi_dot, q2_dot..q8_dot]``
(9,) for one period under the robot's velocity and position limits, and reports the state.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.domain.errors import DarcValueError, check_array
from services.domain.fastfk import FastFK
from services.domain.jit import njit
from services.domain.robot import NTHETA, NU, FetchModel, integrate_1d

log = logging.getLogger(__name__)

PLANTS = ("kinematic", "physics")
"""Names :func:`make_plant` accepts ("pybullet" is a deprecated alias of "physics")."""


@dataclass(frozen=True)
class RobotState:
    """base : (3,) [x, y, phi] inertial; theta : (8,) [phi, q2..q8]; ee : (6,) end-effector
    pose in the inertial frame; saturated : whether the last command was clipped."""

    base: np.ndarray
    theta: np.ndarray
    ee: np.ndarray
    saturated: bool = False


class Plant(Protocol):
    def reset(self, base: np.ndarray, arm: np.ndarray) -> RobotState: ...
    def apply(self, u: np.ndarray) -> RobotState: ...
    def state(self) -> RobotState: ...


@njit(cache=True, nogil=True)
def _kinematic_step(base, arm, u, dt, u_max, bounded, lo, hi, base_out, th_out, uc_out):  # pragma: no cover - compiled
    """One period of :class:`KinematicPlant` from base (3,) and arm (7,) under u (9,): the
    joints by :func:`~services.domain.robot.integrate_1d` (FetchModel.integrate), the base by
    eq. (2), ``x + dt v cos(phi)``, ``y + dt v sin(phi)`` with the heading before the step.
    Writes base_out (3,), th_out (8,), uc_out (9,); returns whether u was clipped."""
    th = np.empty(arm.shape[0] + 1)
    th[0] = base[2]
    th[1:] = arm
    clipped = integrate_1d(th, u, dt, u_max, bounded, lo, hi, th_out, uc_out)
    v = dt * uc_out[0]
    base_out[0] = base[0] + v * math.cos(base[2])
    base_out[1] = base[1] + v * math.sin(base[2])
    base_out[2] = th_out[0]
    return clipped


class KinematicPlant:
    """Base per eq. (2), joints integrated from velocities, limits enforced.

    Commands are saturated element-wise to ``u_max``; bounded joints are clipped to their
    position limits (the velocity into a limit is cut so the joint stops there).
    """

    def __init__(self, model: FetchModel, dt: float = 0.1):
        self.model = model
        self.dt = dt
        self._base = np.zeros(3)
        self._arm = np.zeros(NTHETA - 1)
        self._saturated = False
        self.saturations = 0
        self._bounded = np.ascontiguousarray(~model.limits.continuous)
        self._fk = FastFK(model)  # FetchModel.fk of one configuration, to the bit
        lim = model.limits  # load the compiled step now, not on the first command
        _kinematic_step(np.zeros(3), np.zeros(NTHETA - 1), np.zeros(NU), float(dt), lim.u_max, self._bounded,
                        lim.lower, lim.upper, np.empty(3), np.empty(NTHETA), np.empty(NU))

    def reset(self, base: np.ndarray, arm: np.ndarray) -> RobotState:
        self._base = check_array("base", base, (3,)).copy()
        self._arm = check_array("arm", arm, (NTHETA - 1,)).copy()
        self._saturated = False
        self.saturations = 0
        return self.state()

    @property
    def theta(self) -> np.ndarray:
        th = np.empty(NTHETA)
        th[0] = self._base[2]
        th[1:] = self._arm
        return th

    def state(self) -> RobotState:
        return self._state(self.theta)

    def _state(self, th: np.ndarray) -> RobotState:
        """The state at configuration th (8,), a new array the state keeps."""
        ee = self._fk.pose(th)  # th is built by the caller: FetchModel.fk without its checks
        ee[:2] += self._base[:2]
        return RobotState(self._base.copy(), th, ee, self._saturated)

    def apply(self, u: np.ndarray) -> RobotState:
        u = check_array("u", u, (NU,))
        base, th, uc = np.empty(3), np.empty(NTHETA), np.empty(NU)
        lim = self.model.limits
        self._saturated = bool(_kinematic_step(self._base, self._arm, u, float(self.dt), lim.u_max, self._bounded,
                                               lim.lower, lim.upper, base, th, uc))
        self.saturations += int(self._saturated)
        self._base, self._arm = base, th[1:].copy()
        return self._state(th)


def make_plant(name: str, model: FetchModel, dt: float = 0.1, **options) -> Plant:
    """The plant called ``name`` for ``model`` with control period ``dt`` (s).

    name : "kinematic" (:class:`KinematicPlant`; takes no options but ``gui=False``) or
        "physics" (:class:`~services.simulator.physics.PhysicsPlant`; ``options`` are the
        fields of :class:`~services.simulator.physics.PhysicsConfig`: ``gui``, ``latency``,
        ``encoder_noise``, ``seed``, ...). "pybullet" is accepted as an alias of "physics",
        with a deprecation line in the log.
    """
    key = str(name).strip().lower()
    if key == "pybullet":
        log.warning("plant 'pybullet' is deprecated: it now names the physics plant; use 'physics'")
        key = "physics"
    if key == "kinematic":
        extra = sorted(k for k, v in options.items() if not (k == "gui" and not v))
        if extra:
            raise DarcValueError(f"kinematic plant: expected no options (gui=False at most) but found {extra}")
        return KinematicPlant(model, dt=dt)
    if key == "physics":
        from services.simulator.physics import PhysicsPlant  # pybullet is loaded only when asked for

        return PhysicsPlant(model, dt=dt, **options)
    raise DarcValueError(f"plant: expected one of {PLANTS} (or 'pybullet') but found {name!r}")
