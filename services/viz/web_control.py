"""The two viewer-control operations ``darc screenshot`` sends to Rerun's web viewer, as bytes.

The web viewer's page exposes ``window._handle.viewer_control(bytes)``: one encoded
``ViewerControlRequest`` of rerun's ``viewer_control.proto`` (package
``rerun.viewer_control.v1alpha1``) in, a promise of the encoded ``ViewerControlResponse`` out;
it is the same service ``rerun.Viewer`` drives over gRPC on a native viewer, and ``rerun
--serve-web`` does not relay it (its gRPC server answers ``Unimplemented``). Without protobuf in
the environment, this module writes and reads the few fields it needs by hand. The field
numbers are those of rerun-sdk 0.46 (pinned below 0.47 in pyproject.toml);
``tests/test_screenshot_step.py`` checks the requests against the bytes rerun's own client
sends, so a rerun upgrade that renumbers them fails there, not in a screenshot.

    set_time_cursor(timeline, K)  ->  the cursor at K on that timeline, playback paused
    get_state()                   ->  the recordings (timelines, cursor, play state) and views
"""

from __future__ import annotations

from dataclasses import dataclass, field

# ViewerControlRequest / ViewerControlResponse: the operation's field (a oneof)
GET_STATE, SET_TIME_CURSOR = 3, 6
PLAY_STATE_PAUSED = 1
"""``PlayState`` enum value of ``PLAY_STATE_PAUSED`` (``PLAYING`` is 2)."""


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _len_field(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def _int_field(num: int, value: int) -> bytes:
    """A varint field; proto3 leaves a zero out (as rerun's own encoder does)."""
    return _varint(num << 3) + _varint(value & (1 << 64) - 1) if value else b""  # int64: two's complement


def set_time_cursor(timeline: str, time: int) -> bytes:
    """``{set_time_cursor: {timeline: {name}, time: {time}, play_state: PAUSED}}``."""
    req = _len_field(2, _len_field(1, timeline.encode())) + _len_field(3, _int_field(1, time)) \
        + _int_field(5, PLAY_STATE_PAUSED)
    return _len_field(SET_TIME_CURSOR, req)


def get_state() -> bytes:
    """``{get_state: {}}``."""
    return _len_field(GET_STATE, b"")


def fields(buf: bytes) -> list[tuple[int, int | bytes]]:
    """The (field number, value) pairs of one encoded message: an int for a varint, bytes for a
    length-delimited field (a fixed-width field comes as its raw bytes)."""
    out, i = [], 0
    while i < len(buf):
        key, i = _read_varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _read_varint(buf, i)
        elif wire == 2:
            n, i = _read_varint(buf, i)
            value, i = buf[i:i + n], i + n
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            value, i = buf[i:i + n], i + n
        else:
            raise ValueError(f"viewer control: expected a protobuf wire type 0, 1, 2 or 5 but found {wire}")
        out.append((num, value))
    if i != len(buf):
        raise ValueError("viewer control: a truncated protobuf message")
    return out


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf):
            raise ValueError("viewer control: a truncated protobuf varint")
        byte = buf[i]
        value, shift, i = value | (byte & 0x7F) << shift, shift + 7, i + 1
        if byte < 0x80:
            return value, i


def _one(buf: bytes, num: int, default=None):
    found = [v for n, v in fields(buf) if n == num]
    return found[-1] if found else default


def _signed(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


def _time(buf: bytes | None) -> int | None:
    """A ``TimeInt {time = 1}``: None when the message is absent, 0 when its value is."""
    return None if buf is None else _signed(_one(buf, 1, 0))


def _name(buf: bytes | None) -> str | None:
    return None if buf is None else _one(buf, 1, b"").decode()


@dataclass
class Recording:
    store_id: str
    timelines: dict[str, tuple[int, int]]
    """Name -> (first, last) time of the data the viewer holds on it."""
    cursor_timeline: str | None
    cursor: int | None
    playing: bool


@dataclass
class State:
    recordings: list[Recording] = field(default_factory=list)
    view_ids: set[str] = field(default_factory=set)
    """The views of the blueprint the viewer shows."""
    loading: list[str] = field(default_factory=list)
    """What the viewer still says it is loading (each source's status line)."""


def _recording(buf: bytes) -> Recording:
    timelines = {}
    for num, tl in fields(buf):
        if num == 2:  # TimelineInfo {timeline {name}, time_type, time_range {start, end}}
            span = _one(tl, 3, b"")
            timelines[_name(_one(tl, 1))] = (_time(span), _signed(_one(span, 2, 0)))
    cursor = _one(buf, 3)  # {timeline {name}, time_type, time {time}}
    return Recording(store_id=_one(buf, 1, b"").decode(), timelines=timelines,
                     cursor_timeline=_name(_one(cursor, 1)) if cursor is not None else None,
                     cursor=_time(_one(cursor, 3)) if cursor is not None else None,
                     playing=_one(buf, 5, 0) != PLAY_STATE_PAUSED)


def parse_state(response: bytes) -> State:
    """The ``GetStateResponse`` in a ``ViewerControlResponse``: its recordings (field 3), the
    ids of its views (field 5, each ``{view_id = 1, ...}``) and its loading sources (field 7,
    each ``{name = 1, status = 2}``)."""
    body = _one(response, GET_STATE)
    if body is None:
        raise ValueError("viewer control: expected a get_state response but found another")
    return State(recordings=[_recording(r) for n, r in fields(body) if n == 3],
                 view_ids={_one(v, 1, b"").decode() for n, v in fields(body) if n == 5},
                 loading=[_one(src, 2, b"").decode() for n, src in fields(body) if n == 7])


def parse_set_time(response: bytes) -> tuple[str | None, int | None]:
    """The (timeline, time) the viewer put its cursor at, from a ``SetTimeCursorResponse``
    (``{store_id = 1, timeline = 2 {name}, time = 4 {time}}``)."""
    body = _one(response, SET_TIME_CURSOR)
    if body is None:
        raise ValueError("viewer control: expected a set_time_cursor response but found another")
    return _name(_one(body, 2)), _time(_one(body, 4))
