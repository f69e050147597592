"""msgpack (and JSON) codec for the DARC contract; no Zenoh import.

``encode`` validates then packs; ``decode`` unpacks with size limits then validates. Arrays
become nested lists of float64; maps keep string keys; ints and bools are msgpack's own.
"""

from __future__ import annotations

import json

import msgpack
import numpy as np

from proto.schema import ProtoError, validate

MAX_BYTES = 1 << 20
"""Largest payload accepted (1 MiB)."""

MSGPACK = "application/msgpack"
JSON = "application/json"


def _plain(msg: dict) -> dict:
    out = {}
    for k, v in msg.items():
        if isinstance(v, np.ndarray):
            out[k] = v.tolist()
        elif isinstance(v, (np.floating,)):
            out[k] = float(v)
        elif isinstance(v, (np.integer,)):
            out[k] = int(v)
        elif isinstance(v, (np.bool_,)):
            out[k] = bool(v)
        else:
            out[k] = v
    return out


def to_plain(msg: dict, kind: str | None = None) -> dict:
    """A validated message as plain Python types (lists, floats), ready for msgpack or JSON."""
    return _plain(validate(_plain(msg), kind))


def encode(msg: dict, kind: str | None = None) -> bytes:
    """Validate ``msg`` (a dict with v and kind) and pack it to msgpack bytes."""
    return msgpack.packb(to_plain(msg, kind), use_bin_type=True)


def decode(data: bytes | bytearray | memoryview, kind: str | None = None) -> dict:
    """Unpack and validate msgpack bytes; raise :class:`ProtoError` on any defect."""
    data = bytes(data)
    if len(data) > MAX_BYTES:
        raise ProtoError("too_large", f"payload: expected at most {MAX_BYTES} bytes but found {len(data)}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True,
                              max_array_len=65536, max_map_len=256, max_str_len=1 << 16, max_bin_len=0,
                              max_ext_len=0)
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ValueError...)
        raise ProtoError("decode", f"payload: expected one msgpack map but could not decode ({type(exc).__name__}: {exc})"[:300]) from None
    return validate(obj, kind)


def encode_json(msg: dict, kind: str | None = None) -> bytes:
    return json.dumps(to_plain(msg, kind), separators=(",", ":")).encode()


def decode_json(data: bytes | bytearray | memoryview, kind: str | None = None) -> dict:
    data = bytes(data)
    if len(data) > MAX_BYTES:
        raise ProtoError("too_large", f"payload: expected at most {MAX_BYTES} bytes but found {len(data)}")
    try:
        obj = json.loads(data.decode("utf-8"))
    except Exception as exc:
        raise ProtoError("decode", f"payload: expected a JSON object but could not decode ({type(exc).__name__})") from None
    return validate(obj, kind)
