"""One port for the browser receiver: the page, the models by id, and the stream over a WebSocket.

    web = WebServer(8080, models=lambda model_id: data_or_None)   # starts its own thread
    web.forward(frames)          # each broadcast message, as sent on ZeroMQ (any thread)
    web.set_welcome(header)      # the current HEADER, sent first to every new client
    web.close()

Routes (spec/wire.md, "WebSocket"):

- ``GET /``: the page (web/static/index.html); ``GET /static/<name>``: its modules, from
  an allow-list fixed at start (the .html, .js and .css files of web/static whose names
  are letters, digits, ``_`` and ``-``), read into memory then: a request names a key of
  that table, never a path, so nothing else can be reached.
- ``GET /models/<model_id>``: the model file of that id that ``models(model_id)`` gives
  (32 lowercase hex digits; a file whose trailer does not name that id is not served),
  immutable: ``Cache-Control: public, max-age=31536000, immutable``, ``ETag`` the id,
  ``Content-Length``; 404 for an id it does not hold.
- ``/stream``: the WebSocket. Every version-2 broadcast message (one ZeroMQ frame) goes
  out unchanged as one binary message; a new client gets the current HEADER first (as
  ZeroMQ's XPUB welcome message), then the live messages. Incoming messages are ignored.

It is built on the maintained ``websockets`` library (the optional extra ``web``): its
asyncio server does the handshake, the framing and the HTTP parsing, in a thread of its
own with its own event loop. The ZeroMQ side never waits for it: ``forward`` puts the
message in a bounded hand-over queue and wakes the loop with ``call_soon_threadsafe``.

Bounds, against hostile or slow peers (each counted in ``stats``):

- ``MAX_PENDING`` messages handed over and not yet taken by the loop; beyond, dropped.
- Each client has its own send queue, at most ``CLIENT_QUEUE_MESSAGES`` messages and
  ``CLIENT_QUEUE_BYTES`` bytes, and websockets' write buffer (``WRITE_LIMIT``) behind it.
  A client that reads slowly loses PACKET messages (``dropped_slow``; its page counts
  them as lost by their counters); a HEADER or END is never the one dropped (the oldest
  queued messages make room), so a client that falls behind still learns of a new
  session. It never stalls the publisher or the other clients. A client that reads
  nothing is closed when its pings go unanswered (``PING_INTERVAL_S`` + ``PING_TIMEOUT_S``).
- ``MAX_CLIENTS`` WebSocket clients (more: 503, or close code 1013 in a race);
  ``MAX_CONNECTIONS`` TCP connections at once (more are closed at once).
- Incoming WebSocket messages: at most ``MAX_INCOMING_BYTES`` each (a bigger one closes
  the connection, code 1009: websockets' ``max_size``), ``INCOMING_QUEUE`` frames buffered
  (``max_queue``), and ``MAX_INCOMING_MESSAGES`` in all (then code 1008).
- HTTP: GET and HEAD only (else 405); no body; the request line and headers within
  ``OPEN_TIMEOUT_S`` of the connection, each line at most 8192 bytes, at most 128
  headers (websockets' limits; 414/431 beyond); one request a connection;
  ``MAX_MODEL_SENDS`` model files being sent at once (more: 503 with Retry-After). A
  reply, a model file included, must be taken within ``OPEN_TIMEOUT_S`` of the connection
  (websockets sends it inside the handshake's time; 2.5 MB in 30 s needs 0.7 Mbit/s)
  and its last bytes within ``CLOSE_TIMEOUT_S`` after; then the connection is cut.
- An error no check names is one line on stderr (at most one a second) and counted in
  ``internal_errors``; never a traceback.
"""

from __future__ import annotations

import asyncio
import hashlib
import http
import logging
import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

from facecast.errors import FacecastError
from facecast.net import wire

try:                                    # the optional extra ``web``
    import websockets
    from websockets.asyncio.server import ServerConnection, serve
    from websockets.datastructures import Headers
    from websockets.exceptions import ConnectionClosed
    from websockets.http11 import Response
except ImportError:                     # pragma: no cover - exercised by the CLI's message
    websockets = None
    ServerConnection = object

__all__ = ["CLIENT_QUEUE_BYTES", "CLIENT_QUEUE_MESSAGES", "MAX_CLIENTS", "MAX_CONNECTIONS",
           "MAX_INCOMING_BYTES", "MAX_INCOMING_MESSAGES", "MAX_MODEL_SENDS", "MAX_PENDING",
           "MODEL_CACHE_CONTROL", "STATIC", "WebError", "WebServer"]

