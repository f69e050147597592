"""``darc screenshot``: a PNG of a recording's default view at one step, as Rerun's web viewer
draws it in a headless Chromium (no internet: rerun-sdk serves the web viewer on loopback).

    darc screenshot --rrd ep.rrd --step 75 --out docs/img/rerun-view.png

How: the recording is cut after the step (``rerun rrd split --timeline step``: steps 0..K and
the static data) and re-logged with the viz's blueprint (:func:`services.viz.rerun_log.blueprint`)
sent as the viz sends it, active and default (a blueprint opened beside the recording, as a
.rbl, is replaced by an empty grid once the viewer has loaded both), served over HTTP on
loopback and opened in the web viewer of ``rerun --serve-web``; Chromium runs ``--headless=new --remote-debugging-pipe`` with software WebGL
(SwiftShader) and is driven over the DevTools protocol on that pipe (JSON messages ended by NUL
on fds 3 and 4). The step is set, not waited for: through the viewer-control API of the page
(``window._handle.viewer_control``, :mod:`services.viz.web_control`) the tool waits until the
viewer holds the cut up to step K and shows the blueprint's views, puts the time cursor at K on
the ``step`` timeline with playback paused, saves the page once two captures ``--settle``
seconds apart are the same, and reads the viewer's state again: the PNG is written only if the
cursor is still at K, paused, under the blueprint's views. The plots therefore show steps 0..K
with the cursor at K, as a live session at step K does. Without Chromium it says so and exits 1.
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import functools
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from services.viz import web_control
from services.viz.rerun_log import blueprint
from services.viz.viewer import free_port, rerun_cli, serve_web, web_url

SETTLED = 0.005
"""Two captures differing in fewer pixels than this fraction are the same view (the software
rasteriser does not draw every frame to the pixel)."""
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
LOADED_JS = "(() => { const s = document.getElementById('loading_screen'); " \
            "return !!s && s.classList.contains('hidden') && !!document.querySelector('canvas') && !!window._handle; })()"
CONTROL_JS = ("window._handle.viewer_control(Uint8Array.from(atob({b64}), c => c.charCodeAt(0)))"
              ".then(r => btoa(Array.from(r, b => String.fromCharCode(b)).join('')), e => 'error: ' + e.message)")
"""One viewer-control request (base64 in) to the page; its response, base64 (or 'error: ...')."""
TIMELINE = "step"


PANICKED_JS = "!!(window._handle && window._handle.has_panicked())"
PANIC_MESSAGE_JS = "String(window._handle.panic_message())"


class ScreenshotError(RuntimeError):
    """What went wrong, as one line for the user."""


def find_browser(given: str | None = None) -> str:
    """The Chromium to drive: ``given``, else the first of :data:`BROWSERS` on PATH."""
    if given:
        if shutil.which(given) is None:
            raise ScreenshotError(f"--chromium: expected an executable but found {given!r}")
        return shutil.which(given)
    for name in BROWSERS:
        if shutil.which(name):
            return shutil.which(name)
    raise ScreenshotError(f"no Chromium found (looked for {', '.join(BROWSERS)} on PATH); install it "
                          "(Debian: apt-get install -y chromium) or pass --chromium PATH")


def _above(fd: int, low: int) -> int:
    """A close-on-exec copy of ``fd`` numbered >= low; ``fd`` closed."""
    new = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, low)
    os.close(fd)
    return new


class DevTools:
    """The DevTools protocol over Chromium's ``--remote-debugging-pipe`` (fds 3 in, 4 out)."""

    def __init__(self, browser: str, width: int, height: int, profile: str):
        to_child, self._w = os.pipe()
        self._r, from_child = os.pipe()
        # the child's ends above fd 9, so that dup2 onto 3 and 4 never meets itself
        to_child, from_child = (_above(fd, 10) for fd in (to_child, from_child))

        def fds():  # the child reads commands on fd 3 and writes replies on fd 4
            os.dup2(to_child, 3)
            os.dup2(from_child, 4)

        args = [browser, "--headless=new", "--no-sandbox", "--remote-debugging-pipe", "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader", "--hide-scrollbars", "--mute-audio", "--no-first-run",
                f"--user-data-dir={profile}", f"--window-size={width},{height}", "about:blank"]
        # close_fds=False: fds 3 and 4 are made after the close; Python's own fds are close-on-exec
        self.proc = subprocess.Popen(args, preexec_fn=fds, close_fds=False, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_child)
        os.close(from_child)
        self._buf, self._id, self.session = b"", 0, None

    def call(self, method: str, timeout: float = 90.0, **params) -> dict:
        """Send one command (to the attached page once :attr:`session` is set); its result."""
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if self.session and not method.startswith("Target."):
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout
        while True:
            reply = self._read(end - time.monotonic())
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise ScreenshotError(f"chromium: {method}: {reply['error'].get('message')}")
                return reply.get("result", {})

    def _read(self, timeout: float) -> dict:
        while b"\0" not in self._buf:
            if timeout <= 0 or not select.select([self._r], [], [], timeout)[0]:
                raise ScreenshotError("chromium: no reply on the DevTools pipe in time")
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise ScreenshotError("chromium exited (DevTools pipe closed)")
            self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def open_page(self, url: str, width: int, height: int) -> None:
        page = next(t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        self.call("Page.navigate", url=url)

    def evaluate(self, js: str, wait: bool = False):
        """The value of ``js`` in the page (of the promise it returns when ``wait``)."""
        return self.call("Runtime.evaluate", expression=js, returnByValue=True, awaitPromise=wait) \
            .get("result", {}).get("value")

    def control(self, request: bytes) -> bytes:
        """The web viewer's response to one encoded viewer-control request."""
        reply = self.evaluate(CONTROL_JS.format(b64=json.dumps(base64.b64encode(request).decode())), wait=True)
        if not isinstance(reply, str) or reply.startswith("error: "):
            raise ScreenshotError(f"the web viewer's viewer_control: {reply}")
        return base64.b64decode(reply)

    def png(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png", timeout=240)["data"])

    def close(self) -> None:
        for fd in (self._r, self._w):
            os.close(fd)
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _wait_port(port: int, proc: subprocess.Popen, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace").strip().splitlines() if proc.stderr else []
            raise ScreenshotError(f"rerun --serve-web exited with code {proc.returncode}: {err[-1] if err else ''}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)  # a tool, not a test: polls the port the server opens
    raise ScreenshotError(f"rerun --serve-web: port {port} not open within {timeout:.0f} s")


def changed_fraction(a: bytes, b: bytes) -> float:
    """Fraction of pixels that differ between two PNG captures (1.0 when the sizes differ)."""
    import io

    from PIL import Image, ImageChops

    ia, ib = (Image.open(io.BytesIO(x)).convert("RGB") for x in (a, b))
    if ia.size != ib.size:
        return 1.0
    diff = ImageChops.difference(ia, ib).convert("L").point(lambda v: 255 if v > 16 else 0)
    return diff.histogram()[255] / (ia.size[0] * ia.size[1])


def ui_drawn(png: bytes, at_least: float = 0.03) -> bool:
    """Whether a capture shows the viewer's UI (panels, plots, text) rather than its loading
    logo: more than ``at_least`` of the pixels away from the page's dominant grey level
    (the loading screen: 0.5 %; the view: 7-9 %)."""
    import io

    from PIL import Image

    hist = Image.open(io.BytesIO(png)).convert("L").histogram()
    mode = max(range(256), key=hist.__getitem__)
    return sum(n for v, n in enumerate(hist) if abs(v - mode) > 16) > at_least * sum(hist)


def _poll(dt: DevTools, end: float, what: str, ready, timeout: float):
    """Poll the page every 0.5 s until ``ready(dt)`` gives a value (not None); that value."""
    while True:
        if dt.evaluate(PANICKED_JS):
            raise ScreenshotError(f"the web viewer crashed: {dt.evaluate(PANIC_MESSAGE_JS)}")
        got = ready(dt)
        if got is not None:
            return got
        if time.monotonic() > end:
            raise ScreenshotError(f"the web viewer {what} within {timeout:.0f} s (try a larger --timeout)")
        time.sleep(0.5)  # a tool, not a test: the page offers no event to wait on


def _recording(state: web_control.State) -> web_control.Recording | None:
    recs = [r for r in state.recordings if r.store_id.startswith("Recording:")]
    return recs[0] if len(recs) == 1 else None


def _holds(step: int, views: set[str]):
    """``ready`` for :func:`_poll`: the viewer's recording, once it holds the data up to ``step``
    on the step timeline, loads nothing more and shows the blueprint's ``views``."""
    said = [""]

    def ready(dt: DevTools):
        state = web_control.parse_state(dt.control(web_control.get_state()))
        rec = _recording(state)
        last = rec.timelines.get(TIMELINE, (None, None))[1] if rec else None
        held = f"{TIMELINE} 0..{last}" if last is not None else f"no {TIMELINE} yet"
        news = (f"darc screenshot: the viewer holds {held} of 0..{step}, "
                f"{len(state.view_ids & views)} of {len(views)} views, {len(state.loading)} sources loading")
        if news != said[0]:  # progress, once per change
            print(news, file=sys.stderr)
            said[0] = news
        return rec if last == step and state.view_ids == views and not state.loading else None
    return ready


def _pin(dt: DevTools, step: int) -> None:
    """The time cursor at ``step`` on the step timeline, playback paused (as the viewer says)."""
    at = web_control.parse_set_time(dt.control(web_control.set_time_cursor(TIMELINE, step)))
    if at != (TIMELINE, step):
        raise ScreenshotError(f"the web viewer put its time cursor at {at[0]} {at[1]}, expected {TIMELINE} {step}")


def _still_at(dt: DevTools, step: int, views: set[str]) -> None:
    """Raise unless the viewer's cursor is at ``step``, paused, under the blueprint's ``views``."""
    state = web_control.parse_state(dt.control(web_control.get_state()))
    rec = _recording(state)
    found = (rec.cursor_timeline, rec.cursor, "playing" if rec.playing else "paused") if rec else None
    if found != (TIMELINE, step, "paused") or state.view_ids != views:
        raise ScreenshotError(f"after the capture the viewer was at {found} with {len(state.view_ids & views)} of "
                              f"{len(views)} blueprint views, expected ({TIMELINE!r}, {step}, 'paused') with all")


def _settled(dt: DevTools, settle: float, end: float, timeout: float, last_png: list) -> bytes:
    """The page once two captures ``settle`` s apart differ in under :data:`SETTLED` of their
    pixels and show the UI; ``last_png`` keeps the newest two captures (for a timeout)."""
    last = dt.png()

    def ready(dt: DevTools):
        nonlocal last
        time.sleep(settle)
        now = dt.png()
        last_png[:] = [now, last]
        changed, last = changed_fraction(now, last), now
        print(f"darc screenshot: {100 * changed:.2f} % of the pixels changed in {settle:g} s", file=sys.stderr)
        return now if changed < SETTLED and ui_drawn(now) else None
    return _poll(dt, end, "view did not settle", ready, timeout)


def view_ids(bp) -> set[str]:
    """The ids of every view in blueprint ``bp`` (its containers walked)."""
    from rerun.blueprint.api import Container

    ids, todo = set(), [bp.root_container]
    while todo:
        item = todo.pop()
        if isinstance(item, Container):
            todo.extend(item.contents)
        else:
            ids.add(str(item.id))
    return ids


def last_step(rrd: Path) -> int | None:
    """The last time on the step timeline of recording ``rrd`` (None: no data on it)."""
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    last = None
    for chunk in RrdReader(rrd).stream().to_chunks():
        if TIMELINE in chunk.timeline_names and chunk.num_rows:
            top = pc.max(chunk.to_record_batch().column(TIMELINE)).as_py()
            last = top if last is None else max(last, top)
    return last


def cut_at(rrd: Path, step: int, out_dir: Path, layout) -> Path:
    """``out_dir/cut.rrd``: the recording ``rrd`` up to ``step`` (steps 0..step and the static
    data, by ``rerun rrd split``), re-logged with blueprint ``layout`` sent as the viz sends it
    (active and default), so that the viewer keeps that layout once the file is in."""
    import rerun as rr
    from rerun.chunk import RrdReader

    cli = rerun_cli()
    if cli is None:
        raise ScreenshotError("no 'rerun' command (pip install rerun-sdk)")
    res = subprocess.run([cli, "rrd", "split", "--output-dir", str(out_dir), "--timeline", TIMELINE, "--time",
                          str(step + 1), str(rrd)], capture_output=True, text=True, env={**os.environ, "CI": "1"})
    parts = sorted(out_dir.glob("*.rrd"), key=lambda p: p.stat().st_mtime)
    first = [p for p in parts if "_0__" in p.name or p.name.endswith("_0.rrd")] or parts[:1]
    if res.returncode != 0 or not first:
        msg = (res.stderr.strip().splitlines() or ["no output"])[-1]
        raise ScreenshotError(f"rerun rrd split of {rrd} at step {step}: {msg}")
    reader = RrdReader(first[0])
    store = reader.recordings()[0]
    out = out_dir / "cut.rrd"
    rec = rr.RecordingStream(store.application_id, recording_id=store.recording_id)
    rec.save(out)
    rec.send_blueprint(layout, make_active=True, make_default=True)
    # the split carries the blueprint's chunks as entities of the recording: not re-logged
    rec.send_chunks(reader.stream(store=store).drop(content=[f"{root}/**" for root in BLUEPRINT_ROOTS]))
    rec.flush()
    rec.disconnect()
    return out


BLUEPRINT_ROOTS = ("/viewport", "/time_panel", "/blueprint_panel", "/selection_panel", "/top_panel", "/view",
                   "/container")


class _Files(SimpleHTTPRequestHandler):
    """Files of one folder over HTTP, readable by the web viewer's page on another port."""

    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args):
        pass


def screenshot(rrd: str, step: int, out: str, width: int = 1600, height: int = 1000, settle: float = 3.0,
               timeout: float = 300.0, browser: str | None = None) -> Path:
    """Write ``out`` (PNG): the default view of recording ``rrd`` at ``step``."""
    chrome = find_browser(browser)
    if not Path(rrd).is_file():
        raise ScreenshotError(f"--rrd: expected a recording file but found no file {rrd!r}")
    if step < 0:
        raise ScreenshotError(f"--step: expected a step >= 0 but found {step}")
    work = Path(tempfile.mkdtemp(prefix="darc-screenshot-"))
    web, grpc = free_port(), free_port()
    files = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Files, directory=str(work)))
    threading.Thread(target=files.serve_forever, daemon=True).start()
    server, dt, last = None, None, []
    end = time.monotonic() + timeout
    try:
        layout = blueprint()
        views = view_ids(layout)
        part = cut_at(Path(rrd).resolve(), step, work, layout)
        top = last_step(part)
        if top != step:
            raise ScreenshotError(f"--step: expected a step of the recording (0..{top}) but found {step}")
        server = serve_web(web, grpc)
        _wait_port(web, server, 30.0)
        dt = DevTools(chrome, width, height, str(work / "profile"))
        at = f"http://127.0.0.1:{files.server_address[1]}"
        dt.open_page(web_url(web, f"{at}/{part.name}"), width, height)
        _poll(dt, end, "did not load", lambda d: d.evaluate(LOADED_JS) or None, timeout)
        _poll(dt, end, f"did not hold the recording up to step {step}", _holds(step, views), timeout)
        _pin(dt, step)
        png = _settled(dt, settle, end, timeout, last)
        _still_at(dt, step, views)
    except (ScreenshotError, KeyboardInterrupt):
        if last:  # the last two captures when it gave up, for a look
            Path(out).with_suffix(".unsettled.png").write_bytes(last[0])
            Path(out).with_suffix(".unsettled-before.png").write_bytes(last[1])
        raise
    finally:
        if dt is not None:
            dt.close()
        if server is not None:
            os.killpg(server.pid, signal.SIGTERM)  # its group: the rerun wrapper and the server it starts
            server.wait()
        files.shutdown()
        shutil.rmtree(work, ignore_errors=True)
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png)
    return path


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rrd", required=True, metavar="FILE.rrd", help="the recording (darc up --record FILE.rrd)")
    p.add_argument("--step", type=int, required=True, help="the step the time cursor is put at")
    p.add_argument("--out", required=True, metavar="FILE.png", help="where to write the PNG")
    p.add_argument("--size", default="1600x1000", help="page size WIDTHxHEIGHT in pixels (default 1600x1000)")
    p.add_argument("--settle", type=float, default=3.0, help="seconds between the two equal captures (default 3)")
    p.add_argument("--timeout", type=float, default=300.0, help="give up after this many seconds (default 300)")
    p.add_argument("--chromium", default=None, metavar="PATH", help="the Chromium to use (default: chromium on PATH)")


def run(args: argparse.Namespace) -> int:
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"darc screenshot: --size: expected WIDTHxHEIGHT (e.g. 1600x1000) but found {args.size!r}", file=sys.stderr)
        return 2
    try:
        path = screenshot(args.rrd, args.step, args.out, w, h, args.settle, args.timeout, args.chromium)
    except ScreenshotError as exc:
        print(f"darc screenshot: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("darc screenshot: interrupted", file=sys.stderr)
        return 130
    print(f"wrote {path} (step {args.step} of {args.rrd}, {w}x{h})")
    return 0
