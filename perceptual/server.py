"""``facecast perceptual serve``: the equivalence test as a web application on 127.0.0.1.

Plain HTML and JavaScript (``static/``) served by the standard library's
``ThreadingHTTPServer``; answers go to SQLite (``store``) as they are given.

HTTP interface (JSON bodies):

=====================================  ==============================================
``GET /``                              the page: instructions, then the test
``GET /static/<file>``                 the page's script and style
``GET /media/<file>.jpg``              a pre-rendered frame strip (``media``)
``GET /api/study``                     trials per participant, ladder length, fps
``POST /api/participants``             ``{"name": ...}`` -> ``{"id", "degradation", "total"}``
``GET /api/participants/<id>/next``    progress and the next trial's movies
``POST /api/participants/<id>/answers``  ``{"position", "level", "seconds", "moves"}``
=====================================  ==============================================

A trial's reply names the test strip and the reference's ladder of strips only by
their hashed file names: nothing on the page says which model is being tested.
"""

from __future__ import annotations

import json
import re
import sqlite3
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path

from facecast.perceptual import store
from facecast.perceptual.movies import PerceptualError

STATIC = {"index.html": "text/html; charset=utf-8", "app.js": "text/javascript; charset=utf-8",
          "style.css": "text/css; charset=utf-8"}
_MEDIA = re.compile(r"^[0-9a-f]{20}\.jpg$")
_PARTICIPANT = re.compile(r"^/api/participants/([0-9a-f]{16})/(next|answers)$")
MAX_BODY = 4096


class Study:
    """What the server needs: the database, the media catalogue and the study's shape."""

    def __init__(self, db_path: str | Path, media_dir: str | Path, catalogue: dict,
                 degradations: list[str], repetitions: int = 3):
        self.db_path = str(db_path)
        self.media_dir = Path(media_dir)
        self.catalogue = catalogue
        self.degradations = degradations
        self.repetitions = repetitions
        self.n_levels = len(catalogue["levels"])
        self.total = len(catalogue["tests"]) * repetitions

    def trial_view(self, degradation: str, trial: dict) -> dict:
        clip = trial["clip"]
        if degradation not in self.catalogue["refs"] or clip not in self.catalogue["refs"][degradation] \
                or clip not in self.catalogue["tests"].get(trial["test"], {}):
            # the database was begun by a server with other --degradations or --clips
            raise store.StoreError(f"trial {trial['position']}: needs {degradation} on clip {clip}, "
                                   "which this server has not rendered; start it with the "
                                   "options the database was begun with")
        return {"position": trial["position"], "start_level": trial["start_level"],
                "test": self.catalogue["tests"][trial["test"]][clip],
                "reference": self.catalogue["refs"][degradation][clip],
                "fps": self.catalogue["fps"]}


