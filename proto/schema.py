"""DARC wire contract: message schemas (field, dtype, shape, unit) and their validation.

Every message is a map with ``"v"`` (schema version, int) and ``"kind"`` (str) plus the fields
of its kind below. Arrays travel as (nested) lists of numbers, row-major. Shapes use integers
or symbols (``"N"``, ``"H"``, ``"H1"``, ``"K"``): a symbol takes the size of its first use and
every later use in the same message must match; ``"H1"`` must equal H + 1 when both appear.

This module has no Zenoh import; ``proto.codec`` turns validated dicts into bytes and back.
Validation errors are :class:`ProtoError` (a ``ValueError``) with a ``reason`` code for the
services' rejection counters and a message naming the field, expected vs found.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

SCHEMA_VERSION = 1

MAX_ROWS = 1024
"""Largest leading dimension accepted for any array (candidates, windows)."""
MAX_STR = 256


class ProtoError(ValueError):
    """A message that does not follow the contract. ``reason`` is a short code."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Field:
    """One field: ``dtype`` in f64, i64, bool, str, map (str -> f64); ``shape`` for f64 arrays
    (empty tuple for a scalar); ``required`` or, when omitted, the receiver's default."""

    name: str
    dtype: str
    shape: tuple = ()
    unit: str = ""
    required: bool = True
    doc: str = ""
    choices: tuple = ()


def F(name, dtype, shape=(), unit="", required=True, doc="", choices=()):
    return Field(name, dtype, tuple(shape), unit, required, doc, tuple(choices))


METHOD_NAMES = ("PO-HU", "PO-HU-1", "pPO-HU", "NPO-HU", "PO-NHU", "NPO-NHU")
VARIANT_NAMES = ("darc", "paper")
"""The planner's variants (services/planner/core.py VARIANTS): darc, the default, and paper."""
DRIFT_NAMES = ("add", "mean")
"""How a reference holds the human's mean drift (PlannerConfig.drift): add, none of it; mean, all of it."""
FORECAST_SOURCES = ("lstm", "nominal", "constant_velocity", "hold")

