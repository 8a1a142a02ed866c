"""A loopback HTTP server to run web/static's modules in headless Chromium (tests, benchmarks).

    with PageServer(folders={"vectors": VECTORS}, files={"model.fcm": data}) as server:
        page.goto(server.url)          # a blank page; import('/static/bitstream.js') in it

``/`` is a blank page, ``/static/<name>`` a file of web/static, ``/<prefix>/<name>`` a
file of ``folders[prefix]``, ``/files/<name>`` the bytes ``files[name]`` (a dict the
caller may fill later). Names are one path segment; anything else is a 404.
"""

from __future__ import annotations

import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

STATIC = Path(__file__).resolve().parents[1] / "web" / "static"
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*\Z")
_TYPES = {".js": "text/javascript", ".json": "application/json", ".html": "text/html",
          ".css": "text/css"}
_BLANK = b"<!doctype html><meta charset=utf-8><title>facecast page tests</title><body></body>"


class PageServer:
    def __init__(self, folders: dict[str, Path] | None = None, files: dict[str, bytes] | None = None):
        self.folders = {"static": STATIC, **(folders or {})}
        self.files = {} if files is None else files
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):
                found = outer._lookup(self.path.split("?", 1)[0])
                if found is None:
                    self.send_error(404)
                    return
                data, kind = found
                self.send_response(200)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def _lookup(self, path: str) -> tuple[bytes, str] | None:
        if path == "/":
            return _BLANK, "text/html"
        prefix, _, name = path.lstrip("/").partition("/")
        if not _NAME.match(name):
            return None
        if prefix == "files":
            data = self.files.get(name)
            return None if data is None else (data, "application/octet-stream")
        folder = self.folders.get(prefix)
        path = folder / name if folder is not None else None
        if path is None or not path.is_file():
            return None
        return path.read_bytes(), _TYPES.get(path.suffix, "application/octet-stream")

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()

    def __enter__(self) -> PageServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
