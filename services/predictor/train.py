"""Train the forecasting LSTM and ship it:
``darc train lstm --paths N --epochs E --seed S --out models/lstm``.

Data: N random human paths (:func:`services.predictor.paths.training_paths`, 500 poses each,
eta uniform in [0, 0.8], A and B held out) split 90/10 into train/validation paths, cut into all
overlapping (10 past, 6 future) windows. Writes ``lstm.pt`` and ``card.json`` after every epoch.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from services.runtime.config import command_line
from services.predictor.lstm import HIDDEN, make_windows, save_model, train
from services.predictor.paths import DESIGN_WAYPOINTS, ETA_RANGE, HOLDOUT_MARGIN, training_paths


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--paths", type=int, default=400, help="random training paths (500 poses each)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--val-frac", type=float, default=0.1)
    p.add_argument("--time-budget", type=float, default=None, help="stop after the epoch exceeding this many s")
    p.add_argument("--out", default="models/lstm")
    p.add_argument("--no-progress", action="store_true")


def train_main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="darc train lstm", description=__doc__)
    add_args(ap)
    return run(ap.parse_args(argv))


def run(args: argparse.Namespace) -> dict:
    cmd = command_line("darc train lstm", args, add_args)
    torch.set_num_threads(1)
    t0 = time.time()
    paths, etas = training_paths(args.paths, args.seed)
    n_val = max(1, int(round(args.val_frac * args.paths)))
    tr, va = paths[n_val:], paths[:n_val]
    t_data = time.time() - t0
    n_tr, n_va = len(make_windows(tr)[0]), len(make_windows(va)[0])

    def card(norm, history, done):
        last = history[-1] if history else {}
        return {
            "model": f"LSTM (paper Appendix A): 1 layer, q = {HIDDEN}, 10 past poses -> last hidden -> dense 36 -> (6, 6)",
            "frame": "windows relative to the last observed pose (angles wrapped), then min-max to [0, 1] per dimension",
            "normalisation": norm.to_dict(),
            "dataset": {"paths": args.paths, "train_paths": len(tr), "val_paths": len(va),
                        "poses_per_path": DESIGN_WAYPOINTS, "train_windows": n_tr, "val_windows": n_va,
                        "seed": args.seed, "eta_range": list(ETA_RANGE), "holdout_margin_m": HOLDOUT_MARGIN,
                        "generation_s": round(t_data, 2),
                        "recipe": "services.predictor.paths.training_paths: random speed ramps, weaves, turns, "
                                  "height weaves, start near f(THETA_GIVEN); realised by eq. (1); A and B excluded"},
            "training": {"epochs_requested": args.epochs, "epochs_done": len(history), "finished": done,
                         "loss": "MSE over the 6 steps (A4), normalised units", "optimizer": "Adam",
                         "lr": args.lr, "batch": args.batch, "threads": 1,
                         "wall_s": round(last.get("wall_s", 0.0), 1),
                         "torch": torch.__version__, "machine": platform.machine()},
            "final": {"train": last.get("train"), "val": last.get("val")},
            "history": [{k: (round(v, 8) if isinstance(v, float) else v) for k, v in h.items()} for h in history],
            "retrain": cmd,
        }

    model, norm, history = train(tr, va, epochs=args.epochs, seed=args.seed, lr=args.lr, batch=args.batch,
                                 progress=not args.no_progress, time_budget=args.time_budget,
                                 on_epoch=lambda m, n, h: save_model(m, n, args.out, card(n, h, False)))
    c = card(norm, history, True)
    save_model(model, norm, args.out, c)
    return c


if __name__ == "__main__":  # pragma: no cover
    c = train_main()
    print(f"trained {c['training']['epochs_done']} epochs in {c['training']['wall_s']} s: "
          f"train {c['final']['train']:.3e}  val {c['final']['val']:.3e}")