SCHEMAS: dict[str, tuple[Field, ...]] = {
    "robot_state": (
        F("step", "i64", doc="control step k"),
        F("t", "f64", unit="s", doc="time of the state"),
        F("base", "f64", (3,), "m, m, rad", doc="base pose [x, y, phi] in the inertial frame"),
        F("arm", "f64", (7,), "rad", doc="arm joints q2..q8"),
        F("torso", "f64", unit="m", doc="torso lift height"),
        F("ee", "f64", (6,), "m, rad", doc="end-effector pose [x, y, z, roll, pitch, yaw], inertial"),
        F("saturated", "bool", required=False, doc="the last command was clipped to the limits"),
        F("cost", "f64", (3,), required=False,
          doc="tracking, control and pose terms of eq. (20) of the step that led to this state "
              "(simulator only; absent at step 0 and from a real robot's bridge)"),
    ),
    "human_pose": (
        F("step", "i64"),
        F("t", "f64", unit="s"),
        F("pose", "f64", (6,), "m, rad", doc="observed handle pose r(k), inertial"),
    ),
    "forecast": (
        F("step", "i64", doc="step of the last observed pose"),
        F("t", "f64", unit="s"),
        F("observed", "f64", (6,), "m, rad", doc="r(k), the last observed pose the forecast starts from"),
        F("poses", "f64", ("F", 6), "m, rad", doc="r(k+1..k+F): F = 6 for the LSTM, the nominal backend may send more"),
        F("source", "str", choices=FORECAST_SOURCES),
        F("warm", "bool", doc="false while fewer than 10 past poses were seen (hold fallback)"),
    ),
    "candidate_request": (
        F("id", "str", doc="request id, echoed in the reply"),
        F("theta0", "f64", (8,), "rad", doc="current configuration [phi, q2..q8]"),
        F("k", "i64", required=False, doc="candidates wanted (default 20)"),
        F("n_samples", "i64", required=False, doc="CVAE draws before filtering (default 100)"),
        F("refine", "bool", required=False, doc="refine onto the exact pose"),
        F("seed", "i64", required=False),
    ),
    "candidate_reply": (
        F("id", "str"),
        F("theta", "f64", ("K", 8), "rad"),
        F("pose_error", "f64", ("K",), "m or rad", doc="max-abs pose error of each candidate"),
        F("fallback", "bool", doc="no candidate survived: theta holds theta0 alone"),
        F("note", "str", required=False),
        F("timings", "map", required=False, unit="ms"),
    ),
    "plan_request": (
        F("id", "str", required=False),
        F("theta0", "f64", (8,), "rad"),
        F("base", "f64", (3,), "m, m, rad"),
        F("reference", "f64", ("H1", 6), "m, rad", required=False,
          doc="r(0) observed then r~(1..H); omitted: the planner's latest forecast"),
        F("H", "i64", required=False),
        F("method", "str", required=False, choices=METHOD_NAMES),
        F("variant", "str", required=False, choices=VARIANT_NAMES,
          doc="omitted: the planner's configured variant"),
        F("drift", "str", required=False, choices=DRIFT_NAMES,
          doc="what the reference holds of the human's mean drift D alpha: add (none: a nominal path, the "
              "planner adds it), mean (all of it: a forecast); omitted: the planner's configured drift"),
        F("alpha", "f64", (3,), "m/step", required=False),
        F("Sigma", "f64", (3, 3), "m^2", required=False),
        F("Q", "f64", (6, 6), required=False),
        F("R", "f64", (9, 9), required=False),
        F("kappa", "f64", required=False),
        F("w_theta", "f64", required=False),
        F("candidates", "f64", ("N", 8), "rad", required=False, doc="explicit candidate set"),
        F("detail", "bool", required=False,
          doc="true: the reply also carries degraded, note and candidates (omitted or false: the reply of "
              "schema 1 as first published)"),
    ),
    "plan_reply": (
        F("id", "str", required=False),
        F("u", "f64", (9,), "m/s, rad/s", doc="command u*(0) + [0, u_bar]"),
        F("u_seq", "f64", ("H", 9), "m/s, rad/s", doc="u*(0:H-1) of the chosen candidate"),
        F("theta_bar", "f64", (8,), "rad"),
        F("J_star", "f64", ("N",), doc="expected cost of every candidate"),
        F("index", "i64", doc="argmin"),
        F("method", "str", choices=METHOD_NAMES),
        F("exceeds_limits", "bool"),
        F("timings", "map", unit="ms"),
        F("degraded", "bool", required=False,
          doc="detail only: the planner wanted candidates from the sampler and planned on theta0 alone"),
        F("note", "str", required=False, doc="detail only: why it is degraded ('' when it is not)"),
        F("candidates", "f64", ("N", 8), "rad", required=False,
          doc="detail only: the candidate set evaluated, row i scored by J_star[i]"),
    ),
    "command": (
        F("step", "i64", doc="step of the state this command answers"),
        F("t", "f64", unit="s"),
        F("u", "f64", (9,), "m/s, rad/s", doc="[v, phi_dot, q2_dot..q8_dot]"),
        F("theta_bar", "f64", (8,), "rad"),
        F("J_star", "f64", doc="expected cost of the chosen candidate"),
        F("method", "str", choices=METHOD_NAMES),
        F("degraded", "bool", required=False, doc="running without a sampler or predictor"),
        F("candidates", "f64", ("N", 8), "rad", required=False, doc="the evaluated candidate set (for viewers)"),
        F("J_candidates", "f64", ("N",), required=False, doc="J* of every candidate"),
        F("u_seq", "f64", ("H", 9), "m/s, rad/s", required=False,
          doc="u*(0:H-1) of the chosen candidate, as plan_reply (with candidates, for viewers)"),
        F("note", "str", required=False),
        F("timings", "map", required=False, unit="ms"),
    ),
    "health": (
        F("service", "str"),
        F("version", "str"),
        F("uptime_s", "f64", unit="s"),
        F("msgs_in", "i64"),
        F("msgs_out", "i64"),
        F("rejected", "i64"),
        F("rejected_by_reason", "map", required=False),
        F("last_error", "str", required=False),
        F("state", "str", choices=("ok", "degraded")),
        F("counters", "map", required=False, doc="service-specific counters (simulator: contacts_self, contacts_ground, ...)"),
        F("scheduling", "str", required=False,
          doc="what --rt-priority/--nice/--cpus obtained, e.g. 'fifo 50, nice 0, cpus 1' (refusals in brackets)"),
    ),
    "episode": (
        F("scenario", "str"),
        F("seed", "i64"),
        F("steps", "i64", doc="control steps run"),
        F("total_cost", "f64", doc="C_total of eq. (20)"),
        F("tracking_error", "f64", unit="m", doc="mean |p_ee - p_human| over steps 1..T"),
        F("saturated_steps", "i64", doc="commands clipped by the limits"),
        F("missed", "i64", doc="steps without a fresh command (realtime clock) or timed out (lockstep)"),
        F("degraded_steps", "i64", required=False, doc="steps whose command was marked degraded"),
        F("method", "str", required=False, doc="method of the last command"),
        F("latency_p50_ms", "f64", required=False, unit="ms", doc="state published -> command received"),
        F("latency_p99_ms", "f64", required=False, unit="ms"),
        F("done", "bool", doc="false for a progress report, true at the end"),
        F("contacts", "map", required=False,
          doc="physics plant: contacts counted (self, ground, self_periods, ground_periods, support_lost)"),
        F("late", "f64", ("L", 3), required=False,
          doc="realtime: the first 50 missed steps, one row each: [step, published (s, the simulator host's monotonic clock), state -> command latency (ms; -1: never answered)]"),
    ),
    "error": (
        F("error", "str", doc="what was wrong"),
        F("reason", "str", required=False),
        F("id", "str", required=False),
    ),
}


