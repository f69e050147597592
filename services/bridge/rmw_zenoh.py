"""Speaking ROS 2 the way ``rmw_zenoh_cpp`` does, over a plain Zenoh session (no ROS install).

What goes on the wire (rmw_zenoh ``docs/design.md``, sections "Topic and Service name mapping
to Zenoh key expressions", "Graph Cache" and "Publishers"; see ``docs/BRIDGE.md``):

- data key expression: ``<domain_id>/<fully qualified topic name, no leading slash>/<DDS type
  name>/<type hash>``, e.g. ``0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45...``.
  Jazzy and later use the REP-2011 ``RIHS01_`` hash; Humble's rosidl computes none and
  rmw_zenoh writes ``TypeHashNotSupported`` instead.
- payload: CDR with its 4-byte encapsulation header (:mod:`services.bridge.cdr`).
- attachment of every ``put`` (rmw_zenoh rejects samples without one): sequence number (int64
  LE), source timestamp (int64 LE, ns since the UNIX epoch), then the 16-byte publisher GID
  prefixed with its length as one byte (0x10): 33 bytes. That is the format since rmw_zenoh PR
  #601 (Rolling 0.6.0, Jazzy 0.2.4, Humble 0.1.2 via #606; Kilted ships it). Before that the
  same zenoh-ext serialization carried string labels first (``"sequence_number"`` ... ,
  :data:`ATTACHMENT_LEGACY`); both are decoded, either can be written.
- liveliness tokens (the ROS graph): ``@ros2_lv/<domain>/<zid>/<nid>/<id>/NN/<enclave>/<ns>/<node>``
  for the node and ``.../<id>/MP|MS/<enclave>/<ns>/<node>/<topic>/<type>/<hash>/<qos>`` for each
  publisher/subscription, names mangled (``/`` -> ``%``, empty -> ``%``), QoS in rmw_zenoh's
  compact form (:func:`qos_to_keyexpr`).
"""

from __future__ import annotations

import itertools
import logging
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable

import xxhash

from services.bridge import cdr

log = logging.getLogger(__name__)

ADMIN_SPACE = "@ros2_lv"
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"
#: Distributions and whether their rmw_zenoh puts a RIHS01 hash in key expressions.
DISTROS = {"humble": False, "jazzy": True, "kilted": True, "rolling": True}
ATTACHMENT_CURRENT = "current"
ATTACHMENT_LEGACY = "legacy"
GID_SIZE = 16

# rmw QoS enum values (rmw/types.h) and rmw_zenoh's defaults (src/detail/qos.cpp), which the
# compact QoS string leaves empty.
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2


@dataclass(frozen=True)
class QoS:
    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10


DEFAULT_QOS = QoS(RELIABLE, VOLATILE, KEEP_LAST, 42)   # rmw_zenoh's defaults
SENSOR_QOS = QoS(BEST_EFFORT, VOLATILE, KEEP_LAST, 5)  # rclcpp SensorDataQoS


def qos_to_keyexpr(q: QoS) -> str:
    """rmw_zenoh's compact QoS: ``rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:lv,lv_s,lv_ns``, each
    item empty where it equals rmw_zenoh's default (deadline, lifespan, liveliness: defaults)."""
    d = DEFAULT_QOS

    def item(v, dv) -> str:
        return "" if v == dv else str(v)

    return (f"{item(q.reliability, d.reliability)}:{item(q.durability, d.durability)}:"
            f"{item(q.history, d.history)},{item(q.depth, d.depth)}:,:,:,,")


# ---------------------------------------------------------------------------- names
def check_topic(name: str) -> str:
    """A fully qualified ROS 2 topic name: ``/a/b_c``."""
    if not name.startswith("/") or name.endswith("/") or "//" in name or len(name) < 2:
        raise ValueError(f"topic: expected a fully qualified name like /cmd_vel but found {name!r}")
    for tok in name[1:].split("/"):
        if not tok or tok[0].isdigit() or not all(c.isalnum() or c == "_" for c in tok):
            raise ValueError(f"topic: expected [A-Za-z0-9_] tokens not starting with a digit but found {name!r}")
    return name


def mangle(name: str) -> str:
    """Liveliness-token form of a name: every ``/`` becomes ``%``; empty or ``/`` is ``%``."""
    return name.replace("/", "%") if name and name != "/" else "%"


def type_hash_for(typename: str, distro: str) -> str:
    if distro not in DISTROS:
        raise ValueError(f"distro: expected one of {sorted(DISTROS)} but found {distro!r}")
    return cdr.type_hash(typename) if DISTROS[distro] else TYPE_HASH_NOT_SUPPORTED


