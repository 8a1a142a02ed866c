"""The browser receiver's transport (web/server.py), from Python: no browser.

A WebSocket client (the websockets library) joining a running publisher gets the current
HEADER first, then every broadcast message byte for byte as a ZeroMQ subscriber gets it;
``/models/<id>`` serves the exact bytes, immutable, and nothing else (404 for other ids,
no path reaches a file); a client that never reads costs the others nothing; a client's
oversized or endless messages close it; and random, mutated and hostile HTTP requests
(benchmarks/bench_http_fuzz.py's generator) leave it serving.
"""

from __future__ import annotations

import asyncio
import hashlib
import random
import socket
import sys
import threading
import time
from pathlib import Path

import pytest
import zmq

websockets = pytest.importorskip("websockets", reason="the optional extra 'web' is not installed")

from websockets.asyncio.client import connect                            # noqa: E402
from websockets.exceptions import ConnectionClosed, InvalidStatus        # noqa: E402

from facecast.net import wire                                            # noqa: E402
from facecast.net.loopback import encode, moving_params, running, source_of   # noqa: E402
from facecast.net.publisher import Publisher                             # noqa: E402
from facecast.web import server as web_server                            # noqa: E402
from facecast.web.server import MODEL_CACHE_CONTROL, WebError, WebServer  # noqa: E402

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def fake_model(tag: bytes, size: int = 5000) -> tuple[str, bytes]:
    """(id, bytes) of a blob sealed like a model file (spec/model.md trailer): enough for
    the server, which checks only that the trailer names the id."""
    body = (tag * (size // len(tag) + 1))[:size]
    digest = hashlib.sha256(body).digest()
    return digest[:16].hex(), body + digest


def run(coro, timeout: float = 20.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def http_get(port: int, path: str, headers: dict | None = None, method: str = "GET") -> tuple[int, dict, bytes]:
    """(status, headers lower-cased, body) of one request on a fresh connection."""
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1"] + [f"{k}: {v}" for k, v in (headers or {}).items()]
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
        data = b""
        while True:
            chunk = sock.recv(1 << 16)
            if not chunk:
                break
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    status_line, *header_lines = head.decode("latin-1").split("\r\n")
    got = {}
    for line in header_lines:
        key, _, value = line.partition(":")
        got[key.strip().lower()] = value.strip()
    return int(status_line.split()[1]), got, body


@pytest.fixture()
def web():
    ident, data = fake_model(b"facecast-test-model")
    server = WebServer(0, models={ident: data}.get)
    server.model = (ident, data)
    yield server
    server.close()


# ---------------------------------------------------------------- the stream

def test_a_client_gets_the_header_first_then_the_zeromq_messages_byte_for_byte(model_file, loaded):
    pose, c = moving_params(loaded, 100, seed=3)
    header, packets = encode(loaded, pose, c, kbps=4.0, intra_seconds=0.2)
    pub = Publisher(model_file, "tcp://127.0.0.1:*", max_delay_ms=40)
    web = WebServer(0, models=pub._lookup)
    pub.web = web
    sub = zmq.Context.instance().socket(zmq.SUB)
    for topic in wire.TOPICS:
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(pub.endpoint)
    zmq_messages, ws_messages = [], []

    async def client():
        # Join after the stream has started: the first message must be the current HEADER.
        while pub.batcher.welcome is None:
            await asyncio.sleep(0.01)
        welcome = pub.batcher.welcome
        async with connect(f"ws://127.0.0.1:{web.port}/stream", max_size=None) as ws:
            try:
                while True:
                    message = await asyncio.wait_for(ws.recv(), 3.0)
                    ws_messages.append(message)
                    if message[1] >> 6 == wire.END:
                        break
            except asyncio.TimeoutError:
                pass
        return welcome

    try:
        with running(pub, source_of(header, packets), speed=2.0, warmup_s=0.3):
            end = time.monotonic() + 20
            ws_thread_result = {}
            t = threading.Thread(target=lambda: ws_thread_result.update(w=run(client(), 25)))
            t.start()
            while time.monotonic() < end:
                if sub.poll(100):
                    zmq_messages.append(sub.recv_multipart())
                    if zmq_messages[-1][0][1] >> 6 == wire.END:
                        break
            t.join(25)
    finally:
        sub.close(0)
        web.close()
    welcome = ws_thread_result["w"]
    assert ws_messages[0] == welcome                      # the HEADER first: the welcome itself
    assert wire.parse_message([ws_messages[0]]).envelope.kind == wire.HEADER
    assert all(type(m) is bytes for m in ws_messages)     # binary messages, never text
    flat = [m[0] for m in zmq_messages if len(m) == 1]
    assert len(flat) == len(zmq_messages)                 # version 2: one frame a message
    live = ws_messages[1:]
    assert len(live) >= 10
    start = flat.index(live[0])
    assert flat[start:start + len(live)] == live          # unchanged, in order, none missing
    assert live[-1][1] >> 6 == wire.END
    assert web.stats["dropped_slow"] == 0


def test_a_relay_sends_what_it_forwards_and_serves_the_models_it_cached(model_file, loaded, tmp_path):
    from facecast.net.relay import Relay

    pose, c = moving_params(loaded, 100, seed=4)
    header, packets = encode(loaded, pose, c, kbps=4.0, intra_seconds=0.2)
    pub = Publisher(model_file, "tcp://127.0.0.1:*", max_delay_ms=40)
    relay = Relay(pub.endpoint, "tcp://127.0.0.1:*", tmp_path / "cache")
    relay.web = web = WebServer(0, models=relay._lookup)
    got = []

    async def client():
        while relay.stats["models_fetched"] < 1:            # the relay has the model by now
            await asyncio.sleep(0.05)
        async with connect(f"ws://127.0.0.1:{web.port}/stream", max_size=None) as ws:
            try:
                while True:
                    got.append(await asyncio.wait_for(ws.recv(), 3.0))
                    if got[-1][1] >> 6 == wire.END:
                        break
            except asyncio.TimeoutError:
                pass

    try:
        with running(relay):
            with running(pub, source_of(header, packets), speed=1.0, warmup_s=0.5):
                run(client(), 30)
        model = http_get(web.port, f"/models/{pub.model_id}")
    finally:
        web.close()
    first = wire.parse_message([got[0]])
    assert first.envelope.kind == wire.HEADER and first.info["model_port"] == relay.model_port
    kinds = [m[1] >> 6 for m in got]
    assert kinds.count(wire.PACKET) >= 5 and kinds[-1] == wire.END
    assert model[0] == 200 and model[2] == model_file.read_bytes()    # from the relay's cache
    assert model[1]["cache-control"] == MODEL_CACHE_CONTROL


def test_a_client_that_never_reads_does_not_stall_the_publisher_or_a_fast_client(web):
    n, size = 2000, 8000
    got = []

    def message(k: int) -> bytes:
        return wire.packet_message(k, 0, [k.to_bytes(4, "little") + bytes(size)])[0]

    async def scenario():
        # A client that completes the handshake and then reads nothing at all.
        reader, writer = await asyncio.open_connection("127.0.0.1", web.port)
        writer.write(b"GET /stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                     b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
        await writer.drain()
        assert b" 101 " in await reader.readuntil(b"\r\n\r\n")
        async with connect(f"ws://127.0.0.1:{web.port}/stream", max_size=None) as fast:
            while web.stats["clients"] < 2:
                await asyncio.sleep(0.01)
            waits = []

            def publish():
                for k in range(n):
                    t0 = time.perf_counter()
                    web.forward([message(k)])
                    waits.append(time.perf_counter() - t0)
                    if k % 2 == 1:
                        time.sleep(0.002)          # at most 1000 messages a second, 8 MB/s

            feeder = threading.Thread(target=publish)
            feeder.start()
            try:
                while True:
                    data = await asyncio.wait_for(fast.recv(), 10.0)
                    got.append(int.from_bytes(data[6:10], "little"))
                    if got[-1] == n - 1:
                        break
            finally:
                feeder.join()
        writer.close()
        return max(waits)

    longest_wait = run(scenario(), 60)
    assert longest_wait < 0.5                              # forward never waits for a client
    assert got == sorted(got) and got[-1] == n - 1         # the fast client is not held back
    assert len(got) >= 0.8 * n                             # (a loaded machine may cost it a few)
    assert web.stats["dropped_slow"] > 0                   # the slow one lost messages, counted


def test_a_header_is_never_the_message_a_slow_client_loses():
    client = web_server._Client(ws=None)
    packet = wire.packet_message(0, 0, [bytes(1000)])[0]
    for _ in range(web_server.CLIENT_QUEUE_MESSAGES + 10):
        client.put(packet)
    assert len(client.queue) == web_server.CLIENT_QUEUE_MESSAGES and client.dropped == 10
    header = b"\xf2\x40" + bytes(60)
    assert client.put(header) == 1                          # the oldest packet made room
    assert client.queue[-1] == header and len(client.queue) == web_server.CLIENT_QUEUE_MESSAGES
    for _ in range(2 * web_server.CLIENT_QUEUE_MESSAGES):   # the packets after it cannot push it out
        client.put(packet)
    assert header in client.queue


def test_oversized_and_endless_incoming_messages_close_that_client_only(web):
    async def scenario():
        async with connect(f"ws://127.0.0.1:{web.port}/stream") as bystander:
            async with connect(f"ws://127.0.0.1:{web.port}/stream") as big:
                await big.send(bytes(web_server.MAX_INCOMING_BYTES + 1))
                with pytest.raises(ConnectionClosed) as closed:
                    await asyncio.wait_for(big.recv(), 5)
                assert closed.value.rcvd.code == 1009       # message too big
            async with connect(f"ws://127.0.0.1:{web.port}/stream") as chatty:
                with pytest.raises(ConnectionClosed) as closed:
                    for _ in range(web_server.MAX_INCOMING_MESSAGES + 10):
                        await chatty.send("hello")
                    await asyncio.wait_for(chatty.recv(), 5)
                assert closed.value.rcvd.code == 1008
            web.forward([b"\xf2\xc0\x01\x02\x03\x04"])
            assert await asyncio.wait_for(bystander.recv(), 5) == b"\xf2\xc0\x01\x02\x03\x04"

    run(scenario())
    assert web.stats["closed_for_incoming"] == 1


def test_clients_beyond_the_limit_are_refused(web, monkeypatch):
    monkeypatch.setattr(web_server, "MAX_CLIENTS", 2)

    async def scenario():
        async with connect(f"ws://127.0.0.1:{web.port}/stream"), connect(f"ws://127.0.0.1:{web.port}/stream"):
            while web.stats["clients"] < 2:
                await asyncio.sleep(0.01)
            with pytest.raises(InvalidStatus) as refused:
                async with connect(f"ws://127.0.0.1:{web.port}/stream"):
                    pass
            assert refused.value.response.status_code == 503

    run(scenario())


def test_only_version_2_messages_of_legal_size_are_forwarded(web):
    async def scenario():
        async with connect(f"ws://127.0.0.1:{web.port}/stream", max_size=None) as ws:
            while web.stats["clients"] < 1:
                await asyncio.sleep(0.01)
            web.forward([b"FCNW" + bytes(28), b"x"])                     # version 1: multipart
            web.forward([b"\xf2\x80" + bytes(wire.MAX_MESSAGE_BYTES)])   # over the largest size
            web.forward(b"\xf2\xc0\x00\x00\x00\x00")
            return await asyncio.wait_for(ws.recv(), 5)

    assert run(scenario()) == b"\xf2\xc0\x00\x00\x00\x00"
    assert web.stats["messages_skipped"] == 2


# ---------------------------------------------------------------- HTTP

def test_models_are_served_exactly_immutable_and_by_id_only(web):
    ident, data = web.model
    status, headers, body = http_get(web.port, f"/models/{ident}")
    assert status == 200 and body == data
    assert headers["content-length"] == str(len(data))
    assert headers["cache-control"] == MODEL_CACHE_CONTROL
    assert headers["etag"] == f'"{ident}"'
    assert headers["content-type"] == "application/octet-stream"
    status, _, body = http_get(web.port, f"/models/{ident}", {"If-None-Match": f'"{ident}"'})
    assert status == 304 and body == b""
    status, headers, body = http_get(web.port, f"/models/{ident}", method="HEAD")
    assert status == 200 and body == b"" and headers["content-length"] == str(len(data))
    other, _ = fake_model(b"another model")
    for path in (f"/models/{other}", f"/models/{ident.upper()}", f"/models/{ident}0", "/models/",
                 f"/models/{ident[:-1]}", f"/models/../models/{ident}", "/models/%2e%2e"):
        assert http_get(web.port, path)[0] == 404, path


def test_a_file_whose_trailer_names_another_id_is_not_served():
    ident, data = fake_model(b"one")
    _, wrong = fake_model(b"two")
    with WebServer(0, models={ident: wrong}.get) as web:
        assert http_get(web.port, f"/models/{ident}")[0] == 404


def test_the_page_and_its_modules_are_served_and_nothing_else(web):
    status, headers, body = http_get(web.port, "/")
    assert status == 200 and body == (web_server.STATIC / "index.html").read_bytes()
    assert headers["content-type"].startswith("text/html")
    assert "script-src 'self'" in headers["content-security-policy"]     # its own modules only
    for name in web_server.read_static():
        status, headers, body = http_get(web.port, f"/static/{name}")
        assert status == 200 and body == (web_server.STATIC / name).read_bytes(), name
        if name.endswith(".js"):
            assert headers["content-type"].startswith("text/javascript")   # ES modules need it
    secrets = [b"from facecast", b"root:x:0:0", b"import asyncio"]
    for path in ("/static/../server.py", "/static/..%2fserver.py", "/static/%2e%2e/server.py",
                 "/static/", "/static", "/../web/server.py", "/static//etc/passwd",
                 "/static/....//server.py", "/static/index.html/../../server.py", "/server.py",
                 "/static/" + "../" * 20 + "etc/passwd", "/static/app.js%00.py", "/__init__.py",
                 "/static/.%2e/.%2e/etc/passwd", "//etc/passwd", "/etc/passwd"):
        status, _, body = http_get(web.port, path)
        assert status == 404, path
        assert not any(s in body for s in secrets), path
    assert http_get(web.port, "/", method="POST")[0] in (400, 405)
    assert http_get(web.port, "/", method="DELETE")[0] == 405


def test_http_fuzz_leaves_it_serving(web, capfd):
    """benchmarks/bench_http_fuzz.py's generator against this server: every request gets an
    answer or a close, never a traceback, never a file; the page still works after."""
    sys.path.insert(0, str(BENCHMARKS))
    try:
        import bench_http_fuzz as fuzz
    finally:
        sys.path.remove(str(BENCHMARKS))
    ident, _ = web.model

    class WebTarget(fuzz.Target):
        name = "web"

        def paths(self, rng):
            return ["/", "/index.html", "/static/wire.js", "/static/bitstream.js", f"/models/{ident}",
                    "/stream", "/models/" + "0" * 32, "/static/nope.js", "/favicon.ico"]

        def traversal(self, rng):
            return ["/static/../server.py", "/static/..%2f__init__.py", "/../../../../etc/passwd",
                    "/models/../../etc/passwd", "/static/%2e%2e/%2e%2e/etc/passwd", "//etc/passwd"]

        def valid_requests(self, rng):
            return [fuzz.request("GET", "/"), fuzz.request("GET", "/static/wire.js"),
                    fuzz.request("GET", f"/models/{ident}"), fuzz.request("HEAD", "/"),
                    fuzz.request("GET", "/stream")]       # no Upgrade: 426 (a WebSocket stays open)

    target = WebTarget(Path("."), None)
    target.port = web.port
    outcomes = {}
    for i in range(400):
        rng = random.Random(1000 + i)
        kind, data = fuzz.generate(rng, target)
        # A request that looks complete is sent as a browser does (the connection left open);
        # one cut short is half-closed, else the server rightly waits for the rest (at most
        # OPEN_TIMEOUT_S, tested below).
        got = fuzz.exchange(web.port, data, 5.0, half_close=not data.endswith(b"\r\n\r\n"))
        outcomes[got["outcome"]] = outcomes.get(got["outcome"], 0) + 1
        assert got["outcome"] not in ("timeout", "connect_failed"), (kind, data[:200])
        assert not any(s in got.get("raw", b"") for s in (b"root:x:0:0", b"from facecast")), (kind, data[:200])
    assert outcomes.get("answered", 0) > 50              # the rest: closed (a body, a bad line)
    assert http_get(web.port, "/")[0] == 200
    assert http_get(web.port, f"/models/{ident}")[0] == 200
    err = capfd.readouterr().err
    assert "Traceback" not in err
    assert web.stats["internal_errors"] == 0, err[-2000:]


def test_connections_are_bounded_in_number_and_in_time(monkeypatch):
    monkeypatch.setattr(web_server, "MAX_CONNECTIONS", 3)
    monkeypatch.setattr(web_server, "OPEN_TIMEOUT_S", 1.0)
    with WebServer(0) as web:
        silent = [socket.create_connection(("127.0.0.1", web.port), timeout=10) for _ in range(3)]
        time.sleep(0.2)
        extra = socket.create_connection(("127.0.0.1", web.port), timeout=10)
        assert extra.recv(100) == b""                      # over the limit: closed at once
        start = time.monotonic()
        for sock in silent:                                # the silent ones: closed in time
            try:
                assert sock.recv(100) == b""
            except ConnectionResetError:
                pass
        assert time.monotonic() - start < 5
        assert http_get(web.port, "/")[0] == 200           # and the server serves on
        for sock in silent + [extra]:
            sock.close()
    assert web.stats["connections_refused"] >= 1


def test_without_the_extra_the_error_names_it(monkeypatch):
    monkeypatch.setattr(web_server, "websockets", None)
    with pytest.raises(WebError, match=r"--websocket 8080: needs the optional extra 'web'"):
        WebServer(8080)


def test_a_port_in_use_is_an_error_naming_the_option(web):
    with pytest.raises(WebError, match=rf"--websocket {web.port}: cannot listen on 127.0.0.1:{web.port}"):
        WebServer(web.port)
