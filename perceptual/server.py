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

import io
import json
import math
import re
import socket
import sqlite3
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path

from facecast.http import BoundedServer, DeadlineReader
from facecast.perceptual import store
from facecast.perceptual.movies import PerceptualError

STATIC = {"index.html": "text/html; charset=utf-8", "app.js": "text/javascript; charset=utf-8",
          "style.css": "text/css; charset=utf-8"}
_MEDIA = re.compile(r"^[0-9a-f]{20}\.jpg$")
_PARTICIPANT = re.compile(r"^/api/participants/([0-9a-f]{16})/(next|answers)$")
_DIGITS = re.compile(r"[0-9]+")

MAX_BODY_BYTES = 4096        # a POST body; the page posts {"name"} or four numbers, < 200 bytes
REQUEST_TIMEOUT = 10.0       # seconds any one socket read or write may wait
REQUEST_DEADLINE = 30.0      # seconds from the connection for the whole request to arrive
MAX_JSON_DEPTH = 32          # nesting of arrays and objects in a body (the page's is 1)
MAX_CONNECTIONS = 256        # connections served at once; more are answered 503
MAX_SECONDS = 1e7            # "seconds" of an answer: [0, 1e7] (115 days on one trial)
MAX_INT = 2 ** 31 - 1        # "position" and "moves": [0, 2^31 - 1]
DRAIN_SECONDS, DRAIN_BYTES = 1.0, 65536   # unread body discarded before closing (no RST)