class Handler(BaseHTTPRequestHandler):
    server_version = "facecast-perceptual/1"
    study: Study          # set on the subclass made by make_server

    def log_message(self, fmt, *args):          # quiet; errors still go to stderr
        pass

    # ------------------------------------------------------------ plumbing
    def _send(self, status: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=86400" if cache else "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, obj, status: int = 200) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _error(self, status: int, message: str) -> None:
        self._json({"error": message}, status)

    def _body(self) -> dict:
        length = int(self.headers.get("Content-Length") or 0)
        if length > MAX_BODY:
            raise store.StoreError(f"request body: {length} bytes, more than {MAX_BODY}")
        try:
            data = json.loads(self.rfile.read(length) or b"{}")
        except ValueError:
            raise store.StoreError("request body: not JSON") from None
        if not isinstance(data, dict):
            raise store.StoreError("request body: expected a JSON object")
        return data

    def _with_db(self, work):
        conn = store.connect(self.study.db_path)
        try:
            return work(conn)
        finally:
            conn.close()

    # ------------------------------------------------------------ routes
    def do_GET(self):
        path = self.path.split("?", 1)[0]
        try:
            if path in ("/", "/index.html"):
                return self._static("index.html")
            if path.startswith("/static/"):
                return self._static(path[len("/static/"):])
            if path.startswith("/media/"):
                return self._media(path[len("/media/"):])
            if path == "/api/study":
                return self._json({"total": self.study.total, "levels": self.study.n_levels,
                                   "fps": self.study.catalogue["fps"],
                                   "repetitions": self.study.repetitions})
            m = _PARTICIPANT.match(path)
            if m and m.group(2) == "next":
                return self._json(self._with_db(lambda c: self._next(c, m.group(1))))
            self._error(404, f"{path}: not found")
        except store.StoreError as exc:
            self._error(404 if "unknown" in str(exc) else 400, str(exc))
        except (sqlite3.Error, OSError) as exc:
            self._error(500, f"server: {exc}")

    def do_POST(self):
        path = self.path.split("?", 1)[0]
        try:
            body = self._body()
            if path == "/api/participants":
                name = str(body.get("name") or "anonymous")
                made = self._with_db(lambda c: store.new_participant(
                    c, name, self.study.degradations, self.study.catalogue["clips"],
                    self.study.repetitions, self.study.n_levels))
                return self._json(made, 201)
            m = _PARTICIPANT.match(path)
            if m and m.group(2) == "answers":
                pid = m.group(1)
                position, level = body.get("position"), body.get("level")
                if not isinstance(position, int):
                    raise store.StoreError(f"position: expected a whole number, got {position!r}")
                seconds = body.get("seconds")
                moves = body.get("moves")

                def work(conn):
                    store.answer(conn, pid, position, level,
                                 float(seconds) if isinstance(seconds, (int, float)) else None,
                                 int(moves) if isinstance(moves, int) else None)
                    return self._next(conn, pid)
                return self._json(self._with_db(work))
            self._error(404, f"{path}: not found")
        except store.StoreError as exc:
            self._error(404 if "unknown" in str(exc) else 400, str(exc))
        except (sqlite3.Error, OSError) as exc:
            self._error(500, f"server: {exc}")

    def _next(self, conn, pid: str) -> dict:
        who = store.participant(conn, pid)
        state = store.progress(conn, pid)
        trial = state["next"]
        return {"id": pid, "total": state["total"], "answered": state["answered"],
                "done": trial is None,
                "trial": None if trial is None else self.study.trial_view(who["degradation"], trial)}

    def _static(self, name: str) -> None:
        if name not in STATIC:
            return self._error(404, f"/static/{name}: not found")
        body = resources.files("facecast.perceptual").joinpath("static", name).read_bytes()
        self._send(200, body, STATIC[name])

    def _media(self, name: str) -> None:
        if not _MEDIA.match(name):
            return self._error(404, f"/media/{name}: not found")
        path = self.study.media_dir / name
        if not path.is_file():
            return self._error(404, f"/media/{name}: not found")
        self._send(200, path.read_bytes(), "image/jpeg", cache=True)


def make_server(study: Study, port: int, host: str = "127.0.0.1") -> ThreadingHTTPServer:
    """A server for ``study`` on ``host:port`` (0 for any free port); not yet serving."""
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise PerceptualError(f"host {host!r}: the test serves on the loopback interface only")
    handler = type("StudyHandler", (Handler,), {"study": study})
    try:
        server = ThreadingHTTPServer((host, port), handler)
    except OSError as exc:
        raise PerceptualError(f"--port {port}: cannot listen on {host}: {exc.strerror}") from None
    server.daemon_threads = True
    return server


def serve_in_thread(study: Study, port: int = 0) -> tuple[ThreadingHTTPServer, threading.Thread]:
    """Start serving in a daemon thread (tests); returns the server (its port is server_port)."""
    server = make_server(study, port)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    return server, thread


def serve(study: Study, port: int) -> None:
    server = make_server(study, port)
    print(f"perceptual test on http://127.0.0.1:{server.server_port}/ "
          f"({study.total} trials a participant, answers in {study.db_path}); Ctrl-C stops",
          file=sys.stderr)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
