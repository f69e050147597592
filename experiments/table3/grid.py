"""The Section 5.2 grid: which episodes Tables 3 and 4 run, as JSON specs (experiments.episodes).

Table 3: the 6 methods x {A_P, B_P, A_N, B_N} x Q in {1500 I6, 1100 I6} x eta in {0.3, 0.6}; P = LSTM
forecast with H = 4, N = the known nominal path with H = 8. Table 4: PO-HU at Q = 1500 I6,
eta = 0.3 over H in {1, 4, 6, 8}. Trial i uses seed i in every method (paired).

Every spec names the planner's variant: the paper-reproduction grid runs ``paper`` (Algorithm 1
as printed), the product's grid beside it ``darc`` (:data:`VARIANTS`).
"""

from __future__ import annotations

from experiments.paper_data import METHOD_ORDER, TRAJ_ORDER

#: Trajectory label -> (scenario, predictor, H).
TRAJS = {"A_P": ("A", "lstm", 4), "B_P": ("B", "lstm", 4), "A_N": ("A", "nominal", 8), "B_N": ("B", "nominal", 8)}
QS = (1500.0, 1100.0)
ETAS = (0.3, 0.6)
T4_HORIZONS = (1, 4, 6, 8)
T5_HORIZONS = (4, 8, 12, 16, 20, 24)
T5_METHODS = ("PO-HU", "NPO-HU", "PO-NHU")
PARTS = ("table3", "table4", "table5", "figures")
GENERATORS = ("cvae", "cvae-raw", "nullspace")
VARIANTS = ("paper", "darc")
"""The planner variants a grid may run (services/planner/core.py VARIANTS); 'paper' first: the
reproduction, Table 4 and the figures are the paper variant's."""


def table3_specs(trials: int, steps: int, methods=METHOD_ORDER, trajs=TRAJ_ORDER, qs=QS, etas=ETAS,
                 generator: str = "cvae", variant: str = "paper") -> list[dict]:
    """Episode specs of Table 3 for one planner variant, ordered traj > Q > eta > method > seed
    (seeds 0 .. trials - 1)."""
    from experiments.episodes import make_spec  # imports the planner: not needed to build the CLI

    out = []
    for tr in trajs:
        sc, pred, H = TRAJS[tr]
        for q in qs:
            for eta in etas:
                for m in methods:
                    for seed in range(trials):
                        out.append(make_spec(sc, pred, m, H, q, eta, seed, steps, generator, variant=variant))
    return out


def table4_specs(trials: int, steps: int, trajs=TRAJ_ORDER, horizons=T4_HORIZONS, generator: str = "cvae") -> list[dict]:
    """Episode specs of Table 4: PO-HU, Q = 1500 I6, eta = 0.3, ordered traj > H > seed."""
    from experiments.episodes import make_spec

    out = []
    for tr in trajs:
        sc, pred, _ = TRAJS[tr]
        for H in horizons:
            for seed in range(trials):
                out.append(make_spec(sc, pred, "PO-HU", H, 1500.0, 0.3, seed, steps, generator))
    return out


def traj_of(spec: dict) -> str:
    """Trajectory label of a spec: ``'A_N'``, ``'B_P'``, ..."""
    return f"{spec['scenario']}_{'N' if spec['predictor'] == 'nominal' else 'P'}"


def cell_key(spec: dict) -> str:
    """Table 3 cell of a spec: ``'<traj>|<q>|<eta>'``, e.g. ``'A_N|1500|0.3'``."""
    return f"{traj_of(spec)}|{spec['q']:g}|{spec['eta']:g}"
