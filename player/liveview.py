"""The live view: the rebuilt face in an ordinary browser, served on 127.0.0.1 only.

``GET /`` is a page with the picture (an MJPEG stream, ``multipart/x-mixed-replace``,
which every mainstream browser shows in an ``<img>``) and the stream's state
(model, bitrate, loss, latency), refreshed from ``GET /state.json`` twice a
second. ``GET /frame.jpg`` is the latest frame alone. The server runs in
daemon threads and never blocks the player: each client waits for the newest
frame, and a slow client skips frames instead of queueing them.

Against hostile clients (issue 17): only GET (and HEAD) of those four paths is
served, anything else is a status line (404, 501, ...) and the connection closed;
every socket read or write waits at most ``REQUEST_TIMEOUT`` (10 s), the request
line and headers must arrive within ``REQUEST_DEADLINE`` (30 s) of the connection;
at most ``MAX_CONNECTIONS`` (64) connections are served at once and at most
``MAX_STREAMS`` (16) of them may be MJPEG streams, more are answered 503; an error
in a handler is one line on stderr, never a traceback.
"""

from __future__ import annotations

import io
import json
import math
import select
import socket
import struct
import sys
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np

from facecast.http import BoundedServer, DeadlineReader
from facecast.errors import FacecastError

__all__ = ["LiveView", "LiveViewError", "REQUEST_TIMEOUT", "REQUEST_DEADLINE", "MAX_CONNECTIONS",
           "MAX_STREAMS"]

BOUNDARY = "facecastframe"
REQUEST_TIMEOUT = 10.0       # seconds any one socket read or write may wait
REQUEST_DEADLINE = 30.0      # seconds from the connection for the request line and headers
MAX_CONNECTIONS = 64         # connections served at once; more are answered 503
MAX_STREAMS = 16             # of which MJPEG streams (each holds its connection while it plays)
PATHS = ("/", "/index.html", "/state.json", "/frame.jpg", "/stream.mjpg", "/audio.pcm")
# The sound (spec/wire.md "Audio"): the newest chunks the player handed over, for the page's
# WebAudio to fetch (``GET /audio.pcm?after=SEQ``): at most this many (3 s of 20 ms chunks).
MAX_AUDIO_CHUNKS = 150

