"""Train the CVAE and ship it: ``darc train cvae --samples N --epochs E
--seed S --out models/cvae``. Writes ``cvae.pt`` and ``card.json`` (checkpointed each epoch)."""

from __future__ import annotations

import argparse
import platform
import time

import torch

from services.runtime.config import command_line
from services.sampler.cvae import CVAE, save_model, train
from services.sampler.dataset import make_dataset


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--samples", type=int, default=200_000)
    p.add_argument("--epochs", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--perturb", type=float, default=0.1, help="std (rad) of theta - theta0")
    p.add_argument("--lambda-kl", type=float, default=1e-3)
    p.add_argument("--lambda-pose", type=float, default=1.0)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--encoder-input", choices=("delta", "absolute"), default="delta",
                    help="theta given to the encoder relative to theta0 (default) or absolute")
    p.add_argument("--time-budget", type=float, default=None, help="stop after the epoch exceeding this many s")
    p.add_argument("--out", default="models/cvae")
    p.add_argument("--no-progress", action="store_true")


def train_main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="darc train cvae", description=__doc__)
    add_args(ap)
    return run(ap.parse_args(argv))


def run(args: argparse.Namespace) -> dict:
    cmd = command_line("darc train cvae", args, add_args)
    torch.set_num_threads(1)
    t0 = time.time()
    data = make_dataset(args.samples, args.seed, args.perturb)
    t_data = time.time() - t0

    def card(model, history, done):
        last = history[-1] if history else {}
        return {
            "model": "CVAE (paper Sec. 4.2/5.1): enc 14-128-64-(mu,logvar 20); dec 34-64-128-8",
            "config": model.config(),
            "dataset": {"samples": args.samples, "seed": args.seed, "perturb_std_rad": args.perturb,
                        "val_frac": 0.05, "generation_s": round(t_data, 1),
                        "recipe": "theta0 uniform in limits, theta = clip(theta0 + N(0, perturb^2)), s = f(theta)"},
            "training": {"epochs_requested": args.epochs, "epochs_done": len(history), "finished": done,
                         "optimizer": "NAdam", "lr": args.lr, "batch": args.batch,
                         "lambda_kl": args.lambda_kl, "lambda_pose": args.lambda_pose,
                         "threads": 1, "wall_s": round(last.get("wall_s", 0.0), 1),
                         "torch": torch.__version__, "machine": platform.machine()},
            "final": {k: last.get(k) for k in ("train", "val", "val_recon", "val_kl", "val_pose")},
            "history": [{k: (round(v, 6) if isinstance(v, float) else v) for k, v in h.items()} for h in history],
            "notes": [
                "Architecture as paper Sec. 5.1; decoder output is residual theta_hat = theta0 + 0.1 * out.",
                "encoder_input='delta': the encoder's 8 joint inputs are (theta - theta0) / std(theta - theta0); "
                "with 'absolute' theta (literal reading) the latent collapsed in our runs (val loss stuck near "
                "0.27-0.29 after 19 epochs, samples theta0 +- 0.005 rad, no diversity).",
                "lambda_kl = 1e-3 keeps prior samples decodable with ~0.05 rad spread; lambda_pose = 1 weighs "
                "pose error (m, rad) like joint error (rad).",
                "Validation noise is fixed per epoch (seed + 1) so epoch losses are comparable.",
            ],
            "retrain": cmd,
        }

    def checkpoint(model, history):
        save_model(model, args.out, card(model, history, False))

    model, history = train(data, epochs=args.epochs, lambda_kl=args.lambda_kl, lambda_pose=args.lambda_pose,
                           lr=args.lr, batch=args.batch, seed=args.seed, model=CVAE(encoder_input=args.encoder_input),
                           progress=not args.no_progress, time_budget=args.time_budget, on_epoch=checkpoint)
    c = card(model, history, True)
    save_model(model, args.out, c)
    print(f"saved {args.out}/cvae.pt: epochs {len(history)}, train {c['final']['train']:.5g}, "
          f"val {c['final']['val']:.5g}, wall {c['training']['wall_s']} s")
    return c


if __name__ == "__main__":
    train_main()
