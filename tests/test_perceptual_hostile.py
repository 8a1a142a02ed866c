"""A hostile client of ``facecast perceptual serve`` (issue 17): every malformed, lying,
oversized, deep or stalled request gets an answer or a close, never a traceback, and
the server keeps serving valid requests afterwards. What must keep holding: loopback
only (test_perceptual.py), no path traversal, parameterised SQL.

Requests are written on raw sockets, since urllib cannot send most of them; the client
never half-closes, so a server that waits for more than it was sent hangs the client
(and the test fails at the client's timeout instead of hanging).
"""

from __future__ import annotations

import json
import select
import socket
import sqlite3
import threading
import time
import urllib.error
import urllib.request

import pytest
from facecast.perceptual import server as server_module
from facecast.perceptual.server import serve_in_thread

REQUEST_TIMEOUT = server_module.REQUEST_TIMEOUT
MAX_BODY_BYTES = server_module.MAX_BODY_BYTES


@pytest.fixture(scope="module")
def served(perceptual_study):
    """The same study as test_perceptual.py's: tests t1, t2, one clip, three levels."""
    return perceptual_study


# ---------------------------------------------------------------- clients

def _raw(port: int, data: bytes, timeout: float = 5.0) -> dict:
    """Send ``data`` on a fresh connection (never half-closed) and read until the server
    closes: {"outcome": answered|closed|timeout|reset, "status", "json", "seconds"}."""
    start = time.monotonic()
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    reply, outcome = b"", "closed"
    try:
        sock.sendall(data)
        while True:
            chunk = sock.recv(65536)
            if not chunk:
                break
            reply += chunk
    except TimeoutError:
        outcome = "timeout"
    except (ConnectionResetError, BrokenPipeError):
        outcome = "reset"
    finally:
        sock.close()
    return _parse(reply, outcome, time.monotonic() - start)


def _parse(reply: bytes, outcome: str, seconds: float) -> dict:
    status, body = None, None
    if reply.startswith(b"HTTP/"):
        status = int(reply.split(b" ", 2)[1])
        if outcome == "closed":
            outcome = "answered"
        try:
            body = json.loads(reply.partition(b"\r\n\r\n")[2])
        except ValueError:
            body = None
    return {"outcome": outcome, "status": status, "json": body, "seconds": seconds}


def _post(port: int, path: str, body: bytes, length: str | None = "auto",
          extra: bytes = b"", timeout: float = 5.0) -> dict:
    head = f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n".encode()
    if length == "auto":
        length = str(len(body))
    if length is not None:
        head += f"Content-Length: {length}\r\n".encode()
    return _raw(port, head + extra + b"\r\n" + body, timeout)


