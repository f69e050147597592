"""Human paths for the predictor: the shipped scenario files and random training paths.

* :func:`write_scenarios` / :func:`load_scenario`: the designed expected paths E[r(k)] of
  scenarios A and B (500 x 6, columns x, y, z, roll, pitch, yaw) as CSV files under
  ``deploy/scenarios/``, starting at the robot's initial end-effector pose ``f(THETA_GIVEN)``.
* :func:`random_expected_path` / :func:`training_paths`: random smooth human paths for training
  the LSTM (walking speed ramps, lateral weaves, turns, handle-height weaves, small orientation
  wobble), starting at random poses near the robot's initial end-effector pose, realised with the
  human model of eq. (1) at a random eta in [0, 0.8]. A and B are held out: any candidate whose
  expected path comes within :data:`HOLDOUT_MARGIN` (max distance after aligning the starts) of
  A or B is rejected and redrawn, so training never contains them.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from services.domain.errors import DarcValueError, check_array
from services.domain.scenario import DESIGN_WAYPOINTS, SCENARIOS, HumanModel, expected_path

REPO = Path(__file__).resolve().parents[2]
SCENARIO_DIR = REPO / "deploy" / "scenarios"
COLUMNS = ("x", "y", "z", "roll", "pitch", "yaw")
DT = 0.1
ETA_RANGE = (0.0, 0.8)
HOLDOUT_MARGIN = 0.5
"""Minimum max-distance (m, position, starts aligned) between a training path and A or B."""


@lru_cache(maxsize=1)
def initial_ee() -> np.ndarray:
    """The robot's initial end-effector pose f(THETA_GIVEN), base at the origin : (6,)."""
    from services.domain.robot import FetchModel
    from services.domain.scenario import THETA_GIVEN

    return np.asarray(FetchModel().fk(np.array(THETA_GIVEN)), dtype=float).copy()


def designed_path(name: str, steps: int = DESIGN_WAYPOINTS) -> np.ndarray:
    """E[r(k)] of scenario ``name`` from the robot's initial end-effector pose : (steps, 6)."""
    return expected_path(name, initial_ee(), steps, DT)


# ---------------------------------------------------------------------- scenario files
def write_scenarios(out_dir: str | Path = SCENARIO_DIR) -> list[Path]:
    """Write ``A.csv`` and ``B.csv`` (header x,y,z,roll,pitch,yaw; 500 rows) into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name in SCENARIOS:
        p = out / f"{name}.csv"
        np.savetxt(p, designed_path(name), delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.17g")
        files.append(p)
    return files


def load_scenario(name: str, directory: str | Path = SCENARIO_DIR) -> np.ndarray:
    """Read the shipped expected path of scenario ``name`` : (500, 6), checked shape and finite."""
    if name not in SCENARIOS:
        raise DarcValueError(f"scenario: expected one of {SCENARIOS} but found {name!r}")
    p = Path(directory) / f"{name}.csv"
    if not p.is_file():
        raise DarcValueError(f"scenario: expected the file {p} but found none (run write_scenarios)")
    with open(p) as fh:
        header = fh.readline().strip().split(",")
    if tuple(header) != COLUMNS:
        raise DarcValueError(f"{p.name}: expected header {','.join(COLUMNS)} but found {','.join(header)}")
    data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    return check_array(f"{p.name}", data, (DESIGN_WAYPOINTS, 6))


# ---------------------------------------------------------------------- random training paths
def _speed_profile(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Speed (m/s) over time: a peak in [0.06, 0.22] m/s, ramps at start and maybe at the end,
    slow random variations of up to +-30 %."""
    T = t[-1]
    vmax = rng.uniform(0.06, 0.22)
    t_r = rng.uniform(2.0, 6.0)
    up = np.clip(t / t_r, 0, 1)
    down = np.clip((T - t) / t_r, 0, 1) if rng.random() < 0.7 else np.ones_like(t)
    v = 0.5 - 0.5 * np.cos(np.pi * up * down)
    n = rng.integers(1, 4)
    mod = np.ones_like(t)
    for _ in range(n):
        mod += rng.uniform(0, 0.3 / n) * np.sin(2 * np.pi * t / rng.uniform(8, 40) + rng.uniform(0, 2 * np.pi))
    # sometimes a stop-and-go pause in the middle
    if rng.random() < 0.25:
        tc, w = rng.uniform(0.3 * T, 0.7 * T), rng.uniform(2, 6)
        mod *= 1 - np.exp(-0.5 * ((t - tc) / w) ** 2) * rng.uniform(0.5, 1.0)
    return vmax * v * mod