STATIC = Path(__file__).resolve().parent / "static"

MAX_CLIENTS = 64                # WebSocket clients at once
MAX_CONNECTIONS = 128           # TCP connections at once: clients and requests in progress
CLIENT_QUEUE_MESSAGES = 256     # a client's send queue: about 30 s of a 2 kbit/s stream
CLIENT_QUEUE_BYTES = 1 << 20    # and at most 1 MiB (16 messages of the largest size)
WRITE_LIMIT = 1 << 16           # websockets' write buffer per client, above which send waits
MAX_PENDING = 4096              # messages handed over by the ZeroMQ side, not yet taken
MAX_INCOMING_BYTES = 1024       # a message from a client (the page sends none)
INCOMING_QUEUE = 4              # incoming frames buffered per client
MAX_INCOMING_MESSAGES = 64      # then the client is closed (1008, policy violation)
OPEN_TIMEOUT_S = 30.0           # from the connection to the end of the handshake (or reply)
CLOSE_TIMEOUT_S = 5.0           # for a reply's last bytes, or a WebSocket's closing handshake
PING_INTERVAL_S = 20.0          # keepalive pings; a client that does not answer
PING_TIMEOUT_S = 20.0           # within this is closed
MAX_MODEL_SENDS = 8             # model files being sent at once
LOG_INTERVAL_S = 1.0            # at most one error line a second (all are counted)

