"""The browser receiver's page in headless Chromium (web/static/, issue 15 parts 3-4).

``facecast serve MODEL CORPUS --clip NAME --bind EP --loop --kbps 2 --websocket PORT`` on
the synthetic talker, then http://127.0.0.1:PORT/: ``#stats`` must show frames increasing
at about the stream's rate and the model id the stream names; a publisher restart (a new
process, a new session, on the same port) must leave it playing. Then a WebSocket server
of the test's own sends hostile messages beside a good stream (oversized, malformed, a
model whose hash does not match its id, a pts jump of 2^34): the page must keep running,
each counted. Needs Debian's chromium and playwright (skipped when either is missing).
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

websockets = pytest.importorskip("websockets", reason="the optional extra 'web' is not installed")

from websockets.asyncio.server import serve                         # noqa: E402
from websockets.datastructures import Headers                       # noqa: E402
from websockets.http11 import Response                              # noqa: E402

from facecast.net import wire                                       # noqa: E402
from facecast.net.loopback import encode, moving_params             # noqa: E402
from facecast.web.server import read_static                         # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--use-gl=angle", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader"]
RATE = 25


def chromium(*extra_args: str):
    """Headless Chromium (software GL) with ``extra_args``, for a module's ``browser`` fixture."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (Debian's chromium, installed by .ci/run)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=[*ARGS, *extra_args])
        yield b
        b.close()


@pytest.fixture(scope="module")
def browser():
    yield from chromium()


class Page:
    """One page of the receiver; ``stats()`` is #stats parsed."""

    def __init__(self, browser, url: str):
        self.page = browser.new_page()
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.set_default_timeout(30_000)
        self.page.goto(url)

    def stats(self) -> dict:
        return json.loads(self.page.text_content("#stats") or "{}")

    def wait(self, check, timeout: float = 30.0, what: str = "") -> dict:
        end = time.monotonic() + timeout
        while True:
            s = self.stats()
            if check(s):
                return s
            if time.monotonic() > end:
                raise AssertionError(f"page: {what or 'condition'} not met in {timeout} s; stats {s}")
            time.sleep(0.25)

    def close(self) -> None:
        self.page.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------- facecast serve

class Serve:
    """``facecast serve ... --websocket PORT`` in a subprocess; ``start`` is its first line."""

    def __init__(self, model: Path, corpus: Path, port: int, tmp: Path):
        self.err = tmp / f"serve-{time.monotonic_ns()}.stderr"
        with open(self.err, "wb") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "facecast", "serve", str(model), str(corpus), "--clip", "syn003",
                 "--bind", "tcp://127.0.0.1:*", "--loop", "--kbps", "2", "--websocket", str(port)],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        end = time.monotonic() + 120
        while time.monotonic() < end:
            text = self.err.read_text(errors="replace")
            if '"page": ' in text:
                self.start = json.loads(text.splitlines()[0])
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        self.stop()
        raise AssertionError("facecast serve did not start:\n" + self.err.read_text(errors="replace")[-3000:])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def test_the_page_plays_the_stream_and_goes_on_after_a_publisher_restart(browser, model_file,
                                                                        synthetic_root, tmp_path):
    port = free_port()
    first = Serve(model_file, synthetic_root, port, tmp_path)
    page = None
    try:
        assert first.start["page"] == f"http://127.0.0.1:{port}/"
        page = Page(browser, first.start["page"])
        s = page.wait(lambda s: s.get("frames", 0) > 10, 60, "first frames")
        assert s["model_id"] == first.start["model_id"]        # the codec model the stream names
        assert s["model_loaded"] and s["renderer"] in ("webgl2", "2d")
        t0, f0 = time.monotonic(), s["frames"]
        time.sleep(4)
        s = page.stats()
        fps = (s["frames"] - f0) / (time.monotonic() - t0)
        assert 0.6 * RATE <= fps <= 1.2 * RATE, s               # near the stream's 25 fps (a loaded machine)
        assert s["kbps"] > 0 and s["wire_kbps"] >= s["kbps"]
        assert s["latency_ms_p50"] is not None and s["dropped_messages"] == 0
        first.stop()
        session = s["session"]
        second = Serve(model_file, synthetic_root, port, tmp_path)       # a restart, same port
        try:
            s = page.wait(lambda s: s["session"] not in (None, session) and s["state"] == "playing", 60,
                          "the new session")
            f1 = s["frames"]
            time.sleep(2)
            s = page.stats()
            assert s["frames"] > f1 + 20, s
            assert s["reconnects"] >= 1 and s["sessions"] >= 2 and s["model_id"] == second.start["model_id"]
        finally:
            second.stop()
        assert not page.errors, page.errors
    finally:
        first.stop()
        if page is not None:
            page.close()


