"""CVAE training triples ``(theta0, theta, s)`` (DESIGN decision 7).

* ``theta0`` uniform within the limits (phi and the continuous roll joints in [-pi, pi]);
* ``theta = theta0 + N(0, perturb^2)`` per joint, bounded joints clipped to their limits;
  continuous joints are *not* wrapped, so ``theta`` stays next to ``theta0`` (the candidate is
  reached from ``theta0`` by a small joint motion, never by a 2 pi jump);
* ``s = f(theta)`` by Pinocchio forward kinematics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.domain.errors import DarcValueError
from services.domain.robot import FetchModel

KEYS = ("theta0", "theta", "s")


def make_dataset(n: int, seed: int, perturb: float = 0.1, fetch_model: FetchModel | None = None) -> dict:
    """``n`` seeded triples: dict with ``theta0`` (n, 8), ``theta`` (n, 8), ``s`` (n, 6)."""
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise DarcValueError(f"n: expected an integer >= 1 but found {n!r}")
    if not np.isfinite(perturb) or perturb < 0:
        raise DarcValueError(f"perturb: expected a finite std >= 0 (rad) but found {perturb!r}")
    m = fetch_model or FetchModel()
    rng = np.random.default_rng(seed)
    theta0 = m.random_theta(rng, int(n))
    theta = m.clip_theta(theta0 + rng.normal(0.0, perturb, size=theta0.shape))
    s = m.fk(theta)
    return {"theta0": theta0, "theta": theta, "s": s,
            "meta": np.array([int(n), int(seed), float(perturb)])}


def save_dataset(path: str | Path, data: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **data)
    return path


def load_dataset(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset not found: {path}")
    with np.load(path) as z:
        missing = [k for k in KEYS if k not in z]
        if missing:
            raise DarcValueError(f"dataset {path}: expected keys {KEYS} but found {tuple(z.files)}")
        return {k: z[k] for k in z.files}


def add_args(p) -> None:
    p.add_argument("--samples", type=int, required=True, help="number of (theta0, theta, s) triples")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--perturb", type=float, default=0.1, help="std (rad) of theta - theta0 (default 0.1)")
    p.add_argument("--out", required=True, help="output .npz file")


def run(a) -> int:
    if a.samples < 1:
        raise DarcValueError(f"--samples: expected an integer >= 1 but found {a.samples}")
    path = save_dataset(a.out, make_dataset(a.samples, a.seed, a.perturb))
    print(f"wrote {a.samples} triples (seed {a.seed}, perturbation std {a.perturb} rad) to {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``darc dataset cvae --samples N --seed S [--perturb 0.1] --out FILE.npz``."""
    import argparse

    p = argparse.ArgumentParser(prog="darc dataset cvae", description="CVAE training triples (theta0, theta, s)")
    add_args(p)
    return run(p.parse_args(argv))