def topic_keyexpr(domain: int, topic: str, typename: str, distro: str = "jazzy") -> str:
    """``<domain>/<topic without leading slash>/<DDS type>/<hash>``."""
    return f"{int(domain)}/{check_topic(topic)[1:]}/{cdr.dds_type_name(typename)}/{type_hash_for(typename, distro)}"


def node_token(domain: int, zid: str, nid: int, node: str, namespace: str = "/", enclave: str = "/") -> str:
    return f"{ADMIN_SPACE}/{int(domain)}/{zid}/{nid}/{nid}/NN/{mangle(enclave)}/{mangle(namespace)}/{node}"


def entity_token(domain: int, zid: str, nid: int, eid: int, kind: str, node: str, topic: str, typename: str,
                 qos: QoS, distro: str = "jazzy", namespace: str = "/", enclave: str = "/") -> str:
    if kind not in ("MP", "MS"):
        raise ValueError(f"kind: expected MP or MS but found {kind!r}")
    return (f"{ADMIN_SPACE}/{int(domain)}/{zid}/{nid}/{eid}/{kind}/{mangle(enclave)}/{mangle(namespace)}/{node}/"
            f"{mangle(check_topic(topic))}/{cdr.dds_type_name(typename)}/{type_hash_for(typename, distro)}/"
            f"{qos_to_keyexpr(qos)}")


def gid_for(token: str) -> bytes:
    """The 16-byte GID of the entity whose liveliness key expression is ``token``, as rmw_zenoh
    computes it (``Entity::Entity`` in ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``): the
    XXH3-128 (seed 0, default secret) of the whole key expression, its low 64 bits then its high
    64 bits, each in little-endian byte order, i.e. the 128-bit value in little-endian."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_SIZE, "little")


# ---------------------------------------------------------------------------- attachment
def _zstr(s: str) -> bytes:
    b = s.encode()
    if len(b) >= 0x80:
        raise ValueError("label too long")
    return bytes([len(b)]) + b


def encode_attachment(seq: int, ts_ns: int, gid: bytes, fmt: str = ATTACHMENT_CURRENT) -> bytes:
    """zenoh-ext serialization of (int64 seq, int64 source timestamp ns, uint8[16] gid), the
    array prefixed with its LEB128 length; ``legacy`` adds the string labels first."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"gid: expected {GID_SIZE} bytes but found {len(gid)}")
    s, t, g = struct.pack("<q", seq), struct.pack("<q", ts_ns), bytes([GID_SIZE]) + bytes(gid)
    if fmt == ATTACHMENT_CURRENT:
        return s + t + g
    if fmt == ATTACHMENT_LEGACY:
        return _zstr("sequence_number") + s + _zstr("source_timestamp") + t + _zstr("source_gid") + g
    raise ValueError(f"attachment format: expected 'current' or 'legacy' but found {fmt!r}")


@dataclass(frozen=True)
class Attachment:
    seq: int
    ts_ns: int
    gid: bytes


def decode_attachment(raw: bytes) -> Attachment:
    """Either format (detected by the leading label of the legacy one)."""
    raw = bytes(raw)
    pos = 0

    def take(n: int) -> bytes:
        nonlocal pos
        if pos + n > len(raw):
            raise ValueError(f"attachment truncated ({len(raw)} bytes)")
        out = raw[pos:pos + n]
        pos += n
        return out

    def label(want: str) -> None:
        n = take(1)[0]
        got = take(n).decode(errors="replace")
        if got != want:
            raise ValueError(f"attachment: expected label {want!r} but found {got!r}")

    legacy = raw[:16] == _zstr("sequence_number")
    if legacy:
        label("sequence_number")
    seq = struct.unpack("<q", take(8))[0]
    if legacy:
        label("source_timestamp")
    ts = struct.unpack("<q", take(8))[0]
    if legacy:
        label("source_gid")
    n = take(1)[0]
    if n >= 0x80:
        raise ValueError("attachment: gid length too large")
    gid = take(n)
    if pos != len(raw):
        raise ValueError(f"attachment: {len(raw) - pos} trailing bytes")
    return Attachment(seq, ts, gid)


