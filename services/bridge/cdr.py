"""The ROS 2 message types the bridge speaks, their CDR encoding and their REP-2011 type hashes.

No ROS install is needed: each type is declared below as its ``.msg`` field list (nested types
fully qualified), and from that one declaration this module derives

- the CDR wire format rmw_zenoh carries: a 4-byte encapsulation header ``00 01 00 00``
  (plain CDR, little-endian), then the fields in declaration order, every primitive aligned to
  its own size (at most 8) relative to the end of the header; a string is a ``uint32`` length
  counting the trailing NUL, the bytes and the NUL; a sequence is a ``uint32`` count then the
  elements; a fixed array is its elements alone;
- the DDS type name (``geometry_msgs::msg::dds_::Twist_``) used in key expressions;
- the RIHS01 type hash of REP-2011 (``RIHS01_`` + SHA-256 of the JSON type description with
  every referenced type), as ``rosidl_generator_type_description`` computes it.

Values are plain dicts (nested dicts for nested messages); numeric sequences decode to lists of
floats/ints. Missing fields encode as their zero value.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass
from functools import lru_cache

# ---------------------------------------------------------------------------- definitions
#: ``type name -> .msg body`` (nested types written as ``pkg/msg/Name``; comments and
#: constants omitted: constants are not part of the wire format nor of the type hash).
DEFINITIONS: dict[str, str] = {
    "builtin_interfaces/msg/Time": """
        int32 sec
        uint32 nanosec""",
    "std_msgs/msg/Header": """
        builtin_interfaces/msg/Time stamp
        string frame_id""",
    "std_msgs/msg/String": """
        string data""",
    "std_msgs/msg/MultiArrayDimension": """
        string label
        uint32 size
        uint32 stride""",
    "std_msgs/msg/MultiArrayLayout": """
        std_msgs/msg/MultiArrayDimension[] dim
        uint32 data_offset""",
    "std_msgs/msg/Float64MultiArray": """
        std_msgs/msg/MultiArrayLayout layout
        float64[] data""",
    "geometry_msgs/msg/Vector3": """
        float64 x
        float64 y
        float64 z""",
    "geometry_msgs/msg/Point": """
        float64 x
        float64 y
        float64 z""",
    "geometry_msgs/msg/Quaternion": """
        float64 x
        float64 y
        float64 z
        float64 w""",
    "geometry_msgs/msg/Twist": """
        geometry_msgs/msg/Vector3 linear
        geometry_msgs/msg/Vector3 angular""",
    "geometry_msgs/msg/Pose": """
        geometry_msgs/msg/Point position
        geometry_msgs/msg/Quaternion orientation""",
    "geometry_msgs/msg/PoseStamped": """
        std_msgs/msg/Header header
        geometry_msgs/msg/Pose pose""",
    "geometry_msgs/msg/PoseWithCovariance": """
        geometry_msgs/msg/Pose pose
        float64[36] covariance""",
    "geometry_msgs/msg/TwistWithCovariance": """
        geometry_msgs/msg/Twist twist
        float64[36] covariance""",
    "nav_msgs/msg/Odometry": """
        std_msgs/msg/Header header
        string child_frame_id
        geometry_msgs/msg/PoseWithCovariance pose
        geometry_msgs/msg/TwistWithCovariance twist""",
    "sensor_msgs/msg/JointState": """
        std_msgs/msg/Header header
        string[] name
        float64[] position
        float64[] velocity
        float64[] effort""",
}

#: primitive -> (struct code, size, REP-2011 FieldType id)
PRIMITIVES = {
    "int8": ("b", 1, 2), "uint8": ("B", 1, 3), "int16": ("h", 2, 4), "uint16": ("H", 2, 5),
    "int32": ("i", 4, 6), "uint32": ("I", 4, 7), "int64": ("q", 8, 8), "uint64": ("Q", 8, 9),
    "float32": ("f", 4, 10), "float64": ("d", 8, 11), "char": ("B", 1, 13), "bool": ("?", 1, 15),
    "byte": ("B", 1, 16),
}
FIELD_NESTED, FIELD_STRING = 1, 17
ARRAY_OFFSET, BOUNDED_SEQUENCE_OFFSET, UNBOUNDED_SEQUENCE_OFFSET = 48, 96, 144

ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"


class CdrError(ValueError):
    """A payload that is not a valid CDR encoding of the expected type."""


@dataclass(frozen=True)
class Field:
    name: str
    base: str            # primitive name, 'string', or a nested 'pkg/msg/Name'
    array: str = ""      # '' scalar, 'fixed', 'seq'
    size: int = 0        # fixed array length

    @property
    def nested(self) -> bool:
        return self.base not in PRIMITIVES and self.base != "string"


@lru_cache(maxsize=None)
def fields(typename: str) -> tuple[Field, ...]:
    """The parsed field list of ``typename`` (KeyError for an unknown type)."""
    out = []
    for line in DEFINITIONS[typename].strip().splitlines():
        typ, name = line.split()
        array, size = "", 0
        if typ.endswith("[]"):
            typ, array = typ[:-2], "seq"
        elif typ.endswith("]"):
            typ, n = typ[:-1].split("[")
            array, size = "fixed", int(n)
        if typ not in PRIMITIVES and typ != "string" and typ not in DEFINITIONS:
            raise KeyError(f"{typename}.{name}: unknown type {typ}")
        out.append(Field(name, typ, array, size))
    return tuple(out)


def dds_type_name(typename: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_`` (the name rmw_zenoh
    puts in key expressions and liveliness tokens)."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


# ---------------------------------------------------------------------------- encoding
class _Writer:
    def __init__(self):
        self.buf = bytearray()

    def align(self, n: int) -> None:
        pad = (-len(self.buf)) % n
        if pad:
            self.buf += b"\x00" * pad

    def prim(self, base: str, value) -> None:
        code, size, _ = PRIMITIVES[base]
        self.align(size)
        self.buf += struct.pack("<" + code, value)

    def prims(self, base: str, values) -> None:
        code, size, _ = PRIMITIVES[base]
        if not len(values):
            return
        self.align(size)
        self.buf += struct.pack(f"<{len(values)}{code}", *values)

    def string(self, s: str) -> None:
        b = s.encode("utf-8")
        self.prim("uint32", len(b) + 1)
        self.buf += b + b"\x00"


def _zero(f: Field):
    if f.nested:
        return {}
    return "" if f.base == "string" else (False if f.base == "bool" else 0)


def _write(w: _Writer, typename: str, msg: dict) -> None:
    for f in fields(typename):
        v = msg.get(f.name) if isinstance(msg, dict) else getattr(msg, f.name)
        if f.array:
            seq = list(v) if v is not None else []
            if f.array == "fixed":
                if not seq:
                    seq = [_zero(f)] * f.size
                if len(seq) != f.size:
                    raise CdrError(f"{typename}.{f.name}: expected {f.size} elements but found {len(seq)}")
            else:
                w.prim("uint32", len(seq))
            if f.base in PRIMITIVES:
                w.prims(f.base, [float(x) if f.base in ("float32", "float64") else x for x in seq])
            elif f.base == "string":
                for s in seq:
                    w.string(s)
            else:
                for m in seq:
                    _write(w, f.base, m)
        else:
            if v is None:
                v = _zero(f)
            if f.base in PRIMITIVES:
                w.prim(f.base, float(v) if f.base in ("float32", "float64") else v)
            elif f.base == "string":
                w.string(v)
            else:
                _write(w, f.base, v)


def serialize(typename: str, msg: dict) -> bytes:
    """CDR bytes (with the encapsulation header) of ``msg`` as ``typename``."""
    w = _Writer()
    try:
        _write(w, typename, msg)
    except struct.error as exc:
        raise CdrError(f"{typename}: {exc}") from None
    return ENCAPSULATION_CDR_LE + bytes(w.buf)


# ---------------------------------------------------------------------------- decoding
class _Reader:
    def __init__(self, data: memoryview, little: bool):
        self.data = data
        self.pos = 0
        self.e = "<" if little else ">"

    def align(self, n: int) -> None:
        self.pos += (-self.pos) % n

    def take(self, n: int) -> memoryview:
        if self.pos + n > len(self.data):
            raise CdrError(f"truncated payload: need {n} bytes at offset {self.pos}, have {len(self.data) - self.pos}")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def prim(self, base: str):
        code, size, _ = PRIMITIVES[base]
        self.align(size)
        return struct.unpack(self.e + code, self.take(size))[0]

    def prims(self, base: str, n: int) -> list:
        code, size, _ = PRIMITIVES[base]
        if n == 0:
            return []
        self.align(size)
        return list(struct.unpack(f"{self.e}{n}{code}", self.take(n * size)))

    def count(self) -> int:
        n = self.prim("uint32")
        if n > len(self.data):  # every element takes at least one byte
            raise CdrError(f"sequence length {n} exceeds the payload")
        return n

    def string(self) -> str:
        n = self.count()
        if n == 0:
            return ""
        raw = bytes(self.take(n))
        if raw[-1:] != b"\x00":
            raise CdrError("string without its terminating NUL")
        return raw[:-1].decode("utf-8", errors="replace")


def _read(r: _Reader, typename: str) -> dict:
    out = {}
    for f in fields(typename):
        if f.array:
            n = f.size if f.array == "fixed" else r.count()
            if f.base in PRIMITIVES:
                out[f.name] = r.prims(f.base, n)
            elif f.base == "string":
                out[f.name] = [r.string() for _ in range(n)]
            else:
                out[f.name] = [_read(r, f.base) for _ in range(n)]
        elif f.base in PRIMITIVES:
            out[f.name] = r.prim(f.base)
        elif f.base == "string":
            out[f.name] = r.string()
        else:
            out[f.name] = _read(r, f.base)
    return out


def deserialize(typename: str, data: bytes) -> dict:
    """The message dict of CDR ``data`` (encapsulation header first; either endianness)."""
    if len(data) < 4:
        raise CdrError("payload shorter than the 4-byte encapsulation header")
    kind = data[1]
    if data[0] != 0 or kind not in (0, 1):
        raise CdrError(f"unsupported CDR encapsulation {bytes(data[:4]).hex()} (expected 0001 or 0000)")
    r = _Reader(memoryview(data)[4:], little=kind == 1)
    return _read(r, typename)


# ---------------------------------------------------------------------------- REP-2011
def _field_type_id(f: Field) -> int:
    base = FIELD_NESTED if f.nested else (FIELD_STRING if f.base == "string" else PRIMITIVES[f.base][2])
    if f.array == "fixed":
        return base + ARRAY_OFFSET
    if f.array == "seq":
        return base + UNBOUNDED_SEQUENCE_OFFSET
    return base


def _individual_description(typename: str) -> dict:
    return {
        "type_name": typename,
        "fields": [
            {"name": f.name,
             "type": {"type_id": _field_type_id(f), "capacity": f.size,
                      "string_capacity": 0, "nested_type_name": f.base if f.nested else ""}}
            for f in fields(typename)
        ],
    }


def _referenced(typename: str, seen: set) -> None:
    for f in fields(typename):
        if f.nested and f.base not in seen:
            seen.add(f.base)
            _referenced(f.base, seen)


def type_description(typename: str) -> dict:
    """The hashable TypeDescription of REP-2011: the type, then every type it references
    (transitively), sorted by name; default values are not part of it."""
    refs: set = set()
    _referenced(typename, refs)
    return {"type_description": _individual_description(typename),
            "referenced_type_descriptions": [_individual_description(t) for t in sorted(refs)]}


@lru_cache(maxsize=None)
def type_hash(typename: str) -> str:
    """``RIHS01_<sha256 hex>`` of ``typename`` (REP-2011, version 1)."""
    text = json.dumps(type_description(typename), skipkeys=False, ensure_ascii=True, check_circular=True,
                      allow_nan=False, indent=None, separators=(", ", ": "), sort_keys=False)
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()
