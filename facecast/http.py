"""An HTTP server for loopback that serves a bounded number of connections at once,
a request reader that cannot be held open by a client trickling bytes, and a request
handler that answers every hostile request with a status line, never a traceback.

facecast's web servers (the player's live view, the perceptual test, the labelling
page) use it: beyond ``max_connections`` a connection is answered ``busy_reply`` (a
whole 503 response) and closed at once, so slow or silent clients cannot pile up one
thread each; an error in a connection is one line (``log``), never a traceback.

:class:`GuardedHandler` is the JSON servers' request handler (the perceptual test, the
labelling page): a POST body is read only after its ``Content-Length`` is checked (a
missing one or a ``Transfer-Encoding`` is 411, a negative, non-numeric or contradictory
one 400, one above ``max_body_bytes`` 413); a body that does not arrive within
``request_timeout`` per read / ``request_deadline`` in all is 408; JSON nested deeper
than ``max_json_depth`` is 400 before it is parsed; a route raises :class:`Refused` for
a 4xx naming the field; any other exception is a 500 and one line.
"""

from __future__ import annotations

import io
import json
import re
import socket
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from facecast.errors import FacecastError


class BoundedServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address, handler, max_connections: int, busy_reply: bytes, log=None,
                 log_os_errors: bool = True):
        self.stats = {"busy": 0, "failed": 0}
        self._log_os_errors = log_os_errors
        self._stats_lock = threading.Lock()
        self._slots = threading.BoundedSemaphore(max_connections)
        self._busy_reply = busy_reply
        self._log = log
        super().__init__(address, handler)

    def count(self, what: str) -> None:
        with self._stats_lock:
            self.stats[what] = self.stats.get(what, 0) + 1

    def process_request(self, request, client_address):
        if not self._slots.acquire(blocking=False):
            self.count("busy")
            try:
                request.settimeout(0.5)
                request.sendall(self._busy_reply)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def handle_error(self, request, client_address):
        exc = sys.exc_info()[1]
        if isinstance(exc, OSError) and not self._log_os_errors:     # the client went away
            return
        self.count("failed")
        if self._log is not None:
            self._log(f"connection from {client_address[0] if client_address else '-'}: "
                      f"{type(exc).__name__}: {exc}")


def serve_in_background(server: ThreadingHTTPServer) -> threading.Thread:
    """Serve ``server`` in a daemon thread (tests); its port is ``server.server_port``."""
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    return thread


class DeadlineReader(io.RawIOBase):
    """The socket's reading side: each read waits at most ``per_read`` seconds, and none
    starts after ``deadline`` (time.monotonic()): a client trickling a byte at a time is
    cut off at the deadline."""

    def __init__(self, sock: socket.socket, deadline: float, per_read: float):
        super().__init__()
        self._sock, self._deadline, self._per_read = sock, deadline, per_read

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        left = self._deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("the request did not arrive in time")
        self._sock.settimeout(min(self._per_read, left))
        return self._sock.recv_into(buffer)


# --------------------------------------------------------------------------- JSON request handling

_DIGITS = re.compile(r"[0-9]+")


class Refused(FacecastError, ValueError):
    """A request refused with ``status`` (a 4xx); ``field`` names the bad field, if one is.
    Raised by a route, answered by ``GuardedHandler._guard``; it never leaves a server."""

    def __init__(self, status: int, message: str, field: str | None = None):
        super().__init__(message)
        self.status, self.message, self.field = status, message, field


def json_depth(raw: bytes) -> int:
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


def show(value) -> str:
    """A short repr of a client's value for an error message."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        return f"a {value.bit_length()}-bit integer"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def line_logger(prefix: str):
    """A function writing one line ``prefix: message`` on stderr, never more (a hostile
    request may carry newlines), and never raising."""
    def log(message: str) -> None:
        line = " ".join(str(message).split())[:300]
        try:
            print(f"{prefix}: {line}", file=sys.stderr, flush=True)
        except (OSError, ValueError):
            pass
    return log


def busy_reply(message: str = "server: too many connections; try again") -> bytes:
    """A whole 503 response with a JSON body, for BoundedServer's ``busy_reply``."""
    body = json.dumps({"error": message}).encode()
    return (b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: application/json\r\n"
            b"Content-Length: " + str(len(body)).encode() + b"\r\nConnection: close\r\n\r\n"
            + body)