# ---------------------------------------------------------------------------- node
class RosPublisher:
    def __init__(self, node: "RosNode", topic: str, typename: str, qos: QoS):
        self.typename = typename
        self.key = topic_keyexpr(node.domain, topic, typename, node.distro)
        self.token_key = entity_token(node.domain, node.zid, node.nid, node.next_id(), "MP", node.name, topic,
                                      typename, qos, node.distro, node.namespace)
        self.gid = gid_for(self.token_key)
        self._node = node
        self._seq = itertools.count(1)
        self._lock = threading.Lock()
        self._pub = node.session.declare_publisher(self.key)
        self._token = node.session.liveliness().declare_token(self.token_key)
        self.sent = 0

    def publish(self, msg: dict) -> None:
        payload = cdr.serialize(self.typename, msg)
        with self._lock:
            att = encode_attachment(next(self._seq), time.time_ns(), self.gid, self._node.attachment)
            self._pub.put(payload, attachment=att)
            self.sent += 1

    def undeclare(self) -> None:
        for d in (self._token, self._pub):
            try:
                d.undeclare()
            except Exception:
                pass


class RosSubscription:
    def __init__(self, node: "RosNode", topic: str, typename: str, qos: QoS,
                 callback: Callable[[dict, Attachment | None], None],
                 on_error: Callable[[str, str], None] | None = None):
        self.typename = typename
        self.key = topic_keyexpr(node.domain, topic, typename, node.distro)
        self.token_key = entity_token(node.domain, node.zid, node.nid, node.next_id(), "MS", node.name, topic,
                                      typename, qos, node.distro, node.namespace)
        self._cb = callback
        self._err = on_error or (lambda reason, text: log.warning("%s: %s", reason, text))
        self._sub = node.session.declare_subscriber(self.key, self._on_sample)
        self._token = node.session.liveliness().declare_token(self.token_key)

    def _on_sample(self, sample) -> None:
        att = None
        if sample.attachment is not None:
            try:
                att = decode_attachment(sample.attachment.to_bytes())
            except ValueError as exc:
                self._err("attachment", f"{self.key}: {exc}")
        try:
            msg = cdr.deserialize(self.typename, sample.payload.to_bytes())
        except (cdr.CdrError, ValueError) as exc:
            self._err("cdr", f"{self.key}: {exc}")
            return
        try:
            self._cb(msg, att)
        except Exception as exc:
            self._err("handler", f"{self.key}: {type(exc).__name__}: {exc}")

    def undeclare(self) -> None:
        for d in (self._token, self._sub):
            try:
                d.undeclare()
            except Exception:
                pass


class RosNode:
    """One ROS 2 node on a Zenoh session (the session stays the caller's): its ``NN`` token,
    and publishers/subscriptions with their ``MP``/``MS`` tokens."""

    def __init__(self, session, name: str, namespace: str = "/", domain: int = 0, distro: str = "jazzy",
                 attachment: str = ATTACHMENT_CURRENT, nid: int = 0):
        if distro not in DISTROS:
            raise ValueError(f"distro: expected one of {sorted(DISTROS)} but found {distro!r}")
        if attachment not in (ATTACHMENT_CURRENT, ATTACHMENT_LEGACY):
            raise ValueError(f"attachment: expected 'current' or 'legacy' but found {attachment!r}")
        if not name or not all(c.isalnum() or c == "_" for c in name):
            raise ValueError(f"node name: expected [A-Za-z0-9_]+ but found {name!r}")
        if namespace != "/":
            check_topic(namespace)
        self.session, self.name, self.namespace = session, name, namespace
        self.domain, self.distro, self.attachment, self.nid = int(domain), distro, attachment, nid
        self.zid = str(session.zid())
        self._ids = itertools.count(nid + 1)
        self._entities: list = []
        self.token_key = node_token(self.domain, self.zid, nid, name, namespace)
        self._token = session.liveliness().declare_token(self.token_key)

    def next_id(self) -> int:
        return next(self._ids)

    def resolve(self, topic: str) -> str:
        """A relative topic name is resolved against the node's namespace."""
        if topic.startswith("/"):
            return topic
        return (self.namespace.rstrip("/") + "/" + topic) if self.namespace != "/" else "/" + topic

    def publisher(self, topic: str, typename: str, qos: QoS = QoS()) -> RosPublisher:
        p = RosPublisher(self, self.resolve(topic), typename, qos)
        self._entities.append(p)
        return p

    def subscription(self, topic: str, typename: str, callback, qos: QoS = QoS(), on_error=None) -> RosSubscription:
        s = RosSubscription(self, self.resolve(topic), typename, qos, callback, on_error)
        self._entities.append(s)
        return s

    def close(self) -> None:
        for e in reversed(self._entities):
            e.undeclare()
        self._entities.clear()
        try:
            self._token.undeclare()
        except Exception:
            pass
