"""Issue 20: how far a plant lands from the planner's prediction of it, and what that means for
the speculative candidate draw (services/planner/prefetch.py, ``speculate_tol``).

    python -m experiments.servo_lag [--scenarios A B] [--seeds 0 1] [--steps 500] [--plant physics]

Runs lockstep episodes in process (the darc variant's PO-HU, nominal reference, eta 0.3 by
default) and records each plan's theta0 and command u. The prediction of step k+1 is
``FetchModel.integrate(theta0(k), u(k))``, the configuration the planner draws step k+1's
candidates for; the lag is the max-abs difference (continuous joints wrapped) between it and
the measured theta0(k+1). For each tolerance it prints the share of steps whose state falls
outside it, i.e. that a realtime planner with that ``speculate_tol`` plans without candidates.
The kinematic plant follows the commands exactly: its lag is zero.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

TOLERANCES = (2e-3, 5e-3, 1e-2, 2e-2, 3e-2)


def lags(model, theta: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """theta (T+1, 8) the configurations of an episode, u (T, 9) its commands -> (T,) max-abs
    wrapped difference between theta(k+1) and integrate(theta(k), u(k))."""
    pred = np.array([model.integrate(theta[k], u[k], dt)[0] for k in range(len(u))])
    return np.max(np.abs(model.wrapped_delta(theta[1:], pred)), axis=1)


def episode(scenario: str, seed: int, steps: int, plant: str = "physics", method: str = "PO-HU",
            variant: str = "darc", eta: float = 0.3) -> np.ndarray:
    """The lags (steps,) of one in-process episode (:func:`lags` of its configurations and its
    applied commands: integrate saturates a command as the plant does, so applied or planned
    give the same prediction)."""
    from services.domain.robot import FetchModel
    from services.inprocess import EpisodeConfig, run_episode
    from services.planner.core import PlannerConfig
    from services.simulator.plant import make_plant

    model = FetchModel()
    pc = PlannerConfig(method=method, eta=eta, variant=variant)
    sim_plant = make_plant(plant, model, pc.dt, **({"seed": seed} if plant == "physics" else {}))
    try:
        res = run_episode(EpisodeConfig(scenario=scenario, steps=steps, seed=seed, planner=pc), model, sim_plant)
    finally:
        if hasattr(sim_plant, "close"):
            sim_plant.close()
    return lags(model, res.theta, res.u, pc.dt)


def summary(lag: np.ndarray, tolerances=TOLERANCES) -> dict:
    """Median, 90th percentile and max of the lags (rad), and the share of steps above each tolerance."""
    return {"median": float(np.median(lag)), "p90": float(np.percentile(lag, 90)), "max": float(np.max(lag)),
            "outside": {f"{t:g}": float(np.mean(lag > t)) for t in tolerances}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.servo_lag", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", nargs="+", default=["A", "B"], choices=("A", "B"))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--plant", default="physics", choices=("physics", "kinematic"))
    p.add_argument("--variant", default="darc", choices=("darc", "paper"))
    p.add_argument("--json", action="store_true", help="one JSON object per episode")
    a = p.parse_args(argv)
    for sc in a.scenarios:
        for seed in a.seeds:
            s = summary(episode(sc, seed, a.steps, a.plant, variant=a.variant))
            if a.json:
                print(json.dumps({"scenario": sc, "seed": seed, "plant": a.plant, "variant": a.variant, **s}))
                continue
            out = ", ".join(f"> {t}: {v:.1%}" for t, v in s["outside"].items())
            print(f"{sc} seed {seed} ({a.plant}, {a.variant}): lag median {s['median']:.2e}, p90 {s['p90']:.2e}, "
                  f"max {s['max']:.2e} rad; steps outside {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