_BUSY = (b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: 5\r\n"
         b"Connection: close\r\n\r\nbusy\n")

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>facecast live</title>
<style>
body { font: 14px system-ui, sans-serif; background: #222; color: #eee; margin: 1em; }
#face { image-rendering: auto; background: #444; display: block; min-width: 160px; min-height: 128px; }
table { border-collapse: collapse; margin-top: .6em; }
td { padding: 2px 10px 2px 0; } td:first-child { color: #aaa; }
</style></head><body>
<h1 style="font-size:16px">facecast: live view</h1>
<img id="face" src="/stream.mjpg" alt="the rebuilt face">
<table id="state"><tbody></tbody></table>
<button id="sound">sound: off (click to hear it)</button>
<script>
const rows = [["model", "model"], ["state", "state"], ["frames", "frames"], ["fps", "fps"],
  ["bitrate (kbit/s)", "kbps"], ["lost packets", "lost_packets"], ["concealed frames", "concealed_frames"],
  ["malformed messages", "malformed"], ["latency p50 (ms)", "latency_ms_p50"],
  ["latency p99 (ms)", "latency_ms_p99"], ["interpolation", "interp"]];
async function refresh() {
  try {
    const s = await (await fetch("/state.json", {cache: "no-store"})).json();
    const body = document.querySelector("#state tbody");
    body.innerHTML = "";
    for (const [label, key] of rows) {
      const tr = document.createElement("tr");
      tr.innerHTML = "<td></td><td></td>";
      tr.children[0].textContent = label;
      tr.children[1].textContent = s[key] === undefined || s[key] === null ? "-" : String(s[key]);
      tr.children[1].id = "state-" + key;
      body.appendChild(tr);
    }
  } catch (e) { /* the player stopped: keep the last state */ }
}
setInterval(refresh, 500); refresh();
// The sound (when the stream has some): PCM chunks from /audio.pcm, each played through
// WebAudio at the time the player said it is due (it hands them over ~100 ms ahead), one
// after the other; a browser starts sound only after a click, hence the button.
let audioCtx = null, audioSeq = 0, playHead = 0;
async function pollAudio() {
  try {
    const buf = await (await fetch("/audio.pcm?after=" + audioSeq, {cache: "no-store"})).arrayBuffer();
    const dv = new DataView(buf);
    if (buf.byteLength >= 8) {
      audioSeq = dv.getUint32(0, true);
      const n = dv.getUint32(4, true);
      let off = 8;
      for (let i = 0; i < n && off + 8 <= buf.byteLength; i++) {
        const until = dv.getFloat32(off, true), len = dv.getUint32(off + 4, true);
        off += 8;
        if (off + 2 * len > buf.byteLength) break;
        const pcm = new Int16Array(buf.slice(off, off + 2 * len));
        off += 2 * len;
        if (until < -0.1 || len === 0) continue;           // too late to be in step: not played
        const ab = audioCtx.createBuffer(1, len, 48000), ch = ab.getChannelData(0);
        for (let j = 0; j < len; j++) ch[j] = pcm[j] / 32768;
        const src = audioCtx.createBufferSource();
        src.buffer = ab; src.connect(audioCtx.destination);
        let at = audioCtx.currentTime + Math.max(until, 0);
        if (Math.abs(at - playHead) < 0.01) at = playHead;   // back to back, no click
        src.start(Math.max(at, audioCtx.currentTime));
        playHead = at + len / 48000;
      }
    }
  } catch (e) { /* the player stopped */ }
  setTimeout(pollAudio, 40);
}
document.querySelector("#sound").onclick = () => {
  if (audioCtx) return;
  audioCtx = new AudioContext({sampleRate: 48000});
  document.querySelector("#sound").textContent = "sound: on";
  fetch("/audio.pcm?after=0", {cache: "no-store"}).then(r => r.arrayBuffer()).then(b => {
    if (b.byteLength >= 8) audioSeq = new DataView(b).getUint32(0, true);   // from now on
    pollAudio();
  });
};
</script></body></html>
"""


class LiveViewError(FacecastError, OSError):
    """The live view's port cannot be opened."""


def _log(text: str) -> None:
    try:
        print(f"facecast: live view: {text}", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


class _Handler(BaseHTTPRequestHandler):
    """One request to the live view (``self.server.view`` is the LiveView)."""

    server_version = "facecast-liveview/1"
    # an unparsable request line is answered with a status line, not as HTTP/0.9
    default_request_version = "HTTP/1.0"
    timeout = REQUEST_TIMEOUT

    def log_message(self, *args):      # keep the player's stderr for the player
        pass

    def setup(self):
        super().setup()
        self.rfile.close()
        self.rfile = io.BufferedReader(DeadlineReader(
            self.connection, time.monotonic() + REQUEST_DEADLINE, REQUEST_TIMEOUT))
        self._head = False

    def handle(self):
        try:
            super().handle()
        except (OSError, ValueError):   # the client went away, stalled or sent nonsense
            self.close_connection = True
        except Exception as exc:  # noqa: BLE001 - the last resort: one line, never a traceback
            self.close_connection = True
            _log(f"{type(exc).__name__} on {(getattr(self, 'path', '') or '-')[:100]!r}: {exc}")

    def finish(self):
        try:
            super().finish()
        except OSError:
            pass

    def send_response(self, code, message=None):
        self.connection.settimeout(REQUEST_TIMEOUT)    # the reader may have shortened it
        super().send_response(code, message)

    def send_response_only(self, code, message=None):
        # Every answer has a status line and headers, even to a request line that
        # says HTTP/0.9 (http.server would send a bare body).
        if self.request_version == "HTTP/0.9":
            self.request_version = "HTTP/1.0"
        super().send_response_only(code, message)

    def do_HEAD(self):
        self._head = True
        self.do_GET()

    def do_GET(self):
        path = self.path.split("?")[0]
        if path not in PATHS:
            self._send(404, "text/plain", b"not found")
        elif path in ("/", "/index.html"):
            self._send(200, "text/html; charset=utf-8", PAGE.encode())
        elif path == "/state.json":
            with self.server.view._cond:
                body = json.dumps(self.server.view._state).encode()
            self._send(200, "application/json", body)
        elif path == "/audio.pcm":
            self._send(200, "application/octet-stream", self.server.view.audio_after(self.path))
        elif path == "/frame.jpg":
            with self.server.view._cond:
                jpeg = self.server.view._jpeg
            if jpeg is None:
                self._send(503, "text/plain", b"no frame yet")
            else:
                self._send(200, "image/jpeg", jpeg)
        elif self._head:
            self._send(200, f"multipart/x-mixed-replace; boundary={BOUNDARY}", b"")
        elif not self.server.view._streams.acquire(blocking=False):
            self._send(503, "text/plain", b"too many live streams\n")
        else:
            try:
                self._stream()
            finally:
                self.server.view._streams.release()

    def _send(self, code, kind, body):
        self.close_connection = True
        self.send_response(code)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        if not self._head:
            self.wfile.write(body)

    def _gone(self) -> bool:
        """The client closed its side (a viewer that left while no frame came)."""
        try:
            if not select.select([self.connection], [], [], 0)[0]:
                return False
            return self.connection.recv(1, socket.MSG_PEEK) == b""
        except (OSError, ValueError):
            return True

    def _stream(self):
        self.close_connection = True
        self.send_response(200)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        seen = -1
        try:
            while True:
                with self.server.view._cond:
                    self.server.view._cond.wait_for(lambda: self.server.view._serial != seen or self.server.view._closed, timeout=1.0)
                    if self.server.view._closed:
                        return
                    fresh = self.server.view._serial != seen and self.server.view._jpeg is not None
                    if fresh:
                        seen, jpeg = self.server.view._serial, self.server.view._jpeg
                if not fresh:
                    if self._gone():             # no frame to send: has the client left?
                        return
                    continue
                self.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                                 f"Content-Length: {len(jpeg)}\r\n\r\n".encode() + jpeg + b"\r\n")
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, OSError):
            return


class LiveView:
    """An HTTP server on 127.0.0.1:``port`` (0: any free port; see ``.port``).

    ``label`` names the option that asked for it in the error (default ``--view PORT``).
    """

    def __init__(self, port: int = 0, quality: int = 85, label: str | None = None):
        self._cond = threading.Condition()
        self._jpeg: bytes | None = None
        self._serial = 0
        self._state: dict = {"state": "waiting for the stream"}
        self._closed = False
        self._audio: deque = deque(maxlen=MAX_AUDIO_CHUNKS)     # (sequence number, due, PCM bytes)
        self._audio_seq = 0
        self.quality = quality
        self._slots = threading.BoundedSemaphore(MAX_CONNECTIONS)
        self._streams = threading.BoundedSemaphore(MAX_STREAMS)
        try:
            self._server = BoundedServer(("127.0.0.1", port), _Handler, MAX_CONNECTIONS, _BUSY, _log,
                                         log_os_errors=False)
        except OSError as exc:
            label = label or f"--view {port}"
            raise LiveViewError(f"{label}: cannot listen on 127.0.0.1:{port}: {exc.strerror or exc}") from None
        self._server.view = self
        self.port = self._server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/"
        self._thread = threading.Thread(target=self._server.serve_forever, name="facecast-liveview",
                                        daemon=True)
        self._thread.start()

    def update(self, frame: np.ndarray | None, state: dict) -> None:
        """Show ``frame`` (RGB uint8; None keeps the last) and ``state`` (plain JSON values)."""
        jpeg = None
        if frame is not None:
            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(frame[:, :, ::-1]),
                                   [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            jpeg = buf.tobytes() if ok else None
        with self._cond:
            if jpeg is not None:
                self._jpeg = jpeg
                self._serial += 1
            self._state = dict(state)
            self._cond.notify_all()

    def audio(self, pcm: np.ndarray, due: float) -> None:
        """Keep a chunk of sound (int16 mono 48 kHz) to be heard at ``due`` (time.monotonic())."""
        pcm = np.ascontiguousarray(np.asarray(pcm, np.int16).ravel()[:48_000])   # 1 s a chunk at most
        with self._cond:
            self._audio_seq += 1
            self._audio.append((self._audio_seq, due, pcm.tobytes()))

    def audio_after(self, request_path: str) -> bytes:
        """The chunks after sequence number ``after`` (the query), newest MAX_AUDIO_CHUNKS at
        most: u32 the last sequence number, u32 the count, then per chunk f32 seconds until it
        is due (negative: late), u32 its samples, the samples (int16), all little-endian."""
        query = parse_qs(urlsplit(request_path).query)
        try:
            after = int(query.get("after", ["0"])[0])
        except ValueError:
            after = 0
        now = time.monotonic()
        with self._cond:
            chunks = [c for c in self._audio if c[0] > after]
            last = self._audio_seq
        body = [struct.pack("<II", last, len(chunks))]
        for _, due, data in chunks:
            until = 0.0 if math.isnan(due) else due - now       # no due time: play at once
            body.append(struct.pack("<fI", until, len(data) // 2) + data)
        return b"".join(body)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._server.shutdown()
        self._server.server_close()
