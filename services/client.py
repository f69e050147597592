"""Python client of the DARC services: plan queries, health queries, liveliness.

    with PlannerClient(connect=["tcp/127.0.0.1:7454"]) as c:
        reply = c.plan(theta0=[0.0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1], base=[0, 0, 0],
                       reference=[[...6...]] * 9)
        print(reply["u"], reply["J_star"])

``plan`` sends msgpack; ``plan_json`` sends a JSON object with JSON encoding (what a generic
Zenoh tool would do) and returns the decoded JSON reply. Unless given a ``transport`` that
says otherwise, a client session connects only: it listens nowhere (no open port).
"""

from __future__ import annotations

import json

import zenoh

from proto import codec, keys
from proto.schema import SCHEMA_VERSION, ProtoError
from services.runtime.transport import DEFAULT_PORTS, TransportConfig, loopback


class PlanError(RuntimeError):
    """The planner answered with an error, or did not answer."""


class PlannerClient:
    def __init__(self, robot: str = "fetch", connect=None, timeout: float = 2.0, transport: TransportConfig | None = None,
                 secure: str | None = None):
        self.robot = keys.check_robot(robot)
        self.timeout = timeout
        if transport is None:
            eps = tuple(connect) if connect else tuple(loopback(p) for p in DEFAULT_PORTS.values() if p)
            transport = TransportConfig(mode="peer", connect=eps, secure=secure, identity="client")
        self.endpoints = tuple(transport.connect) or ("the Zenoh configuration's endpoints",)
        self.session = zenoh.open(transport.to_zenoh())

    def _get(self, key: str, payload: bytes, encoding) -> tuple[bytes, bool]:
        for reply in self.session.get(key, payload=payload, encoding=encoding, timeout=self.timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes(), True
            return reply.err.payload.to_bytes(), False
        raise PlanError(f"{key}: no reply (none within {self.timeout} s, or no service serves this key yet)")

    def plan(self, **fields) -> dict:
        """Send a plan_request (fields as in proto/README.md) and return the plan_reply."""
        payload = codec.encode({"v": SCHEMA_VERSION, "kind": "plan_request", **fields}, "plan_request")
        raw, ok = self._get(keys.plan(self.robot), payload, zenoh.Encoding(codec.MSGPACK))
        if not ok:
            try:
                raise PlanError(codec.decode(raw, "error")["error"])
            except ProtoError:
                raise PlanError("error reply") from None
        return codec.decode(raw, "plan_reply")

    def plan_json(self, request: dict | str) -> dict:
        """Send a JSON plan_request (dict or JSON text; ``v`` and ``kind`` are added when
        missing) with JSON encoding; return the JSON reply (a plan_reply or an error)."""
        if isinstance(request, str):
            try:
                req = json.loads(request)
            except json.JSONDecodeError as exc:
                raise PlanError(f"--json: expected a JSON object but found invalid JSON ({exc.msg} at line {exc.lineno}, "
                                f"column {exc.colno})") from None
        else:
            req = request
        if not isinstance(req, dict):
            raise PlanError(f"--json: expected a JSON object (a plan_request) but found {type(req).__name__}")
        req = dict(req)
        req.setdefault("v", SCHEMA_VERSION)
        req.setdefault("kind", "plan_request")
        raw, _ = self._get(keys.plan(self.robot), json.dumps(req).encode(), zenoh.Encoding.APPLICATION_JSON)
        return json.loads(raw)

    def health(self, service: str) -> dict:
        raw, ok = self._get(keys.health(self.robot, service), b"", zenoh.Encoding(codec.MSGPACK))
        return codec.decode(raw, "health")

    def health_all(self) -> dict[str, dict]:
        """{service: health} of every service answering ``darc/<robot>/*/health`` within the
        timeout. Each service replies on its own key and the query asks for every reply (no
        consolidation), so one query gets them all; malformed replies are left out."""
        out = {}
        for reply in self.session.get(keys.health(self.robot, "*"), timeout=self.timeout,
                                      consolidation=zenoh.ConsolidationMode.NONE, target=zenoh.QueryTarget.ALL):
            if reply.ok is None:
                continue
            try:
                msg = codec.decode(reply.ok.payload.to_bytes(), "health")
            except ProtoError:
                continue
            out[str(reply.ok.key_expr).split("/")[-2]] = msg
        return dict(sorted(out.items()))

    def alive(self) -> list[str]:
        """Names of the services whose liveliness tokens are up."""
        out = []
        for reply in self.session.liveliness().get(keys.alive(self.robot, "*"), timeout=self.timeout):
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return sorted(out)

    def close(self) -> None:
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
