"""The live view: the rebuilt face in an ordinary browser, served on 127.0.0.1 only.

``GET /`` is a page with the picture (an MJPEG stream, ``multipart/x-mixed-replace``,
which every mainstream browser shows in an ``<img>``) and the stream's state
(model, bitrate, loss, latency), refreshed from ``GET /state.json`` twice a
second. ``GET /frame.jpg`` is the latest frame alone. The server runs in
daemon threads and never blocks the player: each client waits for the newest
frame, and a slow client skips frames instead of queueing them.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

from facecast.errors import FacecastError

__all__ = ["LiveView", "LiveViewError"]

BOUNDARY = "facecastframe"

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
</script></body></html>
"""


class LiveViewError(FacecastError, OSError):
    """The live view's port cannot be opened."""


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
        self.quality = quality
        view = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):      # keep the player's stderr for the player
                pass

            def do_GET(self):
                path = self.path.split("?")[0]
                if path in ("/", "/index.html"):
                    self._send(200, "text/html; charset=utf-8", PAGE.encode())
                elif path == "/state.json":
                    with view._cond:
                        body = json.dumps(view._state).encode()
                    self._send(200, "application/json", body)
                elif path == "/frame.jpg":
                    with view._cond:
                        jpeg = view._jpeg
                    if jpeg is None:
                        self._send(503, "text/plain", b"no frame yet")
                    else:
                        self._send(200, "image/jpeg", jpeg)
                elif path == "/stream.mjpg":
                    self._stream()
                else:
                    self._send(404, "text/plain", b"not found")

            def _send(self, code, kind, body):
                self.send_response(code)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def _stream(self):
                self.send_response(200)
                self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                seen = -1
                try:
                    while True:
                        with view._cond:
                            view._cond.wait_for(lambda: view._serial != seen or view._closed, timeout=1.0)
                            if view._closed:
                                return
                            if view._serial == seen or view._jpeg is None:
                                continue
                            seen, jpeg = view._serial, view._jpeg
                        self.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                                         f"Content-Length: {len(jpeg)}\r\n\r\n".encode() + jpeg + b"\r\n")
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError, OSError):
                    return

        class Server(ThreadingHTTPServer):
            daemon_threads = True
            allow_reuse_address = True

        try:
            self._server = Server(("127.0.0.1", port), Handler)
        except OSError as exc:
            label = label or f"--view {port}"
            raise LiveViewError(f"{label}: cannot listen on 127.0.0.1:{port}: {exc.strerror or exc}") from None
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

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._server.shutdown()
        self._server.server_close()
