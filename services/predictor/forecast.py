"""One forecasting interface over four backends.

``Predictor.forecast(history, t=None) -> Forecast(poses, source, warm)``

* ``history`` : (n, 6) observed human poses r(0..t) (or at least the most recent ones), oldest
  first; the last row is the current observation r(t).
* ``t`` : the time index of the last row. Only :class:`NominalPredictor` needs it; when omitted it
  is taken as ``n - 1`` (history given since k = 0). The other backends accept and ignore it, so a
  planner calls every backend the same way: ``forecast(history, t)``.
* ``poses`` : (horizon, 6) absolute predicted poses r(t+1..t+horizon) (horizon 6 for all backends
  but the nominal, whose horizon is configurable, e.g. H = 8 for the N experiments). The planner's
  reference window is ``[history[-1], *poses[:H]]``.

Backends: :class:`LSTMPredictor` (Appendix A, numpy forward pass of the shipped weights; needs 10
past poses, otherwise it falls back to hold and says so with ``warm=False``),
:class:`NominalPredictor` (the known path, anchored at the observation exactly as
:func:`services.simulator.episode.reference_window` does), and the baselines
:class:`ConstantVelocityPredictor` (from the last two poses) and :class:`HoldPredictor`.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from services.domain.errors import DarcValueError, check_array
from services.predictor.lstm import N_FUTURE, N_PAST, NPOSE, NumpyLSTM, from_relative, load_model, numpy_weights, to_relative, wrap

DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[2] / "models" / "lstm"


class Forecast(NamedTuple):
    """poses : (horizon, 6) predicted r(t+1..t+horizon). source : which backend produced it (and
    any fallback). warm : whether the backend had all the history it needs."""

    poses: np.ndarray
    source: str
    warm: bool


def check_history(history, min_len: int = 1) -> np.ndarray:
    h = check_array("history", history, (None, NPOSE))
    if len(h) < min_len:
        raise DarcValueError(f"history: expected at least {min_len} pose(s) but found {len(h)}")
    return h


def _hold(h: np.ndarray, horizon: int) -> np.ndarray:
    return np.tile(h[-1], (horizon, 1))


class Predictor:
    """Base class: subclasses implement :meth:`_forecast` on a validated history."""

    name = "predictor"
    horizon = N_FUTURE

    def forecast(self, history, t: int | None = None) -> Forecast:
        h = check_history(history)
        if t is not None and (not isinstance(t, (int, np.integer)) or t < 0):
            raise DarcValueError(f"t: expected an integer >= 0 but found {t!r}")
        return self._forecast(h, t)

    def _forecast(self, h: np.ndarray, t: int | None) -> Forecast:  # pragma: no cover
        raise NotImplementedError


class HoldPredictor(Predictor):
    """The last observed pose, held for every step."""

    name = "hold"

    def _forecast(self, h, t):
        return Forecast(_hold(h, self.horizon), self.name, True)


class ConstantVelocityPredictor(Predictor):
    """r(t+j) = r(t) + j (r(t) - r(t-1)), angle differences wrapped; hold with one pose."""

    name = "constant_velocity"

    def _forecast(self, h, t):
        if len(h) < 2:
            return Forecast(_hold(h, self.horizon), f"{self.name} (fallback: hold, 1 of 2 poses)", False)
        v = h[-1] - h[-2]
        v[3:] = wrap(v[3:])
        j = np.arange(1, self.horizon + 1)[:, None]
        out = h[-1] + j * v
        out[:, 3:] = wrap(out[:, 3:])
        return Forecast(out, self.name, True)


class LSTMPredictor(Predictor):
    """Appendix A's LSTM from ``model_dir`` (``lstm.pt`` + ``card.json``). ``engine``: 'numpy'
    (default, fast at batch 1) or 'torch'. Fewer than 10 past poses: hold, ``warm=False``."""

    name = "lstm"

    def __init__(self, model_dir: str | Path = DEFAULT_MODEL_DIR, engine: str = "numpy"):
        if engine not in ("numpy", "torch"):
            raise DarcValueError(f"engine: expected 'numpy' or 'torch' but found {engine!r}")
        self.model, self.norm, self.card = load_model(model_dir)
        self.engine = engine
        self._np = NumpyLSTM(numpy_weights(self.model))

    def predict_windows(self, past: np.ndarray) -> np.ndarray:
        """Batch forecast (torch): past (N, 10, 6) absolute -> (N, 6, 6) absolute."""
        import torch

        rel = to_relative(np.asarray(past, dtype=float))
        with torch.no_grad():
            y = self.model(torch.tensor(self.norm.encode(rel), dtype=torch.float32)).double().numpy()
        return from_relative(past[:, -1], self.norm.decode(y))

    def _forecast(self, h, t):
        if len(h) < N_PAST:
            return Forecast(_hold(h, self.horizon), f"{self.name} (fallback: hold, {len(h)} of {N_PAST} poses)", False)
        past = h[-N_PAST:]
        x = self.norm.encode(to_relative(past))
        if self.engine == "numpy":
            y = self._np(x)
        else:
            import torch

            with torch.no_grad():
                y = self.model(torch.tensor(x[None], dtype=torch.float32))[0].double().numpy()
        return Forecast(from_relative(past[-1], self.norm.decode(y)), self.name, True)


class NominalPredictor(Predictor):
    """The known path (paper's N experiments). ``path`` : (T, 6) nominal r~(k).

    ``anchored=True`` (default): r(t) + r~(t+j) - r~(t), j = 1..horizon, i.e. the known path's
    motion from the current observation, identical to ``reference_window(path, r(t), t, horizon)[1:]``
    (the realised pose differs from r~(t) by the accumulated disturbance, so the unanchored path
    would lie far off). ``anchored=False``: r~(t+1..t+horizon) as given. Past the end the last
    pose is held.

    ``drift`` : optional (3,) mean disturbance alpha; when given, ``j D alpha`` is added, which
    turns the anchored forecast into the conditional mean E[r(t+j) | r(t)] of eq. (1) (used as the
    known-path reference in the evaluation). Leave it None when the consumer (the planner, with
    human uncertainty on) adds alpha itself, as in the paper's N experiments."""

    name = "nominal"

    def __init__(self, path, horizon: int = N_FUTURE, anchored: bool = True, drift=None):
        self.path = check_array("path", path, (None, NPOSE))
        self.drift = None if drift is None else check_array("drift", drift, (3,))
        if self.drift is not None and not anchored:
            raise DarcValueError("drift: expected None for an unanchored nominal but found a value")
        if len(self.path) < 1:
            raise DarcValueError("path: expected at least 1 pose but found 0")
        if not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise DarcValueError(f"horizon: expected an integer >= 1 but found {horizon!r}")
        self.horizon = int(horizon)
        self.anchored = anchored

    def _forecast(self, h, t):
        t = len(h) - 1 if t is None else int(t)
        if t >= len(self.path):
            raise DarcValueError(f"t: expected < {len(self.path)} (the path's length) but found {t}")
        idx = np.minimum(np.arange(t + 1, t + 1 + self.horizon), len(self.path) - 1)
        out = self.path[idx].copy() if not self.anchored else self.path[idx] - self.path[t] + h[-1]
        if self.drift is not None:
            out[:, :3] += (idx - t)[:, None] * self.drift
        if self.anchored:  # unanchored: the path's own values, untouched
            out[:, 3:] = wrap(out[:, 3:])
        tags = [s for s, on in (("unanchored", not self.anchored), ("+ drift", self.drift is not None)) if on]
        return Forecast(out, self.name + (f" ({', '.join(tags)})" if tags else ""), True)


BACKENDS = ("lstm", "nominal", "constant_velocity", "hold")


def make_predictor(backend: str, nominal=None, model_dir: str | Path = DEFAULT_MODEL_DIR, **kw) -> Predictor:
    """Construct a backend by name; ``nominal`` (T, 6) is needed for 'nominal'."""
    if backend == "lstm":
        return LSTMPredictor(model_dir, **kw)
    if backend == "nominal":
        if nominal is None:
            raise DarcValueError("nominal: expected a (T, 6) path for the 'nominal' backend but found None")
        return NominalPredictor(nominal, **kw)
    if backend == "constant_velocity":
        return ConstantVelocityPredictor()
    if backend == "hold":
        return HoldPredictor()
    raise DarcValueError(f"backend: expected one of {BACKENDS} but found {backend!r}")