def _log(message: str) -> None:
    """One line on stderr, never more (a hostile request may carry newlines)."""
    line = " ".join(str(message).split())[:300]
    try:
        print(f"facecast perceptual: {line}", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


class _Refused(Exception):
    """A request refused with ``status``; ``field`` names the bad field, if one is."""

    def __init__(self, status: int, message: str, field: str | None = None):
        super().__init__(message)
        self.status, self.message, self.field = status, message, field


def _json_depth(raw: bytes) -> int:
    """The deepest nesting of arrays and objects in ``raw`` (brackets in strings do not count)."""
    depth = deepest = 0
    in_string = escaped = False
    for b in raw:
        if in_string:
            if escaped:
                escaped = False
            elif b == 0x5C:                 # backslash
                escaped = True
            elif b == 0x22:                 # quote
                in_string = False
        elif b == 0x22:
            in_string = True
        elif b in (0x5B, 0x7B):             # [ {
            depth += 1
            deepest = max(deepest, depth)
        elif b in (0x5D, 0x7D):             # ] }
            depth -= 1
    return deepest


def _show(value) -> str:
    """A short repr of a client's value for an error message."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        return f"a {value.bit_length()}-bit integer"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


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


class Handler(BaseHTTPRequestHandler):
    server_version = "facecast-perceptual/1"
    # an unparsable request line is refused with a status line, not as HTTP/0.9 (a bare body)
    default_request_version = "HTTP/1.0"
    study: Study          # set on the subclass made by make_server

    def log_message(self, fmt, *args):          # quiet; errors go to stderr as one line (_log)
        pass

    # ------------------------------------------------------------ hardening
    def setup(self) -> None:
        self._responded = False      # a status line has gone out
        self._unread = False         # the client may still be sending a body we did not read
        self.timeout = REQUEST_TIMEOUT
        super().setup()
        self.rfile.close()
        self.rfile = io.BufferedReader(DeadlineReader(
            self.connection, time.monotonic() + REQUEST_DEADLINE, REQUEST_TIMEOUT))

    def handle(self) -> None:
        try:
            super().handle()
        except Exception as exc:  # noqa: BLE001 - the last resort: one line, never a traceback
            self._fail(exc)

    def finish(self) -> None:
        try:
            super().finish()
        except OSError:
            pass
        if self._unread:
            self._drain()

    def _drain(self) -> None:
        """Close our side, then discard what the client still sends (bounded), so the
        answer is not lost to a reset from unread data."""
        try:
            self.connection.shutdown(socket.SHUT_WR)
            end, got = time.monotonic() + DRAIN_SECONDS, 0
            while got < DRAIN_BYTES:
                left = end - time.monotonic()
                if left <= 0:
                    break
                self.connection.settimeout(left)
                chunk = self.connection.recv(4096)
                if not chunk:
                    break
                got += len(chunk)
        except OSError:
            pass

    def send_response(self, code, message=None) -> None:
        self._responded = True
        self.connection.settimeout(REQUEST_TIMEOUT)     # the reader may have shortened it
        super().send_response(code, message)

    def _count(self, what: str) -> None:
        count = getattr(self.server, "count", None)
        if count is not None:
            count(what)

    def _fail(self, exc: BaseException) -> None:
        """An unexpected exception: a one-line log, and a 500 if nothing was sent yet."""
        self.close_connection = True
        if isinstance(exc, (ConnectionError, TimeoutError)):    # the client went away or stalled
            self._count("timed_out" if isinstance(exc, TimeoutError) else "dropped")
            return
        self._count("failed")
        where = f"{getattr(self, 'command', '') or '-'} {(getattr(self, 'path', '') or '-')[:200]}"
        _log(f"500 on {where}: {type(exc).__name__}: {exc}")
        if not self._responded:
            try:
                self._error(500, "server: internal error")
            except OSError:       # the client has gone; the line above is logged
                pass

    def _guard(self, route) -> None:
        try:
            route()
        except _Refused as refused:
            self._count("refused")
            self.close_connection = True
            try:
                body = {"error": refused.message}
                if refused.field:
                    body["field"] = refused.field
                self._json(body, refused.status)
            except Exception as exc:  # noqa: BLE001 - see _fail
                self._fail(exc)
        except Exception as exc:  # noqa: BLE001 - a 500 and one line, never a traceback
            self._fail(exc)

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

    def _content_length(self) -> int:
        """The declared body length, checked before a byte of the body is read."""
        if self.headers.get("Transfer-Encoding") is not None:
            self._unread = True
            raise _Refused(411, "Transfer-Encoding: not accepted; send the body with a "
                                "Content-Length", "Content-Length")
        values = [v.strip() for v in self.headers.get_all("Content-Length") or []]
        if not values:
            raise _Refused(411, "Content-Length: required on a POST", "Content-Length")
        self._unread = True
        if len(set(values)) > 1:
            raise _Refused(400, "Content-Length: given more than once, with different values",
                           "Content-Length")
        text = values[0]
        if not _DIGITS.fullmatch(text):
            what = "negative" if re.fullmatch(r"-\s*[0-9]+", text) else "not a whole number of bytes"
            raise _Refused(400, f"Content-Length: {what}, got {_show(text)}", "Content-Length")
        if len(text) > 12 or int(text) > MAX_BODY_BYTES:
            shown = text if len(text) <= 20 else f"a {len(text)}-digit number of"
            raise _Refused(413, f"request body: {shown} bytes, more than {MAX_BODY_BYTES}",
                           "Content-Length")
        self._unread = False
        return int(text)

    def _body(self) -> dict:
        length = self._content_length()
        try:
            raw = self.rfile.read(length)
        except TimeoutError:
            self._count("timed_out")
            self._unread = True
            raise _Refused(408, f"request body: not received within {REQUEST_TIMEOUT:g} s "
                                f"(or {REQUEST_DEADLINE:g} s for the whole request)") from None
        if len(raw) < length:
            raise _Refused(400, f"request body: {len(raw)} of the {length} bytes declared arrived")
        if _json_depth(raw) > MAX_JSON_DEPTH:
            raise _Refused(400, f"request body: JSON nested more than {MAX_JSON_DEPTH} deep")
        try:
            data = json.loads(raw or b"{}")
        except RecursionError:
            raise _Refused(400, "request body: JSON nested too deeply") from None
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
        if self.headers.get("Content-Length", "0").strip() != "0" or self.headers.get("Transfer-Encoding"):
            self._unread = True          # a GET's body is never read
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


_BUSY = json.dumps({"error": "server: too many connections; try again"}).encode()
_BUSY_REPLY = (b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: application/json\r\n"
               b"Content-Length: " + str(len(_BUSY)).encode() + b"\r\nConnection: close\r\n\r\n"
               + _BUSY)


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
