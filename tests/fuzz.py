"""Malformed-message generators for the fuzzing tests: every output violates the contract."""

from __future__ import annotations

import json

import msgpack
import numpy as np

from proto.golden import GOLDEN_DIR
from proto.schema import SCHEMAS


def golden(kind: str) -> dict:
    return json.loads((GOLDEN_DIR / f"{kind}.json").read_text())


def malformed(kind: str, rng: np.random.Generator) -> tuple[str, bytes]:
    """(what, payload) — one invalid message for a key that expects ``kind``."""
    base = golden(kind)
    fields = [f for f in SCHEMAS[kind]]
    arrays = [f for f in fields if f.dtype == "f64" and f.shape and f.name in base]
    scalars = [f for f in fields if f.dtype == "f64" and not f.shape and f.name in base]
    required = [f for f in fields if f.required]
    m = dict(base)
    what = ["bytes", "truncated", "version", "missing", "extra", "shape", "nan", "huge", "type", "kind"][rng.integers(10)]
    if what == "bytes":
        raw = rng.bytes(int(rng.integers(0, 300)))
        return what, raw  # an empty payload or an empty map is invalid too (no v, no kind)
    if what == "truncated":
        raw = msgpack.packb(base)
        return what, raw[: int(rng.integers(0, len(raw)))]
    if what == "version":
        m["v"] = [0, 2, "1", None, 1.0, True, -1][rng.integers(7)]
    elif what == "missing" and required:
        m.pop(required[rng.integers(len(required))].name)
    elif what == "extra":
        m["unexpected_" + str(rng.integers(1000))] = 1
    elif what == "shape" and arrays:
        f = arrays[rng.integers(len(arrays))]
        a = np.asarray(base[f.name], dtype=float)
        m[f.name] = (np.zeros(a.shape[:-1] + (a.shape[-1] + 1,)) if rng.random() < 0.5 else a.ravel()[:-1]).tolist() \
            if a.ndim else [1.0, 2.0]
        if a.ndim == 1 and isinstance(f.shape[0], str):  # a free dimension: break the row width instead
            m[f.name] = [[0.0, 1.0]]
    elif what == "nan" and (arrays or scalars):
        f = (arrays + scalars)[rng.integers(len(arrays) + len(scalars))]
        bad = [float("nan"), float("inf"), -float("inf")][rng.integers(3)]
        if f.shape:
            a = np.asarray(base[f.name], dtype=float).copy()
            a.flat[rng.integers(a.size)] = bad
            m[f.name] = a.tolist()
        else:
            m[f.name] = bad
    elif what == "huge" and arrays:
        f = arrays[rng.integers(len(arrays))]
        m[f.name] = [0.0] * 5000
    elif what == "type":
        f = fields[rng.integers(len(fields))]
        m[f.name] = {"f64": "text", "i64": 1.5, "bool": "yes", "str": 12, "map": [1, 2]}[f.dtype] if f.shape == () \
            else "not an array"
    else:
        other = [k for k in SCHEMAS if k not in (kind, "error")]
        m["kind"] = other[rng.integers(len(other))]
    if m == base:  # a mutation that did not apply (e.g. no arrays): fall back to a wrong version
        m["v"] = 99
    return what, msgpack.packb(m)
