"""Conditional VAE of the paper's Section 4.2 / 5.1 and its training loop (Algorithm 2).

Architecture (Section 5.1, latent l = 20):

* encoder ``[theta, s]`` (14) -> Linear 128 -> ReLU -> Linear 64 -> ReLU -> heads
  ``mu``, ``logvar`` = Linear(64, 20) each;
* decoder ``[xi, s, theta0]`` (34) -> Linear 64 -> ReLU -> Linear 128 -> ReLU -> Linear 8.

Choices of ours (documented in the model card):

* inputs are standardised with dataset statistics stored with the weights;
* the decoder output is a *residual*: ``theta_hat = theta0 + delta_scale * out`` (the training
  targets are ``theta0`` plus a small perturbation, DESIGN decision 7), which makes the
  network learn the correction only; ``residual=False`` gives the plain ``theta_hat = out``
  (de-standardised);
* encoder input: the 14 numbers ``[theta, s]`` with theta expressed relative to the condition,
  ``(theta - theta0) / std(theta - theta0)`` (``encoder_input='delta'``, default). With the
  literal absolute theta (``encoder_input='absolute'``) the encoder cannot see theta0, so it
  can only help the decoder by passing theta through at ~0.01 rad precision, which the prior
  cannot reproduce at sampling time; in practice the latent collapses and the samples are
  theta0 +- 0.005 rad (no diversity; measured, see models/cvae/card.json "notes");
* loss, eq. (18): batch mean of ``|theta_hat - theta|^2 + lambda_KL KL + lambda_pose
  |f(theta_hat) - s|^2`` with ``f`` the torch FK and orientation differences wrapped;
  defaults ``lambda_KL = 1e-3`` (a light KL keeps the prior samples decodable without
  collapsing diversity), ``lambda_pose = 1.0`` (pose error in m / rad weighs like joint error
  in rad);
* NAdam, batch 64, lr 1e-4 as in the paper.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.domain.robot import NPOSE, NTHETA, FetchModel
from services.sampler.torch_fk import TorchFK, pose_residual

LATENT = 20


class CVAE(nn.Module):
    """The CVAE; buffers hold the normalisation statistics so one state_dict is the model."""

    def __init__(self, latent: int = LATENT, residual: bool = True, delta_scale: float = 0.1,
                 encoder_input: str = "delta"):
        super().__init__()
        if encoder_input not in ("delta", "absolute"):
            raise ValueError(f"encoder_input: expected 'delta' or 'absolute' but found {encoder_input!r}")
        self.encoder_input = encoder_input
        self.latent = latent
        self.residual = residual
        self.delta_scale = delta_scale
        self.encoder = nn.Sequential(nn.Linear(NTHETA + NPOSE, 128), nn.ReLU(), nn.Linear(128, 64), nn.ReLU())
        self.mu_head = nn.Linear(64, latent)
        self.logvar_head = nn.Linear(64, latent)
        self.decoder = nn.Sequential(
            nn.Linear(latent + NPOSE + NTHETA, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(), nn.Linear(128, NTHETA)
        )
        self.register_buffer("theta_mean", torch.zeros(NTHETA))
        self.register_buffer("theta_std", torch.ones(NTHETA))
        self.register_buffer("s_mean", torch.zeros(NPOSE))
        self.register_buffer("s_std", torch.ones(NPOSE))
        self.register_buffer("dtheta_std", torch.ones(NTHETA))

    def set_normalisation(self, theta: np.ndarray, s: np.ndarray, theta0: np.ndarray | None = None) -> None:
        if theta0 is not None:
            self.dtheta_std.copy_(torch.as_tensor((theta - theta0).std(0) + 1e-6))
        self.theta_mean.copy_(torch.as_tensor(theta.mean(0)))
        self.theta_std.copy_(torch.as_tensor(theta.std(0) + 1e-6))
        self.s_mean.copy_(torch.as_tensor(s.mean(0)))
        self.s_std.copy_(torch.as_tensor(s.std(0) + 1e-6))

    def _nt(self, th):
        return (th - self.theta_mean) / self.theta_std

    def _ns(self, s):
        return (s - self.s_mean) / self.s_std

    def encode(self, theta, s, theta0=None):
        """``(mu, logvar)``; with ``encoder_input='delta'`` theta enters as
        ``(theta - theta0) / dtheta_std`` (theta0 required)."""
        if self.encoder_input == "delta":
            if theta0 is None:
                raise ValueError("theta0: expected a tensor for encoder_input='delta' but found None")
            th = (theta - theta0) / self.dtheta_std
        else:
            th = self._nt(theta)
        h = self.encoder(torch.cat([th, self._ns(s)], dim=1))
        return self.mu_head(h), self.logvar_head(h)

    def decode(self, xi, s, theta0):
        out = self.decoder(torch.cat([xi, self._ns(s), self._nt(theta0)], dim=1))
        if self.residual:
            return theta0 + self.delta_scale * out
        return self.theta_mean + self.theta_std * out

    def forward(self, theta, s, theta0):
        mu, logvar = self.encode(theta, s, theta0)
        xi = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        return self.decode(xi, s, theta0), mu, logvar

    def config(self) -> dict:
        return {"latent": self.latent, "residual": self.residual, "delta_scale": self.delta_scale,
                "encoder_input": self.encoder_input}


def cvae_loss(model: CVAE, fk: TorchFK, theta0, theta, s, lambda_kl: float, lambda_pose: float):
    """Eq. (18); returns (total, recon, kl, pose) batch means."""
    theta_hat, mu, logvar = model(theta, s, theta0)
    recon = ((theta_hat - theta) ** 2).sum(1).mean()
    kl = (-0.5 * (1.0 + logvar - mu**2 - logvar.exp()).sum(1)).mean()
    pose = (pose_residual(fk(theta_hat), s) ** 2).sum(1).mean()
    return recon + lambda_kl * kl + lambda_pose * pose, recon, kl, pose


def train(
    data: dict,
    epochs: int = 50,
    lambda_kl: float = 1e-3,
    lambda_pose: float = 1.0,
    lr: float = 1e-4,
    batch: int = 64,
    val_frac: float = 0.05,
    seed: int = 0,
    model: CVAE | None = None,
    fetch_model: FetchModel | None = None,
    progress: bool = True,
    threads: int = 1,
    time_budget: float | None = None,
    on_epoch=None,
) -> tuple[CVAE, list[dict]]:
    """Train on triples from :func:`services.sampler.dataset.make_dataset`.

    Returns the model (eval mode) and the history: one dict per epoch with the mean
    ``train`` / ``val`` total loss and the val ``recon``, ``kl``, ``pose`` terms.
    ``time_budget`` (s) stops after the epoch that exceeds it. ``on_epoch(model, history)``
    is called after each epoch (e.g. to checkpoint).
    """
    from tqdm import tqdm

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    th0 = torch.as_tensor(data["theta0"], dtype=torch.float32)
    th = torch.as_tensor(data["theta"], dtype=torch.float32)
    s = torch.as_tensor(data["s"], dtype=torch.float32)
    n = len(th)
    gen = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=gen)
    n_val = max(1, int(round(val_frac * n))) if n > 1 else 0
    val_idx, tr_idx = perm[:n_val], perm[n_val:]
    model = model or CVAE()
    tr = tr_idx.numpy()
    model.set_normalisation(data["theta"][tr], data["s"][tr], data["theta0"][tr])
    fk = TorchFK(fetch_model).float()
    opt = torch.optim.NAdam(model.parameters(), lr=lr)
    history: list[dict] = []
    t_start = time.time()
    bar = tqdm(range(epochs), desc="cvae", disable=not progress)
    for ep in bar:
        model.train()
        order = tr_idx[torch.randperm(len(tr_idx), generator=gen)]
        tot, nb = 0.0, 0
        for b in range(0, len(order), batch):
            idx = order[b:b + batch]
            loss, *_ = cvae_loss(model, fk, th0[idx], th[idx], s[idx], lambda_kl, lambda_pose)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
            nb += len(idx)
        model.eval()
        with torch.no_grad(), torch.random.fork_rng():
            torch.manual_seed(seed + 1)  # same validation noise every epoch: comparable losses
            vl = [0.0, 0.0, 0.0, 0.0]
            for b in range(0, n_val, 4096):
                idx = val_idx[b:b + 4096]
                terms = cvae_loss(model, fk, th0[idx], th[idx], s[idx], lambda_kl, lambda_pose)
                for i, t in enumerate(terms):
                    vl[i] += float(t) * len(idx)
            vl = [v / max(n_val, 1) for v in vl]
        rec = {"epoch": ep + 1, "train": tot / max(nb, 1), "val": vl[0], "val_recon": vl[1],
               "val_kl": vl[2], "val_pose": vl[3], "wall_s": time.time() - t_start}
        history.append(rec)
        bar.set_postfix(train=f"{rec['train']:.4g}", val=f"{rec['val']:.4g}")
        if on_epoch is not None:
            on_epoch(model, history)
        if time_budget is not None and rec["wall_s"] > time_budget:
            break
    model.eval()
    return model, history


def save_model(model: CVAE, out_dir: str | Path, card: dict) -> Path:
    """Write ``cvae.pt`` (state_dict + config) and ``card.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"config": model.config(), "state_dict": model.state_dict()}, out / "cvae.pt")
    (out / "card.json").write_text(json.dumps(card, indent=2) + "\n")
    return out / "cvae.pt"


def load_model(path: str | Path) -> CVAE:
    """Load a model saved by :func:`save_model` (a ``cvae.pt`` file or its directory)."""
    path = Path(path)
    if path.is_dir():
        path = path / "cvae.pt"
    if not path.is_file():
        raise FileNotFoundError(f"CVAE weights not found: {path}")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    cfg = dict(blob["config"])
    cfg.setdefault("encoder_input", "absolute")  # files written before the option existed
    state = dict(blob["state_dict"])
    state.setdefault("dtheta_std", torch.ones(NTHETA))
    model = CVAE(**cfg)
    model.load_state_dict(state)
    model.eval()
    return model
