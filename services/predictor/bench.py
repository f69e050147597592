"""``bench_predictor``: latency of one forecast (10 past poses in, 6 out) per backend, one thread.

The LSTM backend runs the numpy forward pass of the shipped weights (``lstm``); ``lstm_torch``
times the same model through torch (``no_grad``, batch 1) for comparison. Times include input
validation, the relative frame, normalisation and decoding, i.e. a full ``forecast`` call.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from services.predictor.forecast import (DEFAULT_MODEL_DIR, ConstantVelocityPredictor, HoldPredictor,
                                         LSTMPredictor, NominalPredictor)
from services.predictor.paths import realised_scenario


def _time(fn, repeats: int, warmup: int = 50) -> np.ndarray:
    for _ in range(warmup):
        fn()
    ts = np.empty(repeats)
    for i in range(repeats):
        t = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - t
    return ts


def bench_predictor(repeats: int = 2000, model_dir: str | Path = DEFAULT_MODEL_DIR, torch_too: bool = True) -> dict:
    """Return ``{"results": [{"backend", "p50_ms", "p99_ms"}, ...], "repeats", "threads", "pinned_one_core"}``.

    Pins the process to one core while it runs (as the planner bench does) and restores it."""
    try:
        saved = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {sorted(saved)[0]})
        pinned = True
    except (AttributeError, OSError):
        saved, pinned = None, False
    try:
        return _bench(repeats, model_dir, torch_too, pinned)
    finally:
        if saved is not None:
            os.sched_setaffinity(0, saved)


def _bench(repeats, model_dir, torch_too, pinned) -> dict:
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    r = realised_scenario("A", 0.3, 0)
    t = 200
    hist = r[t - 9:t + 1]
    backends = {
        "lstm": (LSTMPredictor(model_dir), hist, None),
        "nominal": (NominalPredictor(r), r[:t + 1], t),
        "constant_velocity": (ConstantVelocityPredictor(), hist, None),
        "hold": (HoldPredictor(), hist, None),
    }
    if torch_too:
        backends["lstm_torch"] = (LSTMPredictor(model_dir, engine="torch"), hist, None)
    results = []
    for name, (pred, h, tt) in backends.items():
        ts = _time(lambda: pred.forecast(h, tt), repeats)
        results.append({"backend": name, "p50_ms": round(float(np.median(ts) * 1e3), 4),
                        "p99_ms": round(float(np.percentile(ts, 99) * 1e3), 4)})
    torch.set_num_threads(threads)
    return {"results": results, "repeats": repeats, "threads": 1, "pinned_one_core": pinned}


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(bench_predictor(), indent=1))