MODEL_CACHE_CONTROL = "public, max-age=31536000, immutable"
PAGE_POLICY = ("default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
               "img-src 'self' data: blob:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
_STATIC_NAME = re.compile(r"[A-Za-z0-9_-]+\.(?:html|js|css)")
_MODEL_ID = re.compile(r"[0-9a-f]{32}")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8"}
_HEADER_KIND, _END_KIND = wire.HEADER, wire.END


class WebError(FacecastError, OSError):
    """The web server cannot start (the extra is missing, the port is taken). Names the option."""


def _kind(message: bytes) -> int:
    """The wire-v2 kind of a message (bits 7-6 of its second byte)."""
    return message[1] >> 6 if len(message) >= 2 else -1


class _OneLine(logging.Handler):
    """websockets' own error reports, as one line on stderr (at most one a second), counted."""

    def __init__(self, stats: dict):
        super().__init__(logging.WARNING)
        self.stats, self.last = stats, -LOG_INTERVAL_S

    def emit(self, record: logging.LogRecord) -> None:
        self.stats["internal_errors"] += 1
        now = time.monotonic()
        if now - self.last < LOG_INTERVAL_S:
            return
        self.last = now
        exc = record.exc_info[1] if record.exc_info else None
        why = f": {type(exc).__name__}: {exc}" if exc is not None else ""
        print(f"facecast: web: {record.getMessage()}{why}", file=sys.stderr, flush=True)


class _Client:
    """One WebSocket client's send queue (bounded in messages and bytes)."""

    def __init__(self, ws):
        self.ws = ws
        self.queue: deque[bytes] = deque()
        self.bytes = 0
        self.ready = asyncio.Event()
        self.dropped = 0

    def _full(self, size: int) -> bool:
        return len(self.queue) >= CLIENT_QUEUE_MESSAGES or self.bytes + size > CLIENT_QUEUE_BYTES

    def put(self, message: bytes) -> int:
        """Queue ``message``; the number of messages lost for it (this one or older ones)."""
        lost = 0
        if self._full(len(message)):
            if _kind(message) not in (_HEADER_KIND, _END_KIND):   # a PACKET (or AUDIO) goes
                self.dropped += 1
                return 1
            while self.queue and self._full(len(message)):   # a HEADER or END: room is made
                self.bytes -= len(self.queue.popleft())
                lost += 1
        self.queue.append(message)
        self.bytes += len(message)
        self.ready.set()
        self.dropped += lost
        return lost

    def take(self) -> bytes | None:
        if not self.queue:
            return None
        message = self.queue.popleft()
        self.bytes -= len(message)
        return message


def _response(status: int, body: bytes = b"", kind: str = "text/plain; charset=utf-8",
              extra: dict | None = None, head: bool = False) -> Response:
    headers = Headers()
    headers["Content-Type"] = kind
    headers["Content-Length"] = str(len(body))
    headers["X-Content-Type-Options"] = "nosniff"
    headers["Connection"] = "close"
    for key, value in (extra or {}).items():
        headers[key] = value
    return Response(status, http.HTTPStatus(status).phrase, headers, b"" if head else body)


def _text(status: int, text: str, extra: dict | None = None, head: bool = False) -> Response:
    return _response(status, (text + "\n").encode(), extra=extra, head=head)


def _matches(request, etag: str) -> bool:
    """The request's If-None-Match names ``etag`` (its copy is current)."""
    return any(etag in [v.strip() for v in value.split(",")]
               for value in request.headers.get_all("If-None-Match"))


def read_static(folder: Path = STATIC) -> dict[str, tuple[bytes, str, str]]:
    """name -> (bytes, content type, ETag) of every file the page may load from ``folder``."""
    table = {}
    if folder.is_dir():
        for path in sorted(folder.iterdir()):
            if _STATIC_NAME.fullmatch(path.name) and path.is_file() and not path.is_symlink():
                data = path.read_bytes()
                table[path.name] = (data, _TYPES[path.suffix], f'"{hashlib.sha256(data).hexdigest()[:32]}"')
    return table


class WebServer:
    """The page, the models and the stream on ``host:port`` (module docstring).

    ``models(model_id)``: the bytes of the model file of that id, or None (called in a
    worker thread: it may read a file). ``label``: how errors name the option
    (default ``--websocket PORT``)."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1",
                 models: Callable[[str], bytes | None] | None = None, label: str | None = None,
                 static: Path = STATIC):
        self.label = label or f"--websocket {port}"
        if websockets is None:
            raise WebError(f"{self.label}: needs the optional extra 'web' (the websockets library): "
                           "pip install 'facecast[web]'")
        self.host = host
        self._models = models or (lambda model_id: None)
        self._static = read_static(static)
        if "index.html" not in self._static:
            raise WebError(f"{self.label}: the page is missing: no index.html in {static}")
        self.stats = {"clients": 0, "clients_max": 0, "clients_total": 0, "clients_refused": 0,
                      "connections_refused": 0, "messages": 0, "messages_skipped": 0,
                      "pending_dropped": 0, "sent_messages": 0, "sent_bytes": 0, "dropped_slow": 0,
                      "incoming_ignored": 0, "closed_for_incoming": 0, "http_requests": 0,
                      "http_status": {}, "model_requests": 0, "model_bytes_sent": 0,
                      "internal_errors": 0}
        self._clients: set[_Client] = set()
        self._connections = 0
        self._model_sends = 0
        self._welcome: bytes | None = None
        self._pending: deque[tuple[str, bytes | None]] = deque()
        self._lock = threading.Lock()
        self._scheduled = False
        self._logger = logging.getLogger(f"facecast.web.{id(self):x}")
        self._logger.propagate = False
        self._logger.setLevel(logging.WARNING)
        self._logger.addHandler(_OneLine(self.stats))
        self._loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._stopped: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.port = 0
        self._thread = threading.Thread(target=self._run, args=(port,), name="facecast-web", daemon=True)
        self._thread.start()
        self._started.wait()
        if self._error is not None:
            self._thread.join(5)
            exc = self._error
            raise WebError(f"{self.label}: cannot listen on {host}:{port}: "
                           f"{getattr(exc, 'strerror', None) or exc}") from None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    # ------------------------------------------------------------ the ZeroMQ side (any thread)

    def forward(self, frames) -> None:
        """One broadcast message as sent on ZeroMQ (a list of frames, or bytes): a version-2
        message (one frame, ``F2`` first, at most ``MAX_MESSAGE_BYTES``) goes to every
        client unchanged; anything else (version 1) is skipped. Never waits."""
        if isinstance(frames, (bytes, bytearray, memoryview)):
            frames = [frames]
        if len(frames) != 1 or bytes(frames[0][:1]) != wire.TOPIC2 or len(frames[0]) > wire.MAX_MESSAGE_BYTES:
            self.stats["messages_skipped"] += 1
            return
        self._hand_over("message", bytes(frames[0]))

    def set_welcome(self, header: bytes | None) -> None:
        """The HEADER every new client gets first (None or b"": none); in order with ``forward``."""
        self._hand_over("welcome", bytes(header) if header else None)

    def _hand_over(self, what: str, data: bytes | None) -> None:
        with self._lock:
            if len(self._pending) >= MAX_PENDING:
                self.stats["pending_dropped"] += 1
                return
            self._pending.append((what, data))
            if self._scheduled:
                return
            self._scheduled = True
        try:
            self._loop.call_soon_threadsafe(self._drain)
        except RuntimeError:            # the loop is closed: the server was closed
            pass

    # ------------------------------------------------------------ the event loop's thread

    def _run(self, port: int) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main(port))
        except BaseException as exc:  # noqa: BLE001 - handed to the constructor (bind errors)
            if not self._started.is_set():
                self._error = exc
        finally:
            self._started.set()
            self._loop.close()

    async def _main(self, port: int) -> None:
        self._stopped = asyncio.Event()
        outer = self

        class Bounded(ServerConnection):
            """A connection counted against MAX_CONNECTIONS from the moment it is accepted."""

            model_send = False

            def connection_made(self, transport) -> None:
                super().connection_made(transport)
                if outer._connections >= MAX_CONNECTIONS:
                    outer.stats["connections_refused"] += 1
                    self.refused = True
                    transport.abort()
                    return
                self.refused = False
                outer._connections += 1
                # Bytes pipelined after the request (no browser sends them) fail websockets'
                # frame parser, which closes the connection at once; a reply sent after that
                # trips an assertion of websockets 17 (send_eof twice). Such a connection is
                # closed already: no reply.
                protocol = self.protocol
                send_response = protocol.send_response

                def reply_unless_closed(response) -> None:
                    if not protocol.eof_sent:
                        send_response(response)
                protocol.send_response = reply_unless_closed

            def connection_lost(self, exc) -> None:
                if not getattr(self, "refused", True):
                    outer._connections -= 1
                if self.model_send:
                    outer._model_sends -= 1
                super().connection_lost(exc)

        server = await serve(self._client, self.host, port, process_request=self._http,
                             create_connection=Bounded, compression=None,
                             max_size=MAX_INCOMING_BYTES, max_queue=INCOMING_QUEUE,
                             write_limit=WRITE_LIMIT, open_timeout=OPEN_TIMEOUT_S,
                             ping_interval=PING_INTERVAL_S, ping_timeout=PING_TIMEOUT_S,
                             close_timeout=CLOSE_TIMEOUT_S, server_header="facecast", logger=self._logger)
        self.port = server.sockets[0].getsockname()[1]
        self._started.set()
        await self._stopped.wait()
        server.close()
        try:
            await asyncio.wait_for(server.wait_closed(), 3.0)
        except asyncio.TimeoutError:
            pass

    def _drain(self) -> None:
        """Take what the ZeroMQ side handed over, in order, into every client's queue."""
        with self._lock:
            items = list(self._pending)
            self._pending.clear()
            self._scheduled = False
        for what, data in items:
            if what == "welcome":
                self._welcome = data
                continue
            self.stats["messages"] += 1
            for client in self._clients:
                self.stats["dropped_slow"] += client.put(data)

    async def _client(self, ws) -> None:
        """One WebSocket client: the welcome first, then the live messages; what it sends is
        read and ignored (at most MAX_INCOMING_MESSAGES)."""
        if len(self._clients) >= MAX_CLIENTS:          # a race past the 503 of _http
            self.stats["clients_refused"] += 1
            await ws.close(1013, "too many clients")
            return
        client = _Client(ws)
        if self._welcome is not None:
            client.put(self._welcome)
        self._clients.add(client)
        self.stats["clients_total"] += 1
        self.stats["clients"] = len(self._clients)
        self.stats["clients_max"] = max(self.stats["clients_max"], len(self._clients))
        sender = asyncio.create_task(self._send_loop(client))
        try:
            incoming, closing = 0, None
            async for _message in ws:
                incoming += 1
                self.stats["incoming_ignored"] += 1
                if incoming >= MAX_INCOMING_MESSAGES and closing is None:
                    self.stats["closed_for_incoming"] += 1
                    # Closed in a task while this loop goes on reading (and dropping): a full
                    # incoming queue would stop websockets reading the client's close reply.
                    closing = asyncio.create_task(ws.close(1008, "this stream takes no messages"))
        except ConnectionClosed:
            pass
        except Exception as exc:  # noqa: BLE001 - one client's trouble is counted, not raised
            self._logger.warning("client: %s: %s", type(exc).__name__, exc)
        finally:
            self._clients.discard(client)
            self.stats["clients"] = len(self._clients)
            sender.cancel()

    async def _send_loop(self, client: _Client) -> None:
        try:
            while True:
                await client.ready.wait()
                client.ready.clear()
                while (message := client.take()) is not None:
                    await client.ws.send(message)       # bytes: one binary message, as it came
                    self.stats["sent_messages"] += 1
                    self.stats["sent_bytes"] += len(message)
        except ConnectionClosed:
            pass
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001
            self._logger.warning("sending: %s: %s", type(exc).__name__, exc)

    # ------------------------------------------------------------ HTTP

    def _count(self, response: Response | None) -> Response | None:
        self.stats["http_requests"] += 1
        status = str(response.status_code if response is not None else 101)
        counts = self.stats["http_status"]
        counts[status] = counts.get(status, 0) + 1
        return response

    async def _http(self, conn, request) -> Response | None:
        """Every request before the handshake: a reply, or None for the WebSocket at /stream."""
        try:
            response = await self._route(conn, request)
        except Exception as exc:  # noqa: BLE001 - a bug met by input nobody foresaw: 500, one line
            self._logger.warning("request %r: %s: %s", request.path[:80], type(exc).__name__, exc)
            response = _text(500, "internal error")
        return self._count(response)

    async def _route(self, conn, request) -> Response | None:
        path, method = request.path.split("?", 1)[0], request.method
        if path == "/stream":
            if method != "GET":
                return _text(405, "the stream is a WebSocket: GET with Upgrade", {"Allow": "GET"})
            if len(self._clients) >= MAX_CLIENTS:
                self.stats["clients_refused"] += 1
                return _text(503, "too many clients", {"Retry-After": "5"})
            return None                 # websockets answers 426 to a GET without Upgrade
        if method not in ("GET", "HEAD"):
            return _text(405, "only GET and HEAD", {"Allow": "GET, HEAD"})
        head = method == "HEAD"
        if path in ("/", "/index.html"):
            return self._static_reply("index.html", request, head)
        if path.startswith("/static/"):
            name = path[len("/static/"):]
            if name in self._static:
                return self._static_reply(name, request, head)
            return _text(404, "no such file", head=head)
        if path.startswith("/models/"):
            return await self._model_reply(conn, path[len("/models/"):], request, head)
        return _text(404, "not found", head=head)

    def _static_reply(self, name: str, request, head: bool) -> Response:
        data, kind, etag = self._static[name]
        extra = {"Cache-Control": "no-cache", "ETag": etag}
        if name.endswith(".html"):
            # The page runs its own modules only and talks to this origin only (its stream
            # and models): anything a hostile stream smuggled in has nowhere to load from.
            extra["Content-Security-Policy"] = PAGE_POLICY
        if _matches(request, etag):
            return _response(304, b"", kind, extra)
        return _response(200, data, kind, extra, head)

    async def _model_reply(self, conn, model_id: str, request, head: bool) -> Response:
        if not _MODEL_ID.fullmatch(model_id):
            return _text(404, "a model id is 32 lowercase hex digits", head=head)
        self.stats["model_requests"] += 1
        etag = f'"{model_id}"'
        extra = {"Cache-Control": MODEL_CACHE_CONTROL, "ETag": etag}
        if _matches(request, etag):
            return _response(304, b"", "application/octet-stream", extra)
        if not head and self._model_sends >= MAX_MODEL_SENDS:
            return _text(503, "busy: too many model downloads", {"Retry-After": "1"})
        data = await asyncio.to_thread(self._models, model_id)
        # A file is served under its own id only (the trailer's first 16 bytes, spec/model.md).
        if data is None or len(data) < 64 or bytes(data[-32:-16]).hex() != model_id:
            return _text(404, f"no model {model_id} here", head=head)
        if not head:
            self._model_sends += 1
            conn.model_send = True
            self.stats["model_bytes_sent"] += len(data)
        return _response(200, bytes(data), "application/octet-stream", extra, head)

    # ------------------------------------------------------------ closing

    def close(self) -> None:
        """Close every connection and stop the thread (within a few seconds)."""
        if self._thread.is_alive() and self._stopped is not None:
            try:
                self._loop.call_soon_threadsafe(self._stopped.set)
            except RuntimeError:
                pass
            self._thread.join(10)

    def __enter__(self) -> WebServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
