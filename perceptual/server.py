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

A hostile client can neither hang, crash nor exhaust the server (issue 17):

* a POST body is at most ``MAX_BODY_BYTES`` (4096; the page posts < 200): a missing
  ``Content-Length`` (or a ``Transfer-Encoding``) is answered 411, a negative, non-numeric
  or repeated-and-different one 400, a larger one 413, all without reading the body;
* every socket read or write waits at most ``REQUEST_TIMEOUT`` (10 s), and the whole
  request (line, headers, body) must arrive within ``REQUEST_DEADLINE`` (30 s) of the
  connection: a body that never arrives is answered 408, a request line or headers
  that never finish are closed;
* JSON nested deeper than ``MAX_JSON_DEPTH`` (32) is answered 400 before parsing;
* every field of a request (``name``, ``position``, ``level``, ``seconds``, ``moves``) of
  the wrong type, not finite (NaN, Infinity) or out of range is answered 400 with
  ``{"error": "<field>: ...", "field": "<field>"}``;
* at most ``MAX_CONNECTIONS`` (256) connections are served at once; more are answered 503;
* any other exception in a handler is answered 500 with one line on stderr (never a
  traceback). ``server.stats`` counts refused, timed-out, failed and busy requests.
"""

from __future__ import annotations

import math
import re
import sqlite3
import sys
import threading
from http.server import ThreadingHTTPServer
from importlib import resources
from pathlib import Path

from facecast.http import (BoundedServer, GuardedHandler, Refused, busy_reply, line_logger,
                           serve_in_background, show)
from facecast.perceptual import store
from facecast.perceptual.movies import PerceptualError

STATIC = {"index.html": "text/html; charset=utf-8", "app.js": "text/javascript; charset=utf-8",
          "style.css": "text/css; charset=utf-8"}
_MEDIA = re.compile(r"^[0-9a-f]{20}\.jpg$")
_PARTICIPANT = re.compile(r"^/api/participants/([0-9a-f]{16})/(next|answers)$")

MAX_BODY_BYTES = 4096        # a POST body; the page posts {"name"} or four numbers, < 200 bytes
REQUEST_TIMEOUT = 10.0       # seconds any one socket read or write may wait
REQUEST_DEADLINE = 30.0      # seconds from the connection for the whole request to arrive
MAX_JSON_DEPTH = 32          # nesting of arrays and objects in a body (the page's is 1)
MAX_CONNECTIONS = 256        # connections served at once; more are answered 503
MAX_SECONDS = 1e7            # "seconds" of an answer: [0, 1e7] (115 days on one trial)
MAX_INT = 2 ** 31 - 1        # "position" and "moves": [0, 2^31 - 1]
DRAIN_SECONDS, DRAIN_BYTES = 1.0, 65536   # unread body discarded before closing (no RST)


_log = line_logger("facecast perceptual")
_Refused, _show = Refused, show          # the names this module's routes use


def _number(body: dict, field: str, lo: float, hi: float, whole: bool = False,
            optional: bool = False):
    """``body[field]`` if it is a finite number (an integer if ``whole``) in [lo, hi]."""
    value = body.get(field)
    if value is None and optional:
        return None
    kind = "a whole number" if whole else "a number"
    if isinstance(value, bool) or not isinstance(value, int if whole else (int, float)):
        raise _Refused(400, f"{field}: expected {kind}, got {_show(value)}", field)
    if isinstance(value, float) and not math.isfinite(value):
        raise _Refused(400, f"{field}: expected a finite number, got {_show(value)}", field)
    if not lo <= value <= hi:
        raise _Refused(400, f"{field}: must be {kind} in [{lo:g}, {hi:g}], got {_show(value)}", field)
    return value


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


class Handler(GuardedHandler):
    server_version = "facecast-perceptual/1"
    max_body_bytes, max_json_depth = MAX_BODY_BYTES, MAX_JSON_DEPTH
    request_timeout, request_deadline = REQUEST_TIMEOUT, REQUEST_DEADLINE
    drain_seconds, drain_bytes = DRAIN_SECONDS, DRAIN_BYTES
    log = staticmethod(_log)
    study: Study          # set on the subclass made by make_server

    def _error(self, status: int, message: str) -> None:
        self._json({"error": message}, status)

    def _with_db(self, work):
        conn = store.connect(self.study.db_path)
        try:
            return work(conn)
        finally:
            conn.close()

    # ------------------------------------------------------------ routes
    def do_GET(self):
        self._mark_get_body()
        self._guard(self._get)

    def do_POST(self):
        self._guard(self._post)

    def _get(self):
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

    def _post(self):
        path = self.path.split("?", 1)[0]
        try:
            body = self._body()
            if path == "/api/participants":
                name = body.get("name")
                if name is not None and not isinstance(name, str):
                    raise _Refused(400, f"name: expected text, got {_show(name)}", "name")
                try:
                    (name or "").encode("utf-8")
                except UnicodeEncodeError:
                    raise _Refused(400, "name: not valid Unicode text", "name") from None
                name = name or "anonymous"
                made = self._with_db(lambda c: store.new_participant(
                    c, name, self.study.degradations, self.study.catalogue["clips"],
                    self.study.repetitions, self.study.n_levels))
                return self._json(made, 201)
            m = _PARTICIPANT.match(path)
            if m and m.group(2) == "answers":
                pid = m.group(1)
                position = _number(body, "position", 0, MAX_INT, whole=True)
                level = _number(body, "level", 0, 1)
                seconds = _number(body, "seconds", 0, MAX_SECONDS, optional=True)
                moves = _number(body, "moves", 0, MAX_INT, whole=True, optional=True)

                def work(conn):
                    store.answer(conn, pid, position, level,
                                 None if seconds is None else float(seconds),
                                 None if moves is None else int(moves))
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


_BUSY_REPLY = busy_reply()


class StudyServer(BoundedServer):
    """A ``BoundedServer`` of at most ``MAX_CONNECTIONS``, logging an error as one line and
    counting refused requests in ``stats``."""

    def __init__(self, address, handler):
        super().__init__(address, handler, MAX_CONNECTIONS, _BUSY_REPLY, _log)
        self.stats.update({"refused": 0, "timed_out": 0, "dropped": 0})


def make_server(study: Study, port: int, host: str = "127.0.0.1") -> ThreadingHTTPServer:
    """A server for ``study`` on ``host:port`` (0 for any free port); not yet serving."""
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise PerceptualError(f"host {host!r}: the test serves on the loopback interface only")
    handler = type("StudyHandler", (Handler,), {"study": study})
    try:
        server = StudyServer((host, port), handler)
    except OSError as exc:
        raise PerceptualError(f"--port {port}: cannot listen on {host}: {exc.strerror}") from None
    server.daemon_threads = True
    return server


def serve_in_thread(study: Study, port: int = 0) -> tuple[ThreadingHTTPServer, threading.Thread]:
    """Start serving in a daemon thread (tests); returns the server (its port is server_port)."""
    server = make_server(study, port)
    return server, serve_in_background(server)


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