def _int(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ProtoError("type", f"{name}: expected an integer but found {type(v).__name__}")
    if not -(2**62) < int(v) < 2**62:
        found = v if abs(int(v)) < 10**30 else f"an integer of {len(str(abs(int(v))))} digits"
        raise ProtoError("range", f"{name}: expected a 63-bit integer (|x| < 2^62) but found {found}")
    return int(v)


def _float(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ProtoError("type", f"{name}: expected a number but found {type(v).__name__}")
    try:
        f = float(v)
    except OverflowError:  # an integer of hundreds of digits (JSON)
        raise ProtoError("range", f"{name}: expected a float 64 but found an integer of {len(str(v))} digits") from None
    if not math.isfinite(f):
        raise ProtoError("nonfinite", f"{name}: expected a finite number but found {f}")
    return f


def _array(name, v, shape, dims):
    if not isinstance(v, (list, tuple, np.ndarray)):
        raise ProtoError("type", f"{name}: expected an array of shape {_pretty(shape)} but found {type(v).__name__}")
    if isinstance(v, (list, tuple)) and len(v) > MAX_ROWS:
        raise ProtoError("too_large", f"{name}: expected at most {MAX_ROWS} rows but found {len(v)}")
    try:
        arr = np.asarray(v, dtype=np.float64)
    except OverflowError:  # an element is an integer beyond float 64 (JSON)
        raise ProtoError("range", f"{name}: expected float 64 values but found an integer beyond float 64") from None
    except (TypeError, ValueError):
        raise ProtoError("type", f"{name}: expected an array of numbers of shape {_pretty(shape)} (ragged or non-numeric)") from None
    if arr.dtype == object or arr.ndim != len(shape):
        raise ProtoError("shape", f"{name}: expected shape {_pretty(shape)} but found {arr.shape}")
    for axis, (want, got) in enumerate(zip(shape, arr.shape)):
        if isinstance(want, int):
            if want != got:
                raise ProtoError("shape", f"{name}: expected shape {_pretty(shape)} but found {arr.shape}")
        else:
            if got > MAX_ROWS:
                raise ProtoError("too_large", f"{name}: expected at most {MAX_ROWS} rows but found {got}")
            if want in dims and dims[want] != got:
                raise ProtoError("shape", f"{name}: expected {want} = {dims[want]} along axis {axis} but found {got}")
            dims[want] = got
    if not np.all(np.isfinite(arr)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ProtoError("nonfinite", f"{name}: expected finite values but found {arr[idx]} at index {idx}")
    return arr


def _pretty(shape):
    if not shape:
        return "()"
    return "(" + ", ".join(str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def validate(msg: Any, kind: str | None = None) -> dict:
    """Check a decoded message; return it with arrays as float64 numpy arrays.

    ``kind`` (optional) is the kind expected on this key. Unknown fields, missing required
    fields, wrong types, shapes or versions, non-finite numbers and oversized arrays raise
    :class:`ProtoError` naming the field.
    """
    if not isinstance(msg, dict):
        raise ProtoError("type", f"message: expected a map but found {type(msg).__name__}")
    v = msg.get("v")
    if isinstance(v, bool) or not isinstance(v, int) or v != SCHEMA_VERSION:
        raise ProtoError("version", f"v: expected schema version {SCHEMA_VERSION} but found {v!r}")
    got_kind = msg.get("kind")
    if not isinstance(got_kind, str) or got_kind not in SCHEMAS:
        raise ProtoError("kind", f"kind: expected one of {sorted(SCHEMAS)} but found {got_kind!r}")
    if kind is not None and got_kind != kind and got_kind != "error":
        raise ProtoError("kind", f"kind: expected {kind!r} on this key but found {got_kind!r}")
    fields = {f.name: f for f in SCHEMAS[got_kind]}
    extra = sorted(set(msg) - set(fields) - {"v", "kind"}, key=str)
    if extra:
        raise ProtoError("extra_field", f"{got_kind}: unexpected field(s) {extra}; expected only {sorted(fields)}")
    out: dict = {"v": SCHEMA_VERSION, "kind": got_kind}
    dims: dict = {}
    for f in fields.values():
        if f.name not in msg or msg[f.name] is None:
            if f.required:
                raise ProtoError("missing_field", f"{got_kind}.{f.name}: expected a {f.dtype} field but it is missing")
            continue
        val = msg[f.name]
        name = f"{got_kind}.{f.name}"
        if f.dtype == "f64" and f.shape:
            out[f.name] = _array(name, val, f.shape, dims)
        elif f.dtype == "f64":
            out[f.name] = _float(name, val)
        elif f.dtype == "i64":
            out[f.name] = _int(name, val)
        elif f.dtype == "bool":
            if not isinstance(val, bool):
                raise ProtoError("type", f"{name}: expected a bool but found {type(val).__name__}")
            out[f.name] = val
        elif f.dtype == "str":
            if not isinstance(val, str):
                raise ProtoError("type", f"{name}: expected a string but found {type(val).__name__}")
            if len(val) > (4096 if f.name in ("note", "error", "last_error") else MAX_STR):
                raise ProtoError("too_large", f"{name}: expected a shorter string but found {len(val)} characters")
            if f.choices and val not in f.choices:
                raise ProtoError("choice", f"{name}: expected one of {list(f.choices)} but found {val!r}")
            out[f.name] = val
        elif f.dtype == "map":
            if not isinstance(val, dict) or len(val) > 64:
                raise ProtoError("type", f"{name}: expected a map of at most 64 entries but found {type(val).__name__}")
            m = {}
            for k2, v2 in val.items():
                if not isinstance(k2, str):
                    raise ProtoError("type", f"{name}: expected string keys but found {type(k2).__name__}")
                m[k2] = _float(f"{name}.{k2}", v2)
            out[f.name] = m
    if "H" in dims and "H1" in dims and dims["H1"] != dims["H"] + 1:
        raise ProtoError("shape", f"{got_kind}: expected H1 = H + 1 but found H = {dims['H']}, H1 = {dims['H1']}")
    if got_kind == "plan_request" and "H" in out and "reference" in out and out["reference"].shape[0] != out["H"] + 1:
        raise ProtoError("shape", f"plan_request.reference: expected shape ({out['H'] + 1}, 6) for H = {out['H']} but found {out['reference'].shape}")
    return out


def make(kind: str, **fields) -> dict:
    """Build and validate a message of ``kind``."""
    return validate({"v": SCHEMA_VERSION, "kind": kind, **fields}, kind)
