"""The forecasting LSTM of Appendix A, its data windows, training, and a numpy forward pass.

Model (exactly Appendix A): a single-layer LSTM with q = 128 hidden units over the 10 past poses
(6-D each), the last hidden state into a dense layer of 36 units, reshaped to 6 future poses (6, 6).
Loss: MSE over the 6 predicted steps (A4); Adam, lr 1e-3.

Frame (our choice, allowed by the paper's wording): the network sees every window *relative to
its last observed pose* r(k): inputs r(k-9..k) - r(k), targets r(k+1..k+6) - r(k) (angle
differences wrapped to (-pi, pi]). The relative values are min-max normalised per dimension to
[0, 1] (one min and max per pose dimension over inputs and targets of the training windows) and
the min/max are stored with the weights. Relative coordinates make the forecast invariant to where
the pair is on the floor, so the network can generalise from random training paths to A and B.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from services.domain.errors import DarcValueError, check_array

N_PAST = 10
N_FUTURE = 6
NPOSE = 6
HIDDEN = 128


def wrap(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


# ---------------------------------------------------------------------- normalisation
class MinMax:
    """Per-dimension min-max scaling to [0, 1]; ``lo``, ``hi`` : (6,). A dimension with a zero
    range is scaled by 1 (it maps to 0)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray):
        self.lo = check_array("lo", lo, (NPOSE,))
        self.hi = check_array("hi", hi, (NPOSE,))
        if np.any(self.hi < self.lo):
            raise DarcValueError(f"hi: expected >= lo but found hi - lo = {self.hi - self.lo}")
        self.scale = np.where(self.hi - self.lo > 1e-12, self.hi - self.lo, 1.0)

    @classmethod
    def fit(cls, *arrays: np.ndarray) -> "MinMax":
        flat = np.concatenate([a.reshape(-1, NPOSE) for a in arrays])
        return cls(flat.min(axis=0), flat.max(axis=0))

    def encode(self, x: np.ndarray) -> np.ndarray:
        return (x - self.lo) / self.scale

    def decode(self, y: np.ndarray) -> np.ndarray:
        return y * self.scale + self.lo

    def to_dict(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist()}


# ---------------------------------------------------------------------- windows
def to_relative(past: np.ndarray, future: np.ndarray | None = None):
    """Windows relative to their last past pose. past : (..., 10, 6), future : (..., 6, 6)."""
    last = past[..., -1:, :]
    rp = past - last
    rp[..., 3:] = wrap(rp[..., 3:])
    if future is None:
        return rp
    rf = future - last
    rf[..., 3:] = wrap(rf[..., 3:])
    return rp, rf


def from_relative(last: np.ndarray, rel_future: np.ndarray) -> np.ndarray:
    """Absolute future poses from the last pose (..., 6) and relative offsets (..., 6, 6)."""
    out = rel_future + last[..., None, :]
    out[..., 3:] = wrap(out[..., 3:])
    return out


def make_windows(paths: list[np.ndarray], stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """All overlapping (past 10, future 6) windows of every path: (N, 10, 6), (N, 6, 6)."""
    P, F = [], []
    L = N_PAST + N_FUTURE
    for p in paths:
        p = check_array("path", p, (None, NPOSE))
        if len(p) < L:
            continue
        w = np.lib.stride_tricks.sliding_window_view(p, L, axis=0)[::stride]  # (n, 6, L)
        w = np.transpose(w, (0, 2, 1))
        P.append(w[:, :N_PAST])
        F.append(w[:, N_PAST:])
    if not P:
        raise DarcValueError(f"paths: expected at least one path of >= {L} poses but found none")
    return np.concatenate(P), np.concatenate(F)


# ---------------------------------------------------------------------- model
class ForecastLSTM(nn.Module):
    """LSTM(6 -> q) over the window, last hidden state -> Linear(q, 36) -> (6, 6)."""

    def __init__(self, hidden: int = HIDDEN):
        super().__init__()
        self.hidden = hidden
        self.lstm = nn.LSTM(NPOSE, hidden, num_layers=1, batch_first=True)
        self.head = nn.Linear(hidden, N_FUTURE * NPOSE)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 10, 6) -> (B, 6, 6)
        _, (h, _) = self.lstm(x)
        return self.head(h[-1]).view(-1, N_FUTURE, NPOSE)


def numpy_weights(model: ForecastLSTM) -> dict[str, np.ndarray]:
    """The trained weights as float64 arrays for :func:`numpy_forward`."""
    sd = {k: v.detach().cpu().double().numpy() for k, v in model.state_dict().items()}
    return {"W_ih": sd["lstm.weight_ih_l0"], "W_hh": sd["lstm.weight_hh_l0"],
            "b": sd["lstm.bias_ih_l0"] + sd["lstm.bias_hh_l0"],
            "W_out": sd["head.weight"], "b_out": sd["head.bias"]}


