"""Issue 14: the runaway episodes at eta = 0.6 and the remedies, measured (docs/DECISIONS.md §9).

    python -m experiments.runaway trace [--variant paper] [--seed 1]   # the failure mode, per run
    python -m experiments.runaway floor [--seed 1]                       # the workspace floor
    python -m experiments.runaway ablation [--seeds 8] [--workers 2]     # each remedy, A_N and B_N

``trace`` runs seed ``--seed`` at eta = 0.6 on A and B with NPO-HU and PO-HU (kinematic plant, in
process) and reports: which joints saturate or sit at a position limit, the human's drift off
the design path (vertical and lateral), the handle's position in the base frame and the heading
against the path, and the error of holding B constant over the horizon (the linear prediction
``e + sum B u`` against the kinematics of the same planned inputs, with and without the plant's
limits). ``floor`` is the least tracking term any controller can reach on that episode: per step
the smallest ``e'Qe`` over all base positions and joint configurations within limits (static IK).
``ablation`` runs the remedies of :data:`REMEDIES` (PlannerConfig fields) over seeds 0..N-1.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

#: name -> PlannerConfig fields (over method, eta) of each remedy measured.
REMEDIES = {
    "paper": {"variant": "paper"},
    "paper + QP (velocity and joint limits)": {"variant": "paper", "solver": "qp"},
    "paper + QP + B re-linearised": {"variant": "paper", "solver": "qp", "relinearise": True},
    "darc": {},
    "darc without carry-over": {"carry_over": False},
    "darc, c(H) prices kappa |dtheta|^2": {"price": "kappa"},
    "darc, one-period execution (tau = dt)": {"spread": False, "tau": 0.1},
    "darc without limit barrier": {"limit_weight": 0.0},
    "darc with closed-form u* (no QP)": {"solver": "closed_form"},
    "darc + B re-linearised": {"relinearise": True},
}
#: The remedies that change NPO-HU (the others only touch pose changes).
NPO_REMEDIES = ("paper", "paper + QP (velocity and joint limits)", "paper + QP + B re-linearised", "darc",
                "darc with closed-form u* (no QP)", "darc + B re-linearised")


# ---------------------------------------------------------------------------- trace
def _run(scenario: str, method: str, seed: int, eta: float, fields: dict, model):
    """One episode stepped by hand: (EpisodeResult, simulation, base (T, 3), B-constant errors (T, 3))."""
    from services.inprocess import EpisodeConfig, make_planner
    from services.planner.control import window_from_poses
    from services.planner.core import PlannerConfig
    from services.predictor.forecast import make_predictor
    from services.simulator.episode import Simulation

    cfg = EpisodeConfig(scenario=scenario, steps=500, seed=seed, planner=PlannerConfig(method=method, eta=eta, **fields))
    pc = cfg.planner
    pl = make_planner(pc, model, seed)
    pl.reset(seed=seed)
    sim = Simulation(cfg.simulation(), model)
    st, r_t = sim.observe()
    pred = make_predictor("nominal", nominal=sim.nominal, horizon=pc.H)
    base, lin = [], []
    for t in range(cfg.steps):
        win = window_from_poses(r_t, pred.forecast(sim.r[max(0, t - 31): t + 1], t).poses, pc.H)
        res = pl.plan(st.theta, st.base[:2], win)
        B = pl.evaluate(res.theta_bar[None], st.theta, st.base[:2], win).B[0]
        lin.append(_linear_error(model, st.base, res.theta_bar, res.u_seq, B, pc.dt))
        base.append(st.base.copy())
        st, r_t = sim.apply(res.u, res.theta_bar)
    return sim.result(), sim, np.array(base), np.array(lin)


def _linear_error(model, base, theta_bar, u_seq, B, dt) -> tuple[float, float, float]:
    """|position of s + sum B u - f(path)| (m) after 1 step and after H steps (plant limits), and
    after H steps without limits (the nonlinearity alone)."""
    from services.domain.cost import pose_error

    s_lin = model.fk(theta_bar)
    s_lin[:2] += base[:2]
    th, b = theta_bar.copy(), base.copy()
    th_n, b_n = theta_bar.copy(), base.copy()
    errs = []
    for u in u_seq:
        s_lin = s_lin + B @ u
        th2, uc = model.integrate(th, u, dt)
        b = np.array([b[0] + dt * uc[0] * np.cos(th[0]), b[1] + dt * uc[0] * np.sin(th[0]), th2[0]])
        th = th2
        th_n = th_n + dt * u[1:]
        b_n = np.array([b_n[0] + dt * u[0] * np.cos(b_n[2]), b_n[1] + dt * u[0] * np.sin(b_n[2]), th_n[0]])
        s, s_n = model.fk(th), model.fk(th_n)
        s[:2] += b[:2]
        s_n[:2] += b_n[:2]
        errs.append((np.linalg.norm(pose_error(s, s_lin)[:3]), np.linalg.norm(pose_error(s_n, s_lin)[:3])))
    return errs[0][0], errs[-1][0], errs[-1][1]


def trace(seed: int = 1, eta: float = 0.6, variant: str = "paper") -> list[dict]:
    """The failure-mode figures of seed ``seed`` on A and B, NPO-HU and PO-HU."""
    from services.domain.robot import FetchModel

    model = FetchModel()
    lim = model.limits
    out = []
    for sc in "AB":
        for meth in ("NPO-HU", "PO-HU"):
            r, sim, base, lin = _run(sc, meth, seed, eta, {"variant": variant}, model)
            out.append(_summary(sc, meth, r, sim, base, lin, lim))
    return out


def _summary(sc, meth, r, sim, base, lin, lim) -> dict:
    err = np.linalg.norm(r.e[:, :3], axis=1)
    k = int(np.argmax(err))
    b = ~lim.continuous
    at = np.zeros(r.theta.shape, dtype=bool)
    at[:, b] = (r.theta[:, b] <= lim.lower[b] + 1e-3) | (r.theta[:, b] >= lim.upper[b] - 1e-3)
    stuck = np.any(at[:-1], axis=1)
    T = len(r.u)
    rel = sim.r[:T, :2] - base[:, :2]
    c, s = np.cos(base[:, 2]), np.sin(base[:, 2])
    fwd, side = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]
    ex = sim.human.expected[:T]
    tang = np.gradient(ex[:, :2], axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-12
    dev = sim.r[:T, :2] - ex[:, :2]
    lat = -tang[:, 1] * dev[:, 0] + tang[:, 0] * dev[:, 1]
    dphi = base[:, 2] - np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
    return {"scenario": sc, "method": meth, "total_cost": r.total_cost, "max_error_mm": float(err[k] * 1e3),
            "max_error_step": k, "saturated_steps_per_input": (np.abs(r.u) >= lim.u_max - 1e-9).sum(0).tolist(),
            "steps_at_limit_per_joint": at.sum(0).tolist(), "z_drift_max_m": float(np.max(sim.r[:, 2] - sim.human.expected[:, 2])),
            "lateral_drift_m": [float(lat.min()), float(lat.max())],
            "handle_in_base_frame_m": {"forward": [float(fwd.min()), float(fwd.max())], "lateral": [float(side.min()), float(side.max())],
                                       "at_peak": [float(fwd[k]), float(side[k])]},
            "heading_minus_path_max_rad": float(np.max(np.abs(dphi))),
            "corr_heading_offset_lateral_drift": float(np.corrcoef(dphi, lat)[0, 1]),
            "B_constant_error_mm": {"free: 1 step, k=H, k=H no limits": _mean_mm(lin[~stuck]),
                                    "a joint at its limit: 1 step, k=H, k=H no limits": _mean_mm(lin[stuck]),
                                    "steps free / at a limit": [int((~stuck).sum()), int(stuck.sum())]}}


def _mean_mm(lin: np.ndarray) -> list[float]:
    """Column means (mm) of (n, 3) errors in m."""
    return [float(v) for v in np.mean(lin, axis=0) * 1e3] if len(lin) else []


# ---------------------------------------------------------------------------- floor
def floor(scenario: str, seed: int = 1, eta: float = 0.6, q: float = 1500.0, starts: int = 10) -> dict:
    """Least ``sum_t e(t)' Q e(t)`` over base positions and joints within limits, per step
    (scipy least squares, warm-started from the previous step, ``starts`` random restarts where
    the pose is out of reach)."""
    from scipy.optimize import least_squares

    from services.domain.cost import pose_error
    from services.domain.human import disturbance
    from services.domain.robot import FetchModel
    from services.domain.scenario import THETA_GIVEN, initial_ee, scenario_human

    m = FetchModel()
    lim = m.limits
    h = scenario_human(scenario, 500, disturbance(eta), 0.1, initial_ee(m))
    r = h.realise(np.random.default_rng([seed, 1]))
    lo = np.concatenate([[-20.0, -20.0], lim.lower])
    hi = np.concatenate([[20.0, 20.0], lim.upper])
    lo[2], hi[2] = -np.inf, np.inf

    def res(x, tgt):
        s = m.fk(x[2:])
        s[:2] += x[:2]
        return pose_error(s, tgt)

    x, rng, per = np.concatenate([[0.0, 0.0], THETA_GIVEN]), np.random.default_rng(0), np.zeros(500)
    for t in range(1, 501):
        sol = least_squares(res, np.clip(x, lo + 1e-9, hi - 1e-9), bounds=(lo, hi), args=(r[t],))
        for _ in range(starts if sol.cost > 1e-8 else 0):
            x0 = np.concatenate([r[t, :2] - 0.5 * rng.uniform(0, 1, 2), m.random_theta(rng, 1)[0]])
            s2 = least_squares(res, np.clip(x0, lo + 1e-9, hi - 1e-9), bounds=(lo, hi), args=(r[t],))
            sol = s2 if s2.cost < sol.cost else sol
        x = sol.x
        e = res(x, r[t])
        per[t - 1] = q * e @ e
    return {"scenario": scenario, "seed": seed, "eta": eta, "floor_tracking": float(per.sum()),
            "steps_out_of_reach": int((per > 1e-3).sum()), "max_per_step": float(per.max())}


# ---------------------------------------------------------------------------- ablation
def _one(job):
    fields, sc, meth, seed, eta = job
    from services.inprocess import EpisodeConfig, run_episode
    from services.planner.core import PlannerConfig

    r = run_episode(EpisodeConfig(scenario=sc, steps=500, seed=seed, planner=PlannerConfig(method=meth, eta=eta, **fields)))
    return {"total_cost": r.total_cost, "saturated": r.saturated}


def ablation(seeds: int = 8, workers: int = 2) -> dict:
    """Mean C_total of every remedy on A_N, B_N at eta 0.3, 0.6 (PO-HU; NPO-HU where it changes)."""
    import multiprocessing as mp

    jobs = [(name, m, sc, eta, s) for name in REMEDIES for m in ("PO-HU", "NPO-HU")
            if m == "PO-HU" or name in NPO_REMEDIES for sc in "AB" for eta in (0.3, 0.6) for s in range(seeds)]
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(workers) as pool:
        res = pool.map(_one, [(REMEDIES[n], sc, m, s, eta) for n, m, sc, eta, s in jobs], chunksize=2)
    rows: dict = {}
    for (n, m, sc, eta, s), r in zip(jobs, res):
        cell = rows.setdefault(n, {}).setdefault(m, {}).setdefault(f"{sc}_N|{eta:g}", {"costs": [], "saturated": 0})
        cell["costs"].append(r["total_cost"])
        cell["saturated"] += r["saturated"]
    for by_m in rows.values():
        for by_c in by_m.values():
            for c in by_c.values():
                c["mean"], c["max"] = float(np.mean(c["costs"])), float(np.max(c["costs"]))
    return {"seeds": seeds, "episodes": len(jobs), "wall_s": time.perf_counter() - t0, "remedies": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.runaway", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    t = sub.add_parser("trace", help="the failure mode of one seed at eta = 0.6")
    t.add_argument("--seed", type=int, default=1)
    t.add_argument("--variant", choices=("paper", "darc"), default="paper")
    f = sub.add_parser("floor", help="the workspace floor of the tracking term")
    f.add_argument("--seed", type=int, default=1)
    a = sub.add_parser("ablation", help="each remedy, seeds 0..N-1")
    a.add_argument("--seeds", type=int, default=8)
    a.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    if args.what == "trace":
        out = trace(args.seed, variant=args.variant)
    elif args.what == "floor":
        out = [floor(sc, args.seed) for sc in "AB"]
    else:
        out = ablation(args.seeds, args.workers)
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
