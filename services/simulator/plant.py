"""Robot plants behind one interface (DESIGN decision 10): the kinematic plant (this module,
eq. (2) integrated exactly) and the physics plant (:mod:`services.simulator.physics`, pybullet
dynamics); :func:`make_plant` builds either by name. A hardware bridge takes their place.

A plant holds the robot's state, applies velocity commands ``u = [v, phi_dot, q2_dot..q8_dot]``
(9,) for one period under the robot's velocity and position limits, and reports the state.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.domain.errors import DarcValueError, check_array
from services.domain.robot import NTHETA, NU, FetchModel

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
        th = self.theta
        ee = self.model.fk_unchecked(th)  # th is built here: FetchModel.fk without its checks
        ee[:2] += self._base[:2]
        return RobotState(self._base.copy(), th, ee, self._saturated)

    def apply(self, u: np.ndarray) -> RobotState:
        u = check_array("u", u, (NU,))
        th, uc = self.model.integrate(self.theta, u, self.dt)
        self._saturated = bool((uc != u).any())
        self.saturations += int(self._saturated)
        x, y, phi = self._base
        self._base = np.array([x + self.dt * uc[0] * np.cos(phi), y + self.dt * uc[0] * np.sin(phi), th[0]])
        self._arm = th[1:]
        return self.state()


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