class NumpyLSTM:
    """Forward pass of :class:`ForecastLSTM` in numpy for one window (torch's per-call overhead
    dominates at batch 1). Gate order i, f, g, o as in torch (paper's g1, g2, g4, g3). Uses
    sigma(x) = (1 + tanh(x / 2)) / 2 with the i, f, o rows pre-scaled by 1/2, so each step costs
    one mat-vec and one tanh over all four gates."""

    def __init__(self, w: dict[str, np.ndarray]):
        q = w["W_hh"].shape[1]
        self.q = q
        s = np.full(4 * q, 0.5)
        s[2 * q:3 * q] = 1.0  # the candidate g keeps tanh
        self.W_ih = np.ascontiguousarray((w["W_ih"] * s[:, None]).T)  # (6, 4q)
        self.W_hh = np.ascontiguousarray((w["W_hh"] * s[:, None]).T)  # (q, 4q)
        self.b = w["b"] * s
        self.W_out = np.ascontiguousarray(w["W_out"].T)  # (q, 36)
        self.b_out = w["b_out"]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """x : (10, 6) normalised window -> (6, 6) normalised forecast."""
        q = self.q
        xw = x @ self.W_ih + self.b  # (10, 4q)
        t = np.tanh(xw[0])
        g = 0.5 * t + 0.5
        c = g[:q] * t[2 * q:3 * q]  # c(-1) = 0
        h = g[3 * q:] * np.tanh(c)
        for k in range(1, len(x)):
            t = np.tanh(xw[k] + h @ self.W_hh)
            g = 0.5 * t + 0.5
            c = g[q:2 * q] * c + g[:q] * t[2 * q:3 * q]
            h = g[3 * q:] * np.tanh(c)
        return (h @ self.W_out + self.b_out).reshape(N_FUTURE, NPOSE)


# ---------------------------------------------------------------------- training
def train(train_paths: list[np.ndarray], val_paths: list[np.ndarray], epochs: int = 20, seed: int = 0,
          lr: float = 1e-3, batch: int = 256, hidden: int = HIDDEN, progress: bool = True,
          time_budget: float | None = None, on_epoch: Callable | None = None):
    """Train on windows of ``train_paths``; return (model, norm, history list of per-epoch dicts).

    The min-max normaliser is fitted on the training windows (relative frame)."""
    from tqdm import tqdm

    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 11])
    Xp, Yf = to_relative(*make_windows(train_paths))
    Vp, Vf = to_relative(*make_windows(val_paths))
    norm = MinMax.fit(Xp, Yf)
    X = torch.tensor(norm.encode(Xp), dtype=torch.float32)
    Y = torch.tensor(norm.encode(Yf), dtype=torch.float32)
    VX = torch.tensor(norm.encode(Vp), dtype=torch.float32)
    VY = torch.tensor(norm.encode(Vf), dtype=torch.float32)
    model = ForecastLSTM(hidden)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    loss_fn = nn.MSELoss()
    history = []
    t0 = time.time()
    n = len(X)
    nb = math.ceil(n / batch)
    for ep in range(1, epochs + 1):
        model.train()
        perm = torch.from_numpy(rng.permutation(n))
        tot = 0.0
        bar = tqdm(range(nb), desc=f"epoch {ep}/{epochs}", leave=False, disable=not progress)
        for b in bar:
            idx = perm[b * batch:(b + 1) * batch]
            opt.zero_grad()
            loss = loss_fn(model(X[idx]), Y[idx])
            loss.backward()
            opt.step()
            tot += loss.item() * len(idx)
            if b % 50 == 0:
                bar.set_postfix(loss=f"{loss.item():.2e}")
        bar.close()
        model.eval()
        with torch.no_grad():
            val = sum(loss_fn(model(VX[i:i + 4096]), VY[i:i + 4096]).item() * len(VX[i:i + 4096])
                      for i in range(0, len(VX), 4096)) / len(VX)
        rec = {"epoch": ep, "train": tot / n, "val": val, "wall_s": time.time() - t0}
        history.append(rec)
        if progress:
            tqdm.write(f"epoch {ep:3d}  train {rec['train']:.3e}  val {rec['val']:.3e}  {rec['wall_s']:.0f} s")
        if on_epoch is not None:
            on_epoch(model, norm, history)
        if time_budget is not None and rec["wall_s"] > time_budget:
            break
    return model, norm, history


# ---------------------------------------------------------------------- save / load
def save_model(model: ForecastLSTM, norm: MinMax, out_dir: str | Path, card: dict) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": model.state_dict(), "hidden": model.hidden, "norm": norm.to_dict(),
                "frame": "relative_to_last", "n_past": N_PAST, "n_future": N_FUTURE}, out / "lstm.pt")
    (out / "card.json").write_text(json.dumps(card, indent=2) + "\n")


def load_model(model_dir: str | Path) -> tuple[ForecastLSTM, MinMax, dict]:
    p = Path(model_dir) / "lstm.pt"
    if not p.is_file():
        raise DarcValueError(f"model_dir: expected {p} but found no such file")
    ck = torch.load(p, map_location="cpu", weights_only=True)
    model = ForecastLSTM(int(ck["hidden"]))
    model.load_state_dict(ck["state_dict"])
    model.eval()
    norm = MinMax(np.array(ck["norm"]["lo"]), np.array(ck["norm"]["hi"]))
    card_p = Path(model_dir) / "card.json"
    card = json.loads(card_p.read_text()) if card_p.is_file() else {}
    return model, norm, card