def _heading(t: np.ndarray, v: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Heading (rad): a random start direction plus 0-3 smooth turns of +-(20..120) degrees on
    radii of 1.5-4 m (turn duration = arc length / local speed), plus a gentle meander."""
    psi = np.full_like(t, rng.uniform(-np.pi, np.pi))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    L = s[-1]
    for _ in range(rng.integers(0, 4)):
        ang = np.deg2rad(rng.uniform(20, 120)) * rng.choice([-1, 1])
        arc = abs(ang) * rng.uniform(1.5, 4.0)
        s0 = rng.uniform(0.05, 0.85) * L
        frac = np.clip((s - s0) / max(arc, 1e-9), 0, 1)
        psi += ang * (0.5 - 0.5 * np.cos(np.pi * frac))
    if rng.random() < 0.5:
        psi += rng.uniform(0, 0.3) * np.sin(2 * np.pi * t / rng.uniform(15, 50) + rng.uniform(0, 2 * np.pi))
    return psi


def random_expected_path(rng: np.random.Generator, steps: int = DESIGN_WAYPOINTS,
                         start: np.ndarray | None = None) -> np.ndarray:
    """One random smooth E[r(k)] : (steps, 6) (no disturbance yet). Not checked against A/B."""
    t = np.arange(steps) * DT
    if start is None:
        start = initial_ee() + np.concatenate([rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.2, 0.2, 3)])
    v = _speed_profile(t, rng)
    psi = _heading(t, v, rng)
    dx = v * np.cos(psi) * DT
    dy = v * np.sin(psi) * DT
    x = np.concatenate([[0.0], np.cumsum(0.5 * (dx[1:] + dx[:-1]))])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (dy[1:] + dy[:-1]))])
    # lateral weave along the normal of the walking direction, enveloped to start at 0
    env = np.sin(np.pi * np.clip(t / t[-1], 0, 1)) ** rng.uniform(0.5, 2.0)
    lat = rng.uniform(0, 0.4) * np.sin(2 * np.pi * t / rng.uniform(10, 35) + rng.uniform(0, 2 * np.pi)) * env
    lat -= lat[0]
    x += -np.sin(psi) * lat
    y += np.cos(psi) * lat
    z = rng.uniform(0, 0.1) * np.sin(2 * np.pi * t / rng.uniform(10, 30) + rng.uniform(0, 2 * np.pi)) * env
    z -= z[0]
    r = np.tile(np.asarray(start, dtype=float), (steps, 1))
    r[:, 0] += x
    r[:, 1] += y
    r[:, 2] += z
    for j in range(3, 6):  # small smooth orientation wobble (A and B keep it constant)
        a = rng.uniform(0, 0.05) * np.sin(2 * np.pi * t / rng.uniform(10, 40) + rng.uniform(0, 2 * np.pi))
        r[:, j] += a - a[0]
    return r


def distance_to_scenarios(path: np.ndarray) -> dict[str, float]:
    """Max position distance between ``path`` and each designed scenario, starts aligned."""
    out = {}
    for name in SCENARIOS:
        ref = designed_path(name, len(path))
        d = (path[:, :3] - path[0, :3]) - (ref[:, :3] - ref[0, :3])
        out[name] = float(np.max(np.linalg.norm(d, axis=1)))
    return out


def training_paths(n: int, seed: int, steps: int = DESIGN_WAYPOINTS,
                   eta_range: tuple[float, float] = ETA_RANGE) -> tuple[list[np.ndarray], np.ndarray]:
    """``n`` realised random human paths (each (steps, 6)) and their eta values (n,).

    Each expected path is redrawn until it is at least :data:`HOLDOUT_MARGIN` from A and B,
    then realised by eq. (1) with the planner's default alpha and Sigma(eta)."""
    from services.domain.human import disturbance

    if n < 1:
        raise DarcValueError(f"n: expected >= 1 but found {n}")
    rng = np.random.default_rng([seed, 7])
    paths, etas = [], np.empty(n)
    for i in range(n):
        while True:
            e = random_expected_path(rng, steps)
            if min(distance_to_scenarios(e).values()) > HOLDOUT_MARGIN:
                break
        eta = rng.uniform(*eta_range)
        dist = disturbance(float(eta))
        paths.append(HumanModel(e, dist.alpha, dist.Sigma).realise(rng))
        etas[i] = eta
    return paths, etas


def realised_scenario(name: str, eta: float, seed: int, steps: int = DESIGN_WAYPOINTS) -> np.ndarray:
    """A realised path of scenario ``name`` at ``eta`` (held out from training) : (steps, 6)."""
    from services.domain.human import disturbance

    dist = disturbance(float(eta))
    human = HumanModel(designed_path(name, steps), dist.alpha, dist.Sigma)
    return human.realise(np.random.default_rng([seed, 1]))