class GuardedHandler(BaseHTTPRequestHandler):
    """The request handler of a JSON server on BoundedServer; the module docstring.

    A subclass sets the limits below, ``log`` (a :func:`line_logger`) and its routes,
    and runs each through ``self._guard(route)``.
    """

    # an unparsable request line is refused with a status line, not as HTTP/0.9 (a bare body)
    default_request_version = "HTTP/1.0"
    max_body_bytes = 4096
    max_json_depth = 32
    request_timeout = 10.0       # seconds any one socket read or write may wait
    request_deadline = 30.0      # seconds from the connection for the whole request to arrive
    drain_seconds, drain_bytes = 1.0, 65536   # unread body discarded before closing (no RST)
    log = staticmethod(line_logger("facecast"))

    def log_message(self, fmt, *args):          # quiet; errors go to stderr as one line (log)
        pass

    # ------------------------------------------------------------ hardening
    def setup(self) -> None:
        self._responded = False      # a status line has gone out
        self._unread = False         # the client may still be sending a body we did not read
        self.timeout = self.request_timeout
        super().setup()
        self.rfile.close()
        self.rfile = io.BufferedReader(DeadlineReader(
            self.connection, time.monotonic() + self.request_deadline, self.request_timeout))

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
            end, got = time.monotonic() + self.drain_seconds, 0
            while got < self.drain_bytes:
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
        self.connection.settimeout(self.request_timeout)     # the reader may have shortened it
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
        self.log(f"500 on {where}: {type(exc).__name__}: {exc}")
        if not self._responded:
            try:
                self._json({"error": "server: internal error"}, 500)
            except OSError:       # the client has gone; the line above is logged
                pass

    def _guard(self, route) -> None:
        try:
            route()
        except Refused as refused:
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

    def _mark_get_body(self) -> None:
        """A GET's body is never read: drain it after the answer."""
        if self.headers.get("Content-Length", "0").strip() != "0" or self.headers.get("Transfer-Encoding"):
            self._unread = True

    # ------------------------------------------------------------ plumbing
    def _send(self, status: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=86400" if cache else "no-store")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj, status: int = 200) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _content_length(self) -> int:
        """The declared body length, checked before a byte of the body is read."""
        if self.headers.get("Transfer-Encoding") is not None:
            self._unread = True
            raise Refused(411, "Transfer-Encoding: not accepted; send the body with a "
                               "Content-Length", "Content-Length")
        values = [v.strip() for v in self.headers.get_all("Content-Length") or []]
        if not values:
            raise Refused(411, "Content-Length: required on a POST", "Content-Length")
        self._unread = True
        if len(set(values)) > 1:
            raise Refused(400, "Content-Length: given more than once, with different values",
                          "Content-Length")
        text = values[0]
        if not _DIGITS.fullmatch(text):
            what = "negative" if re.fullmatch(r"-\s*[0-9]+", text) else "not a whole number of bytes"
            raise Refused(400, f"Content-Length: {what}, got {show(text)}", "Content-Length")
        if len(text) > 12 or int(text) > self.max_body_bytes:
            shown = text if len(text) <= 20 else f"a {len(text)}-digit number of"
            raise Refused(413, f"request body: {shown} bytes, more than {self.max_body_bytes}",
                          "Content-Length")
        self._unread = False
        return int(text)

    def _body(self) -> dict:
        """The request's JSON object, within every limit above."""
        length = self._content_length()
        try:
            raw = self.rfile.read(length)
        except TimeoutError:
            self._count("timed_out")
            self._unread = True
            raise Refused(408, f"request body: not received within {self.request_timeout:g} s "
                               f"(or {self.request_deadline:g} s for the whole request)") from None
        if len(raw) < length:
            raise Refused(400, f"request body: {len(raw)} of the {length} bytes declared arrived")
        if json_depth(raw) > self.max_json_depth:
            raise Refused(400, f"request body: JSON nested more than {self.max_json_depth} deep")
        try:
            data = json.loads(raw or b"{}")
        except RecursionError:
            raise Refused(400, "request body: JSON nested too deeply") from None
        except ValueError:
            raise Refused(400, "request body: not JSON") from None
        if not isinstance(data, dict):
            raise Refused(400, "request body: expected a JSON object")
        return data