# ---------------------------------------------------------------- a hostile server of our own

class HostileServer:
    """The page's files and ``models`` (id -> bytes) over HTTP, and at /stream a WebSocket
    that plays ``script(ws)`` to every client (an async function)."""

    def __init__(self, models: dict[str, bytes], script):
        self.static = read_static()
        self.models, self.script = models, script
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.done = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        assert self.ready.wait(10)
        self.url = f"http://127.0.0.1:{self.port}/"

    def _reply(self, status: int, body: bytes, kind: str) -> Response:
        headers = Headers()
        headers["Content-Type"] = kind
        headers["Content-Length"] = str(len(body))
        return Response(status, "OK" if status == 200 else "Not Found", headers, body)

    def _http(self, conn, request):
        path = request.path.split("?")[0]
        if path == "/stream":
            return None
        if path == "/":
            path = "/static/index.html"
        if path.startswith("/static/") and path[8:] in self.static:
            data, kind, _ = self.static[path[8:]]
            return self._reply(200, data, kind)
        if path.startswith("/models/") and path[8:] in self.models:
            return self._reply(200, self.models[path[8:]], "application/octet-stream")
        return self._reply(404, b"no", "text/plain")

    async def _handler(self, ws):
        try:
            await self.script(ws)
            await ws.wait_closed()
        except websockets.ConnectionClosed:
            pass

    def _run(self):
        async def main():
            self.done = asyncio.Event()
            async with serve(self._handler, "127.0.0.1", 0, process_request=self._http, max_size=None,
                             compression=None) as server:
                self.port = server.sockets[0].getsockname()[1]
                self.ready.set()
                await self.done.wait()
        self.loop.run_until_complete(main())

    def close(self):
        self.loop.call_soon_threadsafe(self.done.set)
        self.thread.join(10)


@pytest.fixture(scope="module")
def good_stream(loaded, model_file):
    """(model id, model file bytes, stream header bytes, packets) of a 50-frame stream."""
    pose, c = moving_params(loaded, 50, seed=5)
    header, packets = encode(loaded, pose, c, kbps=4.0, intra_seconds=0.2)
    return loaded.model_id, model_file.read_bytes(), header.to_bytes(), [bytes(p) for p in packets]


def stream_script(stream, *, session=7, loops=40, offsets=None, extra=None, header_every=None):
    """An async script sending ``stream`` in real time, ``loops`` times (pts offset
    ``offsets(loop)``, default the stream's length a loop); ``extra(loop, k)`` gives hostile
    messages to send before packet ``k`` of a loop."""
    _, _, header, packets = stream
    periods = len(packets)          # one frame a packet

    async def script(ws):
        counter = 0
        clock = asyncio.get_running_loop().time
        start = clock()
        await ws.send(wire.header_message(session, header, {"max_delay_ms": 0})[0])
        for loop in range(loops):
            offset = offsets(loop) if offsets else loop * periods
            for k, packet in enumerate(packets):
                for bad in (extra(loop, k) if extra else ()):
                    await ws.send(bad)
                if header_every and k == 0 and loop % header_every == header_every - 1:
                    await ws.send(wire.header_message(session, header, {}, counter)[0])
                now_ms = time.time_ns() // 1_000_000
                await ws.send(wire.packet_message(counter, now_ms, [packet], offset)[0])
                counter += 1
                await asyncio.sleep(max(0.0, start + counter / RATE - clock()))   # paced by the clock
        await ws.send(wire.end_message(session)[0])

    return script


