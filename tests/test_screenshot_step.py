"""``darc screenshot --step K`` shows step K, checked without a browser where it can be:

- the cut it opens holds exactly the recording's data up to step K (no row past K, every row
  up to K, the static data) and the viz's blueprint, active, with the views the tool then
  expects the viewer to show; a step past the recording's end is refused in one line;
- the viewer-control requests that put the viewer's time cursor at K (paused) and read its state
  are byte for byte those of rerun's own client (``rerun.Viewer``), and a response the 0.46 web
  viewer sent is read back as cursor ``step`` 5, paused.

The screenshot itself (Chromium, a minute or more on this machine) is not run here; the README
names the command.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from services.launcher import free_base_port
from services.viz import web_control

pa = pytest.importorskip("pyarrow.compute", reason="pyarrow (a rerun-sdk dependency) is not installed")
chunk_api = pytest.importorskip("rerun.chunk", reason="rerun-sdk without rerun.chunk (its .rrd reader)")

STEPS, K = 12, 7


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> Path:
    rrd = tmp_path_factory.mktemp("shot") / "ep.rrd"
    out = subprocess.run([sys.executable, "-m", "darc.cli", "up", "--steps", str(STEPS), "--record", str(rrd),
                          "--base-port", str(free_base_port()), "--timeout", "120"],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    return rrd


def store_chunks(rrd: Path, kind: str = "recording") -> list:
    """The chunks of the one recording (or blueprint) store in ``rrd``."""
    reader = chunk_api.RrdReader(rrd)
    store = {"recording": reader.recordings, "blueprint": reader.blueprints}[kind]()
    assert len(store) == 1, f"expected one {kind} store in {rrd} but found {len(store)}"
    return reader.stream(store=store[0]).to_chunks()


def steps_by_entity(rrd: Path) -> tuple[dict[str, list[int]], set[str]]:
    """entity -> sorted steps of its rows, and the entities with static data, of the recording."""
    steps: dict[str, list[int]] = {}
    static: set[str] = set()
    for ch in store_chunks(rrd):
        if ch.is_static:
            static.add(ch.entity_path)
        elif "step" in ch.timeline_names:
            steps.setdefault(ch.entity_path, []).extend(ch.to_record_batch().column("step").to_pylist())
    return {e: sorted(s) for e, s in steps.items()}, static


def test_the_cut_holds_the_recording_up_to_step_k_and_the_blueprint(episode, tmp_path):
    from services.viz.rerun_log import blueprint
    from services.viz.screenshot import cut_at, last_step, view_ids

    layout = blueprint()
    cut = cut_at(episode, K, tmp_path, layout)
    full, full_static = steps_by_entity(episode)
    kept, kept_static = steps_by_entity(cut)
    assert last_step(episode) >= STEPS - 1 > K and last_step(cut) == K
    assert kept == {e: [s for s in steps if s <= K] for e, steps in full.items() if any(s <= K for s in steps)}
    assert len(kept["/planner/tracking_error"]) == K + 1  # one row a step, 0..K: none lost at the cut
    assert kept_static == full_static - {e for e in full_static if e.startswith(("/viewport", "/container", "/view"))}
    in_blueprint = {ch.entity_path for ch in store_chunks(cut, "blueprint")}
    assert {f"/view/{v}" for v in view_ids(layout)} <= in_blueprint, "the cut's blueprint lacks the views expected"


def test_a_step_past_the_end_is_refused_in_one_line(episode, tmp_path):
    """Checked before any browser starts (``--chromium`` given as a harmless executable)."""
    from services.viz.screenshot import last_step

    out = subprocess.run([sys.executable, "-m", "darc.cli", "screenshot", "--rrd", str(episode), "--step", "999",
                          "--out", str(tmp_path / "x.png"), "--chromium", "true"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert out.stderr.strip() == ("darc screenshot: --step: expected a step of the recording "
                                  f"(0..{last_step(episode)}) but found 999")
    assert not (tmp_path / "x.png").exists()


def rerun_client_sends(operation: str, request: dict) -> bytes:
    """The protobuf body rerun's own viewer client sends for one operation: its gRPC request to a
    loopback socket that reads the HTTP/2 DATA frames and hangs up once the message is whole."""
    bindings = pytest.importorskip("rerun_bindings", reason="rerun-sdk without its native bindings")
    if not hasattr(bindings, "ViewerClientInternal"):
        pytest.skip("rerun-sdk without a viewer-control client (rerun_bindings.ViewerClientInternal)")
    srv = socket.create_server(("127.0.0.1", 0))
    got: list[bytes] = []

    def serve():
        conn, _ = srv.accept()
        buf = b""
        with conn:
            while (body := _grpc_body(buf)) is None:
                chunk = conn.recv(65536)
                if not chunk:
                    return
                buf += chunk
            got.append(body)

    reader = threading.Thread(target=serve, daemon=True)
    reader.start()
    with pytest.raises(ConnectionError):  # the socket hangs up instead of answering
        bindings.ViewerClientInternal(f"rerun+http://127.0.0.1:{srv.getsockname()[1]}/proxy") \
            .viewer_control(json.dumps({operation: request}))
    reader.join(timeout=30)
    srv.close()
    assert got, "rerun's client sent no whole gRPC message"
    return got[0]


def _grpc_body(buf: bytes) -> bytes | None:
    """The first gRPC message in the DATA frames of an HTTP/2 client stream (None: not yet whole)."""
    i, data = 24, b""  # after the connection preface
    while i + 9 <= len(buf):
        n, kind = int.from_bytes(buf[i:i + 3], "big"), buf[i + 3]
        if i + 9 + n > len(buf):
            break
        data += buf[i + 9:i + 9 + n] if kind == 0 else b""
        i += 9 + n
    if len(data) >= 5 and len(data) >= 5 + int.from_bytes(data[1:5], "big"):
        return data[5:5 + int.from_bytes(data[1:5], "big")]
    return None


@pytest.mark.parametrize("step", [0, 45, 150, 2**40])
def test_the_time_cursor_request_is_rerun_s_own(step):
    sent = rerun_client_sends("set_time_cursor", {"timeline": {"name": "step"}, "time": {"time": step},
                                                  "play_state": "PLAY_STATE_PAUSED"})
    assert web_control.set_time_cursor("step", step) == sent


def test_the_state_request_is_rerun_s_own():
    assert web_control.get_state() == rerun_client_sends("get_state", {})


# Responses of rerun 0.46.1's web viewer (window._handle.viewer_control) to the two requests,
# after set_time_cursor("step", 5) on the cut of a 150-step episode at step 5, fully loaded
# (darc screenshot --step 5; the state as _still_at read it after the capture).
SET_RESPONSE = bytes.fromhex(
    "32410a315265636f7264696e673a646172633a34386464636362353439323934306630393234393933383538663435363537662d"
    "3012060a0473746570180122020805")
STATE_RESPONSE = bytes.fromhex(
    "1aa4090a4b61626f75743a7265636f7264696e673f6170705f69643d64617263267265636f7264696e675f69643d343864646363"
    "62353439323934306630393234393933383538663435363537662d3012315265636f7264696e673a646172633a34386464636362"
    "353439323934306630393234393933383538663435363537662d301acc010a315265636f7264696e673a646172633a3438646463"
    "6362353439323934306630393234393933383538663435363537662d3012240a0a0a086c6f675f74696d6510031a14088afde1ab"
    "d791d8f818108ea7f4f1d791d8f81812120a060a047374657010011a021005220208051a0e0a060a047374657010011a02080522"
    "4b61626f75743a7265636f7264696e673f6170705f69643d64617263267265636f7264696e675f69643d34386464636362353439"
    "323934306630393234393933383538663435363537662d3028012218726572756e2b687474703a2f2f3132372e302e302e313a30"
    "2a700a2432663939323730662d336230652d343737342d626237322d313230376238373366386361120a54696d65536572696573"
    "1a29436f6d6d616e642076732076656c6f63697479206c696d69747320283e20313a20636c697070656429220f2f6c696d697473"
    "2f636f6d6d616e6428012a790a2436313330373438662d643038382d346566612d626463392d6436376437386336346535391202"
    "33441a4333443a20726f626f742c2068756d616e2068616e646c652c2063616e64696461746573202867686f73742061726d7329"
    "2c20666f72656361737420616e6420706c616e22062f776f726c6428012a710a2439353361363138392d353039382d343036612d"
    "616561622d376463356162376666633266120a54696d655365726965731a34537461676520636f73742c2065712e20283230293a"
    "2065275165202b2075275275202b20ceba7cceb8cc842ae28892ceb87cc2b222052f636f737428012a470a243937373736613132"
    "2d363065362d343134362d623264642d366463383735393465353464120c54657874446f63756d656e741a064c6567656e642207"
    "2f6c6567656e6428012a5f0a2462663637343137332d366362642d343333642d393539362d353338333630666162636330120a54"
    "696d655365726965731a194a6f696e742d6c696d6974206d617267696e73202864656729220e2f6c696d6974732f6d617267696e"
    "28012a780a2465306162393264302d393164302d343563382d626433322d356139616461343639346463120a54696d6553657269"
    "65731a314a2a206f66207468652063616e646964617465733a2063686f73656e20283d206d696e292c206d656469616e2c206d61"
    "78220f2f706c616e6e65722f4a5f7374617228012a6f0a2465383161366565642d356164372d343637612d396363392d66656536"
    "3866653338623666120a54696d655365726965731a20547261636b696e67206572726f72207c705f656520e2889220727c20286d"
    "6d2922172f706c616e6e65722f747261636b696e675f6572726f7228013206302e34362e31421a0a18726572756e2b687474703a"
    "2f2f3132372e302e302e313a304a203138463136323039314430334630464636663834663662356265333936333833")


def test_a_viewer_response_reads_as_cursor_at_step_k_paused():
    assert web_control.parse_set_time(SET_RESPONSE) == ("step", 5)
    state = web_control.parse_state(STATE_RESPONSE)
    (rec,) = state.recordings
    assert (rec.cursor_timeline, rec.cursor, rec.playing) == ("step", 5, False)
    assert rec.timelines["step"] == (0, 5) and not state.loading
    assert len(state.view_ids) == 7
    with pytest.raises(ValueError, match="expected a get_state response"):
        web_control.parse_state(SET_RESPONSE)