def _call(url, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def _still_serving(port: int) -> None:
    url = f"http://127.0.0.1:{port}"
    assert _call(url + "/api/study")[0] == 200
    status, made = _call(url + "/api/participants", {"name": "after"})
    assert status == 201 and len(made["id"]) == 16


def _no_traceback(capfd) -> str:
    err = capfd.readouterr().err
    assert "Traceback" not in err, err
    return err


def _participant(port: int) -> tuple[str, int]:
    url = f"http://127.0.0.1:{port}"
    pid = _call(url + "/api/participants", {"name": "hostile"})[1]["id"]
    return pid, _call(f"{url}/api/participants/{pid}/next")[1]["trial"]["position"]


def _refused(got: dict, status: int, field: str | None = None) -> bool:
    return (got["outcome"] == "answered" and got["status"] == status and got["json"] is not None
            and (field is None or got["json"].get("error", "").startswith(field)))


# ---------------------------------------------------------------- Content-Length

def test_content_length_minus_one_is_refused_without_reading(served, capfd):
    _, port = served
    got = _post(port, "/api/participants", b'{"name": "x"}', length="-1")
    assert _refused(got, 400, "Content-Length"), got
    assert got["seconds"] < 2 and "negative" in got["json"]["error"]
    _still_serving(port)
    _no_traceback(capfd)


def test_a_huge_content_length_is_413_without_reading(served, capfd):
    _, port = served
    for length in (str(MAX_BODY_BYTES + 1), str(10 ** 12), str(2 ** 63), "9" * 5000):
        got = _post(port, "/api/participants", b"{}", length=length)
        assert _refused(got, 413), (length[:30], got)
        assert got["seconds"] < 2
    _still_serving(port)
    _no_traceback(capfd)


def test_a_non_numeric_content_length_is_400(served, capfd):
    _, port = served
    for length in ("abc", "12abc", "+2", "1_0", "0x10", "1e3", "2.0", "", "\u0662"):
        got = _post(port, "/api/participants", b"{}", length=length)
        assert _refused(got, 400, "Content-Length"), (length, got)
    got = _post(port, "/api/participants", b"{}", length="2", extra=b"Content-Length: 7\r\n")
    assert _refused(got, 400, "Content-Length"), got
    _still_serving(port)
    _no_traceback(capfd)


def test_a_post_without_content_length_is_411(served, capfd):
    _, port = served
    got = _post(port, "/api/participants", b"", length=None)
    assert _refused(got, 411, "Content-Length"), got
    got = _post(port, "/api/participants", b"2\r\n{}\r\n0\r\n\r\n", length=None,
                extra=b"Transfer-Encoding: chunked\r\n")
    assert _refused(got, 411), got
    _still_serving(port)
    _no_traceback(capfd)


# ---------------------------------------------------------------- stalled clients

def test_a_request_that_never_arrives_ends_within_the_timeout(served, capfd):
    """A body shorter than declared, a request line never finished, a silent connection:
    all three at once, each answered (408) or closed within REQUEST_TIMEOUT seconds."""
    _, port = served
    head = b"POST /api/participants HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n"
    stalled = {"short body": head + b'{"name": "', "partial line": b"GET /api/stu", "silent": b""}
    got = {}

    def client(name, data):
        got[name] = _raw(port, data, timeout=REQUEST_TIMEOUT + 8)

    threads = [threading.Thread(target=client, args=item) for item in stalled.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join(REQUEST_TIMEOUT + 15)
    assert set(got) == set(stalled)
    for name, reply in got.items():
        assert reply["outcome"] in ("answered", "closed", "reset"), (name, reply)
        assert reply["seconds"] < REQUEST_TIMEOUT + 3, (name, reply)
    assert got["short body"]["status"] == 408, got["short body"]
    _still_serving(port)
    _no_traceback(capfd)


def test_a_request_trickled_byte_by_byte_ends_at_the_deadline(served, capfd, monkeypatch):
    """Each byte within the per-read timeout, but the whole request must arrive by
    REQUEST_DEADLINE (2 s here) after the connection."""
    _, port = served
    monkeypatch.setattr(server_module.Handler, "request_deadline", 2.0)
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    start, ended = time.monotonic(), None
    try:
        for byte in b"GET /api/study HTTP/1.1\r\nX-Slow: " + b"a" * 1000:
            if time.monotonic() - start > 8:
                break
            try:
                sock.send(bytes([byte]))
            except OSError:
                ended = time.monotonic() - start
                break
            if select.select([sock], [], [], 0.25)[0]:
                try:
                    sock.recv(65536)
                except OSError:
                    pass
                ended = time.monotonic() - start
                break
    finally:
        sock.close()
    assert ended is not None and ended < 2.0 + 2.0, ended
    _still_serving(port)
    _no_traceback(capfd)


# ---------------------------------------------------------------- JSON

def test_deep_json_is_refused(served, capfd):
    _, port = served
    near_limit = b"[" * (MAX_BODY_BYTES - 96)                 # deep, but within the size limit
    for body in (near_limit, b'{"a":' * 800, b"[" * 100_000, b'{"name": ' + b"[" * 2000 + b"]" * 2000 + b"}"):
        got = _post(port, "/api/participants", body)
        assert got["outcome"] == "answered" and got["status"] in (400, 413), (body[:20], got)
        assert got["json"] is not None, got
    # brackets inside a string are text, not nesting
    status, made = _call(f"http://127.0.0.1:{port}/api/participants", {"name": "[" * 100 + "{" * 100})
    assert status == 201, made
    _still_serving(port)
    _no_traceback(capfd)


# ---------------------------------------------------------------- fields

def _answers_refused(port, cases) -> list:
    """POST each raw JSON body of ``cases`` [(field, text)] as an answer; the ones not
    answered 400 with an error naming ``field``."""
    pid, position = _participant(port)
    wrong = []
    for field, text in cases:
        text = text.replace("POS", str(position))
        got = _post(port, f"/api/participants/{pid}/answers", text.encode())
        if not _refused(got, 400, field):
            wrong.append((field, text[:60], got["outcome"], got["status"], got["json"]))
    # and a valid answer is still taken
    status, state = _call(f"http://127.0.0.1:{port}/api/participants/{pid}/answers",
                          {"position": position, "level": 0.5, "seconds": 1.5, "moves": 2})
    assert status == 200 and state["answered"] == 1, state
    return wrong


def test_malformed_numbers_are_400_naming_the_field(served, capfd):
    _, port = served
    big = str(2 ** 70)
    cases = [("position", f'{{"position": {big}, "level": 0.5}}'),
             ("position", '{"position": -1, "level": 0.5}'),
             ("position", '{"position": "0", "level": 0.5}'),
             ("position", '{"position": 1.5, "level": 0.5}'),
             ("position", '{"position": true, "level": 0.5}'),
             ("position", '{"position": [0], "level": 0.5}'),
             ("level", '{"position": POS, "level": true}'),
             ("level", '{"position": POS, "level": "0.5"}'),
             ("level", '{"position": POS, "level": 1e400}'),
             ("level", '{"position": POS, "level": -0.5}'),
             ("level", '{"position": POS, "level": {}}'),
             ("level", '{"position": POS, "level": ' + "9" * 400 + '}'),
             ("seconds", '{"position": POS, "level": 0.5, "seconds": "abc"}'),
             ("seconds", '{"position": POS, "level": 0.5, "seconds": -3}'),
             ("seconds", '{"position": POS, "level": 0.5, "seconds": 1e300}'),
             ("seconds", '{"position": POS, "level": 0.5, "seconds": true}'),
             ("moves", f'{{"position": POS, "level": 0.5, "moves": {big}}}'),
             ("moves", '{"position": POS, "level": 0.5, "moves": 1.5}'),
             ("moves", '{"position": POS, "level": 0.5, "moves": "3"}'),
             ("moves", '{"position": POS, "level": 0.5, "moves": -1}')]
    assert _answers_refused(port, cases) == []
    _still_serving(port)
    _no_traceback(capfd)


def test_nan_and_infinity_are_400_naming_the_field(served, capfd):
    _, port = served
    cases = [("position", '{"position": NaN, "level": 0.5}'),
             ("level", '{"position": POS, "level": NaN}'),
             ("level", '{"position": POS, "level": Infinity}'),
             ("seconds", '{"position": POS, "level": 0.5, "seconds": NaN}'),
             ("seconds", '{"position": POS, "level": 0.5, "seconds": Infinity}'),
             ("moves", '{"position": POS, "level": 0.5, "moves": -Infinity}')]
    assert _answers_refused(port, cases) == []
    _still_serving(port)
    _no_traceback(capfd)


def test_a_name_that_is_not_text_is_400(served, capfd):
    _, port = served
    for text in ('{"name": "\\ud800"}', '{"name": 123}', '{"name": {"a": 1}}', '{"name": ["x"]}'):
        got = _post(port, "/api/participants", text.encode())
        assert _refused(got, 400, "name"), (text, got)
    _still_serving(port)
    _no_traceback(capfd)


# ---------------------------------------------------------------- the last resort

def test_a_handler_exception_is_a_500_and_one_line(served, capfd, monkeypatch):
    study, port = served
    pid, _ = _participant(port)
    capfd.readouterr()

    def boom(*args):
        raise RuntimeError("boom\nsecond line")

    monkeypatch.setattr(study, "trial_view", boom)
    got = _raw(port, f"GET /api/participants/{pid}/next HTTP/1.1\r\nHost: x\r\n\r\n".encode())
    assert got["outcome"] == "answered" and got["status"] == 500 and got["json"], got
    monkeypatch.undo()
    _still_serving(port)
    err = _no_traceback(capfd)
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "RuntimeError" in lines[0] and "boom" in lines[0], err


def test_too_many_connections_are_answered_503(served, capfd, monkeypatch):
    study, _ = served
    monkeypatch.setattr(server_module, "MAX_CONNECTIONS", 2, raising=False)
    server, _ = serve_in_thread(study, 0)
    port = server.server_port
    idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(2)]
    try:
        time.sleep(0.5)                                  # both accepted, each holding a thread
        got = _raw(port, b"GET /api/study HTTP/1.1\r\nHost: x\r\n\r\n")
        assert got["outcome"] in ("answered", "reset") and got["status"] in (503, None), got
        assert got["status"] == 503, got
    finally:
        for sock in idle:
            sock.close()
    try:
        for _ in range(20):                              # the idle ones' threads end on EOF
            if _raw(port, b"GET /api/study HTTP/1.1\r\nHost: x\r\n\r\n")["status"] == 200:
                break
            time.sleep(0.1)
        _still_serving(port)
    finally:
        server.shutdown()
        server.server_close()
    _no_traceback(capfd)


def test_an_unparsable_request_gets_a_status_line(served, capfd):
    _, port = served
    for data in (b"\x16\x03\x01\x02\x00garbage\r\n\r\n", b"GET / HTTP/1.1 extra\r\n\r\n",
                 b"GET / HTTP/9.9\r\n\r\n", b"GET / FTP/1.0\r\n\r\n", b"FETCH /\r\n\r\n",
                 b"GET / HTTP/1.1\r\n" + b"".join(b"X-%d: v\r\n" % k for k in range(150)) + b"\r\n"):
        got = _raw(port, data)
        assert got["outcome"] == "answered" and 400 <= got["status"] < 600, (data[:30], got)
    _still_serving(port)
    _no_traceback(capfd)


# ---------------------------------------------------------------- what keeps holding

def test_path_traversal_is_still_refused(served, capfd):
    _, port = served
    for path in ("/media/../answers.sqlite", "/media/..%2fanswers.sqlite", "/static/../server.py",
                 "/static/%2e%2e/store.py", "/media/" + "../" * 12 + "etc/passwd", "/media/%00.jpg",
                 "//etc/passwd", "/media/" + "0" * 20 + ".jpg/../../answers.sqlite",
                 "http://127.0.0.1/../answers.sqlite", "/media/" + "a" * 60000):
        got = _raw(port, f"GET {path} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
        assert got["outcome"] == "answered" and got["status"] in (400, 404, 414), (path[:40], got)
    _still_serving(port)
    _no_traceback(capfd)


def test_sql_stays_parameterised(served, capfd):
    study, port = served
    name = "x'); DROP TABLE trials; --"
    status, made = _call(f"http://127.0.0.1:{port}/api/participants", {"name": name})
    assert status == 201
    conn = sqlite3.connect(study.db_path)
    try:
        stored = conn.execute("SELECT name FROM participants WHERE id=?", (made["id"],)).fetchone()
        trials = conn.execute("SELECT COUNT(*) FROM trials WHERE participant=?", (made["id"],)).fetchone()
    finally:
        conn.close()
    assert stored == (name,) and trials[0] == study.total
    _still_serving(port)
    _no_traceback(capfd)