def run_hostile(browser, models, script, check, what, playing=True) -> tuple[dict, str]:
    """Serve ``script`` to a page until ``check(stats)``; then the page must still read the
    stream (and, if ``playing``, draw frames) a second later. (stats, the page's error line)."""
    server = HostileServer(models, script)
    page = Page(browser, server.url)
    try:
        s = page.wait(check, 40, what)
        time.sleep(1.0)
        later = page.stats()
        assert later["messages"] > s["messages"], later          # it goes on reading
        if playing:                                              # and drawing the stream,
            drawn = later["frames"] - s["frames"]                # not guesses at it
            assert drawn > 10, later
            assert later["concealed_frames"] - s["concealed_frames"] <= drawn / 2, (s, later)
        assert later["internal_errors"] == 0 and later["page_errors"] == 0, later
        assert not page.errors, page.errors
        return later, page.page.text_content("#error") or ""
    finally:
        page.close()
        server.close()


def test_oversized_messages_are_dropped_and_the_page_plays_on(browser, good_stream):
    ident, data, _, _ = good_stream

    def extra(loop, k):
        return [b"\xf2\x80" + bytes(wire.MAX_MESSAGE_BYTES)] if k % 10 == 0 else []

    s, _ = run_hostile(browser, {ident: data}, stream_script(good_stream, extra=extra),
                       lambda s: s["dropped_messages"] >= 5 and s["frames"] > 40, "oversized dropped, frames on")
    assert s["malformed"] >= 5 and s["state"] == "playing"


def test_malformed_messages_are_dropped_and_the_page_plays_on(browser, good_stream):
    ident, data, header, packets = good_stream
    rng = random.Random(3)

    def extra(loop, k):
        if k % 3:
            return []
        good = wire.packet_message(0, 0, [packets[k]], 0)[0]
        return [rng.randbytes(rng.randrange(0, 40)),                       # garbage
                good[:rng.randrange(1, 6)],                                 # cut short
                b"\xf2" + bytes([rng.choice([0x00, 0x3f, 0x90, 0xc1, 0x4f])]) + rng.randbytes(20),
                wire.header_message(9, header)[0][:-3],                     # a HEADER cut short
                "a text message",                                           # the stream has none
                b"FCNW" + bytes(28)]                                        # version 1

    s, _ = run_hostile(browser, {ident: data}, stream_script(good_stream, extra=extra),
                       lambda s: s["dropped_messages"] >= 30 and s["frames"] > 40, "malformed dropped, frames on")
    assert s["text_messages"] >= 1 and s["state"] == "playing"


def test_a_model_whose_hash_does_not_match_its_id_is_refused_and_the_page_runs_on(browser, good_stream):
    ident, data, _, _ = good_stream
    corrupt = bytearray(data)
    corrupt[len(corrupt) // 2] ^= 0x40                 # one bit: the SHA-256 no longer matches
    s, shown = run_hostile(browser, {ident: bytes(corrupt)}, stream_script(good_stream),
                           lambda s: s["state"] == "model refused", "the model refused", playing=False)
    assert "hash mismatch" in s["model_error"] and ident in s["model_error"], s
    assert s["frames"] == 0 and s["model_loaded"] is False and s["model_fetches"] == 1
    assert "refused" in shown and "hash mismatch" in shown      # shown to the viewer too


def test_a_pts_jump_of_2_to_the_34_reanchors_and_the_page_plays_on(browser, good_stream):
    ident, data, _, packets = good_stream
    jump = 1 << 34

    def offsets(loop):
        return loop * len(packets) + (jump if loop >= 2 else 0)

    s, _ = run_hostile(browser, {ident: data}, stream_script(good_stream, offsets=offsets),
                       lambda s: s["reanchored_gaps"] >= 1 and s["frames"] > 200, "the jump, then frames")
    assert s["state"] == "playing" and s["reanchored_gaps"] == 1
