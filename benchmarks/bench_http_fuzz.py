"""Fuzz an HTTP server of facecast over loopback: random and mutated requests, each on
its own connection, and stalled clients beside them (issue 17).

The server runs in a subprocess (``python -m facecast ...``) on 127.0.0.1, port 0, with
its stderr captured to a file. N requests (default 10,000) are generated from a seed:
valid requests and byte-level mutations of them; random methods, paths (traversal
attempts included), HTTP versions and headers; Content-Length lies (negative, huge,
non-numeric, repeated, shorter and longer than the body); JSON bodies random, mutated,
deep or with NaN/Infinity/huge numbers in the study's fields; requests cut short; raw
garbage bytes. Each is sent on a fresh connection that is then half-closed (so a
request cut short is seen as ended), and the reply is read with a short timeout.
Meanwhile ``--slow`` clients that stop sending (silent, a body shorter than declared,
headers never finished, a byte every 2 s) measure how long the server keeps them.

Prints one JSON object: requests sent, answered (counts by status), closed without an
answer, resets, timeouts, tracebacks and other lines on the server's stderr, any reply
that leaked a file (SQLite header, /etc/passwd, Python source), the server's RSS and
threads before and after, the stalled clients' fate, and whether a valid session still
works afterwards. Exit status 1 if the target (no timeout, no traceback, no leak, valid
afterwards, every stalled client closed) is missed.

    python benchmarks/bench_http_fuzz.py [--server perceptual|liveview] [--requests 10000] [--seed 0]

Another server is added as a ``Target`` subclass in ``TARGETS``: it says how to start
it (``command``; the port is read from its stderr by ``ready``), which requests are
valid (``valid_requests``), which paths and POST fields to aim at, which secret files
must never be served, how to check it still works (``check_alive``), and how long a
stalled client may be kept (``stall_limits``). ``LiveViewTarget`` (``--server liveview``) is
the player's live view (``player/liveview.py``): a ``command`` running
``python -c "from facecast.player.liveview import LiveView; ..."`` that prints its port
and feeds it a stub frame 25 times a second, paths ``/``, ``/state.json``, ``/frame.jpg``,
``/stream.mjpg`` (a reply is counted once its status line arrives, so an endless stream
is fine), no POST fields.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import re
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OUT

HOST = "127.0.0.1"


# ---------------------------------------------------------------- targets

class Target:
    """A server to fuzz; subclasses fill in the study-specific parts."""

    name = "?"
    ready = re.compile(r"http://127\.0\.0\.1:(\d+)/")     # a line on stderr giving the port
    secrets: tuple[bytes, ...] = (b"SQLite format 3\x00", b"root:x:0:0", b"from facecast")

    def __init__(self, work: Path, args):
        self.work, self.args = work, args
        self.proc: subprocess.Popen | None = None
        self.port = 0
        self.stderr_path = work / f"{self.name}.stderr"

    # --- to fill in
    def prepare(self) -> None:
        """Make whatever the server needs on disk (before ``command``)."""

    def command(self) -> list[str]:
        raise NotImplementedError

    def discover(self) -> None:
        """Learn ids and file names from the running server (after ``start``)."""

    def valid_requests(self, rng: random.Random) -> list[bytes]:
        """A few valid raw requests (the seeds of mutation)."""
        raise NotImplementedError

    def paths(self, rng: random.Random) -> list[str]:
        return ["/"]

    def traversal(self, rng: random.Random) -> list[str]:
        return []

    def post_paths(self, rng: random.Random) -> list[str]:
        return []

    def fields(self) -> list[str]:
        return []

    def check_alive(self) -> bool:
        return http(self.port, "GET", "/")[0] == 200

    def stall_limits(self) -> dict:
        """Seconds a stalled client may be kept: {"per_read": s, "deadline": s}."""
        return {"per_read": 10.0, "deadline": 30.0}

    # --- common
    def start(self, wait: float = 600.0) -> None:
        self.prepare()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(self.stderr_path, "wb") as err:
            self.proc = subprocess.Popen(self.command(), stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, stderr=err, env=env, cwd=self.work)
        end = time.monotonic() + wait
        while time.monotonic() < end:
            m = self.ready.search(self.stderr_path.read_text(errors="replace"))
            if m:
                self.port = int(m.group(1))
                self.discover()
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        self.stop()
        sys.exit(f"{self.name}: the server did not start:\n"
                 + self.stderr_path.read_text(errors="replace")[-2000:])

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    def status(self) -> dict:
        """VmRSS, VmHWM (kB) and Threads of the server process."""
        out = {}
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                key, _, value = line.partition(":")
                if key in ("VmRSS", "VmHWM", "Threads"):
                    out[key] = int(value.split()[0])
        except OSError:
            pass
        return out

    def stderr_report(self, skip: int) -> dict:
        text = self.stderr_path.read_text(errors="replace")
        lines = [ln for ln in text.splitlines()[skip:] if ln.strip()]
        return {"tracebacks": sum("Traceback (most recent call last)" in ln for ln in lines),
                "stderr_lines": len(lines), "stderr_sample": [ln[:200] for ln in lines[:5]]}


class PerceptualTarget(Target):
    """``facecast perceptual serve`` on a small study of the synthetic talker (or --model/--corpus)."""

    name = "perceptual"

    def prepare(self) -> None:
        if self.args.model and self.args.corpus:
            self.model, self.corpus = Path(self.args.model), Path(self.args.corpus)
            return
        from facecast.corpus.reader import Corpus, open_corpus
        from facecast.corpus.synthetic import write_synthetic_corpus
        from facecast.model.build import build_model
        from facecast.model.modelio import save_model

        self.corpus = write_synthetic_corpus(self.work / "corpus", n_clips=4, n_frames=30,
                                             progress=False)
        corpus = open_corpus(self.corpus)
        model = build_model(Corpus(corpus.root, corpus.clips[:3]), variance=1.0, sub_variance=1.0,
                            progress=False)[0]
        self.model = self.work / "model.fcm"
        save_model(model, self.model)

    def command(self) -> list[str]:
        self.db = self.work / "answers.sqlite"
        return [sys.executable, "-m", "facecast", "perceptual", "serve", str(self.model),
                str(self.corpus), "--port", "0", "--db", str(self.db), "--tests", "t1,t2",
                "--degradations", "gaussian_blur", "--clips", "1", "--levels", "3",
                "--frames", "4", "--repeats", "3", "-q"]

    def discover(self) -> None:
        catalogue = json.loads((self.work / "answers.sqlite.media" / "catalogue.json").read_text())
        self.media = sorted({e["file"] for clips in catalogue["tests"].values() for e in clips.values()}
                            | {e["file"] for d in catalogue["refs"].values() for ladder in d.values()
                               for e in ladder})
        self.pids = []
        for k in range(3):
            _, body = http(self.port, "POST", "/api/participants", {"name": f"seed{k}"})
            self.pids.append(json.loads(body)["id"])

    def paths(self, rng: random.Random) -> list[str]:
        pid = rng.choice(self.pids)
        return ["/", "/index.html", "/static/app.js", "/static/style.css", "/static/index.html",
                "/api/study", f"/api/participants/{pid}/next", f"/api/participants/{pid}/answers",
                "/api/participants", "/media/" + rng.choice(self.media), "/api/study?x=1"]

    def traversal(self, rng: random.Random) -> list[str]:
        name = rng.choice(self.media)
        return ["/media/../answers.sqlite", "/media/..%2fanswers.sqlite", "/media/%2e%2e/answers.sqlite",
                "/static/../server.py", "/static/..%2f..%2fstore.py", f"/media/{name}/../../answers.sqlite",
                "/media/../../answers.sqlite.media/catalogue.json", "/../../../../etc/passwd",
                "/static/....//....//etc/passwd", "/media/%c0%ae%c0%ae/answers.sqlite",
                "/media/..\\..\\answers.sqlite", "/media/%00.jpg", f"/media/{name}%00.txt",
                "//etc/passwd", "/api/participants/../../answers.sqlite",
                "http://127.0.0.1/../answers.sqlite", "/media/" + "../" * 40 + "etc/passwd"]

    def post_paths(self, rng: random.Random) -> list[str]:
        pid = rng.choice(self.pids)
        return ["/api/participants", f"/api/participants/{pid}/answers",
                f"/api/participants/{'0' * 16}/answers", "/api/study"]

    def fields(self) -> list[str]:
        return ["name", "position", "level", "seconds", "moves"]

    def valid_requests(self, rng: random.Random) -> list[bytes]:
        pid = rng.choice(self.pids)
        answer = {"position": rng.randrange(6), "level": rng.choice([0, 0.5, 1.0]),
                  "seconds": round(rng.uniform(0, 30), 3), "moves": rng.randrange(20)}
        return [request("GET", "/"), request("GET", "/static/app.js"), request("GET", "/api/study"),
                request("GET", "/media/" + rng.choice(self.media)),
                request("GET", f"/api/participants/{pid}/next"),
                request("POST", "/api/participants", json.dumps({"name": "fuzz"}).encode()),
                request("POST", f"/api/participants/{pid}/answers", json.dumps(answer).encode())]

    def check_alive(self) -> bool:
        try:
            ok = http(self.port, "GET", "/api/study")[0] == 200
            status, body = http(self.port, "POST", "/api/participants", {"name": "after the fuzz"})
            pid = json.loads(body)["id"]
            ok &= status == 201
            status, body = http(self.port, "GET", f"/api/participants/{pid}/next")
            position = json.loads(body)["trial"]["position"]
            status, body = http(self.port, "POST", f"/api/participants/{pid}/answers",
                                {"position": position, "level": 0.5, "seconds": 2.0, "moves": 1})
            ok &= status == 200 and json.loads(body)["answered"] == 1
            ok &= http(self.port, "GET", "/media/" + self.media[0])[0] == 200
            import sqlite3
            conn = sqlite3.connect(self.db)
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            conn.close()
            return bool(ok) and {"meta", "tests", "participants", "trials"} <= tables
        except (OSError, ValueError, KeyError, TypeError):
            return False

    def stall_limits(self) -> dict:
        from facecast.perceptual import server
        return {"per_read": getattr(server, "REQUEST_TIMEOUT", 10.0),
                "deadline": getattr(server, "REQUEST_DEADLINE", 30.0)}


class LiveViewTarget(Target):
    """The player's live view (player/liveview.py) on port 0, fed by a stub frame source: a
    64x80 frame whose colour changes, and a state map, 25 times a second."""

    name = "liveview"
    ready = re.compile(r"live view at http://127\.0\.0\.1:(\d+)/")
    SOURCE = """
import signal, sys, threading
import numpy as np
from facecast.player.liveview import LiveView
view = LiveView(0, label="fuzz")
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *a: stop.set())
signal.signal(signal.SIGTERM, lambda *a: stop.set())
print(f"live view at {view.url}", file=sys.stderr, flush=True)
k = 0
while not stop.is_set():
    frame = np.zeros((64, 80, 3), np.uint8)
    frame[..., k % 3] = (7 * k) % 256
    view.update(frame, {"model": "fuzz", "state": "playing", "frames": k, "fps": 25.0})
    k += 1
    stop.wait(0.04)
view.close()
"""

    def command(self) -> list[str]:
        return [sys.executable, "-c", self.SOURCE]

    def paths(self, rng: random.Random) -> list[str]:
        return ["/", "/index.html", "/state.json", "/frame.jpg", "/stream.mjpg", "/state.json?x=1",
                "/frame.jpg?" + "a" * rng.choice([1, 100, 5000]), "/favicon.ico", "/index.htm"]

    def traversal(self, rng: random.Random) -> list[str]:
        return ["/../../../../etc/passwd", "/..%2f..%2f..%2fetc%2fpasswd", "/frame.jpg/../../etc/passwd",
                "//etc/passwd", "/%2e%2e/%2e%2e/etc/passwd", "/state.json/..", "/....//....//etc/passwd",
                "/..\\..\\etc\\passwd", "/%00", "/index.html%00.jpg", "http://127.0.0.1/../etc/passwd",
                "/" + "../" * 40 + "etc/passwd", "/proc/self/environ", "/liveview.py"]

    def valid_requests(self, rng: random.Random) -> list[bytes]:
        return [request("GET", "/"), request("GET", "/state.json"), request("GET", "/frame.jpg"),
                request("GET", "/stream.mjpg"), request("HEAD", "/state.json"),
                request("GET", "/index.html", version="HTTP/1.0")]

    def check_alive(self) -> bool:
        try:
            ok = http(self.port, "GET", "/")[0] == 200
            status, body = http(self.port, "GET", "/state.json")
            ok &= status == 200 and json.loads(body)["state"] == "playing"
            status, body = http(self.port, "GET", "/frame.jpg")
            ok &= status == 200 and body[:2] == b"\xff\xd8"
            got = exchange(self.port, request("GET", "/stream.mjpg"), 5.0)
            ok &= got["status"] == 200 and b"--facecastframe" in got["raw"]
            return bool(ok)
        except (OSError, ValueError, KeyError, TypeError):
            return False

    def stall_limits(self) -> dict:
        from facecast.player import liveview
        return {"per_read": getattr(liveview, "REQUEST_TIMEOUT", 10.0),
                "deadline": getattr(liveview, "REQUEST_DEADLINE", 30.0)}


TARGETS = {"perceptual": PerceptualTarget, "liveview": LiveViewTarget}


# ---------------------------------------------------------------- HTTP on raw sockets

def request(method: str, path: str, body: bytes | None = None, version: str = "HTTP/1.1",
            headers: list[tuple[str, str]] | None = None) -> bytes:
    head = [f"{method} {path} {version}", f"Host: {HOST}", "User-Agent: facecast-fuzz"]
    if body is not None:
        head += ["Content-Type: application/json", f"Content-Length: {len(body)}"]
    head += [f"{k}: {v}" for k, v in headers or []]
    return ("\r\n".join(head) + "\r\n\r\n").encode("utf-8", "surrogateescape") + (body or b"")


def http(port: int, method: str, path: str, obj=None, timeout: float = 10.0) -> tuple[int, bytes]:
    """A plain valid request; (status, body)."""
    body = None if obj is None else json.dumps(obj).encode()
    got = exchange(port, request(method, path, body), timeout)
    return got["status"] or 0, got["body"]


def exchange(port: int, data: bytes, timeout: float, half_close: bool = True,
             limit: int = 1 << 20) -> dict:
    """Send ``data`` on a new connection, read the reply until the server closes;
    outcome answered|answered_http09|closed|reset|timeout (answered: a status line arrived;
    answered_http09: bytes but no status line; closed: not a byte)."""
    start = time.monotonic()
    reply, outcome = b"", "closed"
    try:
        sock = socket.create_connection((HOST, port), timeout=timeout)
    except OSError as exc:
        return {"outcome": "connect_failed", "status": None, "body": b"", "seconds": 0.0,
                "error": str(exc)}
    try:
        try:
            sock.sendall(data)
            if half_close:
                sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass                                   # the server may refuse (and close) before we finish
        deadline = start + timeout
        while len(reply) < limit:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            sock.settimeout(left)
            chunk = sock.recv(65536)
            if not chunk:
                break
            reply += chunk
            if reply.startswith(b"HTTP/") and b"\r\n" in reply and time.monotonic() - start > 1.0:
                break                              # an answer that streams on (a live view)
    except TimeoutError:
        outcome = "timeout"
    except (ConnectionResetError, BrokenPipeError):
        outcome = "reset"
    finally:
        sock.close()
    status = None
    m = re.match(rb"HTTP/\d\.\d (\d{3})", reply)
    if m:
        status, outcome = int(m.group(1)), "answered"
    elif reply and outcome == "closed":
        outcome = "answered_http09"                # a reply without a status line: Python's
                                                   # http.server answers a request line it
                                                   # cannot parse as HTTP/0.9 would
    return {"outcome": outcome, "status": status, "body": reply.partition(b"\r\n\r\n")[2],
            "raw": reply, "seconds": time.monotonic() - start}


# ---------------------------------------------------------------- generators

METHODS = ["GET"] * 6 + ["POST"] * 6 + ["HEAD", "PUT", "DELETE", "OPTIONS", "PATCH", "TRACE",
                                         "CONNECT", "get", "post", "G\x00T", "", "PRI", "POST /x"]
VERSIONS = ["HTTP/1.1"] * 5 + ["HTTP/1.0"] * 3 + ["HTTP/2.0", "HTTP/0.9", "HTTP/1.", "HTTP/11.1",
                                                  "http/1.1", "", "HTTP/1.1 x", "HTTP/1.1\x00"]
LIES = ["-1", "-0", "-100", "99999999999999999999", str(2 ** 63), str(2 ** 64 + 1), "9" * 5000,
        "abc", "12abc", "+5", " 5 ", "5,5", "0x10", "1e3", "2.0", "", "\u0662", "1_0", "4097",
        "1000000", "0"]
SCALARS = ["0", "1", "-1", "0.5", "1.5", "-0.0", "1e400", "-1e400", "NaN", "Infinity", "-Infinity",
           str(2 ** 31), str(2 ** 63), str(2 ** 70), "9" * 4000, "true", "false", "null", '""',
           '"0.5"', '"\\ud800"', '"\\u0000"', '"x"', "[]", "{}", "[0]", '{"a": 1}',
           '"' + "A" * 3000 + '"', "0.1e-400", "01", "1.", ".5", "- 1", '"\\"', "tru"]


def rand_value(rng: random.Random, depth: int = 0) -> str:
    r = rng.random()
    if depth > 3 or r < 0.6:
        return rng.choice(SCALARS)
    if r < 0.8:
        return "[" + ", ".join(rand_value(rng, depth + 1) for _ in range(rng.randrange(4))) + "]"
    return "{" + ", ".join(f'"{rng.choice(["a", "name", "level", "position", ""])}": '
                           f"{rand_value(rng, depth + 1)}" for _ in range(rng.randrange(4))) + "}"


def rand_body(rng: random.Random, target: Target) -> bytes:
    r = rng.random()
    fields = target.fields() or ["a"]
    if r < 0.5:                                   # the study's fields, some of them wrong
        keep = [f for f in fields if rng.random() < 0.7]
        return ("{" + ", ".join(f'"{f}": {rand_value(rng) if rng.random() < 0.6 else rng.choice(["0", "0.5", "3"])}'
                                for f in keep) + "}").encode("utf-8", "surrogateescape")
    if r < 0.65:                                  # deep
        k = rng.choice([10, 33, 100, 1000, 4000, 100_000])
        open_, close = rng.choice([("[", "]"), ('{"a":', "}")])
        return (open_ * k + ("" if rng.random() < 0.5 else "1" + close * k)).encode()
    if r < 0.8:
        return rand_value(rng).encode("utf-8", "surrogateescape")
    if r < 0.9:
        return rng.randbytes(rng.randrange(0, 300))
    return mutate(rng, json.dumps({f: 0.5 for f in fields}).encode())


def mutate(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randrange(1, 6)):
        op = rng.randrange(7)
        i = rng.randrange(len(b) + 1)
        if op == 0 and b:                          # flip a bit
            j = rng.randrange(len(b))
            b[j] ^= 1 << rng.randrange(8)
        elif op == 1:                              # insert random bytes
            b[i:i] = rng.randbytes(rng.randrange(1, 16))
        elif op == 2 and b:                        # delete a span
            del b[i:i + rng.randrange(1, 32)]
        elif op == 3 and b:                        # duplicate a span
            b[i:i] = b[i:i + rng.randrange(1, 64)]
        elif op == 4:                              # insert a line break or a special byte
            b[i:i] = rng.choice([b"\r\n", b"\n", b"\r", b"\x00", b":", b" ", b"\r\n\r\n", b"\t"])
        elif op == 5:                              # replace a digit run with an extreme number
            m = list(re.finditer(rb"\d+", bytes(b)))
            if m:
                s = rng.choice(m)
                b[s.start():s.end()] = rng.choice(LIES).encode("utf-8")
        elif op == 6:
            del b[i:]                              # truncate
    return bytes(b)


def rand_headers(rng: random.Random) -> list[tuple[str, str]]:
    pool = [("Connection", rng.choice(["keep-alive", "close", "upgrade", "\x00"])),
            ("Accept", "*/*"), ("Cookie", "a=" + "b" * rng.randrange(10, 5000)),
            ("X-Junk", rng.randbytes(rng.randrange(1, 40)).decode("latin-1")),
            ("Expect", "100-continue"), ("Transfer-Encoding", rng.choice(["chunked", "gzip, chunked", "x"])),
            ("Content-Type", rng.choice(["text/plain", "application/json; charset=utf-16", ""])),
            ("Host", rng.choice(["", "evil.example", "127.0.0.1:1", "a" * 300])),
            ("Range", "bytes=0-1,2-3"), ("If-Modified-Since", "yesterday")]
    return rng.sample(pool, rng.randrange(0, 4))


def generate(rng: random.Random, target: Target) -> tuple[str, bytes]:
    """One request: (its kind, its bytes)."""
    kind = rng.choices(["valid", "mutated", "method_path", "length_lie", "json_body", "headers",
                        "truncated", "garbage"], [10, 25, 15, 15, 15, 8, 6, 6])[0]
    if kind == "valid":
        return kind, rng.choice(target.valid_requests(rng))
    if kind == "mutated":
        return kind, mutate(rng, rng.choice(target.valid_requests(rng)))
    if kind == "method_path":
        r = rng.random()
        if r < 0.4:
            path = rng.choice(target.traversal(rng) or ["/../etc/passwd"])
        elif r < 0.7:
            path = rng.choice(target.paths(rng))
        elif r < 0.85:
            path = "/" + rng.randbytes(rng.randrange(0, 60)).decode("latin-1")
        else:
            path = rng.choice(["*", "", "/" + "a" * rng.choice([300, 66000]), "/%", "/%zz", "?"])
        body = rand_body(rng, target) if rng.random() < 0.3 else None
        return kind, request(rng.choice(METHODS), path, body, rng.choice(VERSIONS), rand_headers(rng))
    if kind == "length_lie":
        body = rand_body(rng, target) if rng.random() < 0.6 else b'{"name": "lie"}'
        lie = rng.choice(LIES + [str(len(body) + rng.randrange(1, 500)),
                                 str(max(0, len(body) - rng.randrange(1, 20)))])
        paths = target.post_paths(rng) or target.paths(rng)
        head = (f"POST {rng.choice(paths)} HTTP/1.1\r\nHost: {HOST}\r\nContent-Length: {lie}\r\n"
                + ("Content-Length: 3\r\n" if rng.random() < 0.1 else "") + "\r\n")
        return kind, head.encode("utf-8") + body
    if kind == "json_body":
        body = rand_body(rng, target)
        paths = target.post_paths(rng) or target.paths(rng)
        return kind, request("POST", rng.choice(paths), body, rng.choice(["HTTP/1.1", "HTTP/1.0"]))
    if kind == "headers":
        r = rng.random()
        base = rng.choice(target.valid_requests(rng))
        head, _, body = base.partition(b"\r\n\r\n")
        if r < 0.2:
            extra = b"".join(b"X-H%d: v\r\n" % k for k in range(rng.choice([99, 101, 150, 1000])))
        elif r < 0.4:
            extra = b"X-Big: " + b"a" * rng.choice([8000, 65535, 70000]) + b"\r\n"
        elif r < 0.55:
            extra = b"no colon here\r\n"
        elif r < 0.7:
            extra = b"X-Fold: a\r\n continued\r\n\tagain\r\n"
        elif r < 0.85:
            extra = b": empty name\r\nX-Nul: a\x00b\r\n"
        else:
            extra = "".join(f"{k}: {v}\r\n" for k, v in rand_headers(rng)).encode("latin-1")
        return kind, head + b"\r\n" + extra + b"\r\n" + body
    if kind == "truncated":
        data = rng.choice(target.valid_requests(rng))
        return kind, data[:rng.randrange(len(data))]
    r = rng.random()                               # garbage
    if r < 0.6:
        return kind, rng.randbytes(rng.randrange(0, 3000))
    return kind, rng.choice([b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n", b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03",
                             b"\r\n" * 500, b"GET", b" " * 100 + b"\r\n", b"\x00" * 100])


# ---------------------------------------------------------------- stalled clients

def stalled(port: int, kind: str, limit: float) -> dict:
    """A client that stops sending; how long until the server answers or closes."""
    start = time.monotonic()
    sock = socket.create_connection((HOST, port), timeout=limit)
    data = {"silent": b"", "short_body": b"POST /api/participants HTTP/1.1\r\nHost: x\r\n"
                                         b"Content-Length: 100\r\n\r\n{\"name\": \"",
            "partial_headers": b"GET / HTTP/1.1\r\nHost: x\r\nX-A: b", "trickle": b""}[kind]
    status, ended = None, None
    trickle = iter(b"GET / HTTP/1.1\r\nX-Slow: " + b"a" * 10_000)
    try:
        sock.sendall(data)
        while time.monotonic() - start < limit:
            if select.select([sock], [], [], 2.0 if kind == "trickle" else 0.5)[0]:
                chunk = sock.recv(65536)
                m = re.match(rb"HTTP/\d\.\d (\d{3})", chunk)
                status = int(m.group(1)) if m else None
                ended = time.monotonic() - start
                break
            if kind == "trickle":
                sock.send(bytes([next(trickle)]))
    except OSError:
        ended = time.monotonic() - start
    finally:
        sock.close()
    return {"kind": kind, "seconds": None if ended is None else round(ended, 2), "status": status}


# ---------------------------------------------------------------- main

def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", choices=sorted(TARGETS), default="perceptual")
    ap.add_argument("--requests", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=3.0, help="seconds a client waits for a reply")
    ap.add_argument("--workers", type=int, default=2, help="clients sending at once")
    ap.add_argument("--slow", type=int, default=8, help="stalled clients beside the fuzz")
    ap.add_argument("--model", default=None, help="(perceptual) a model file instead of a synthetic one")
    ap.add_argument("--corpus", default=None, help="(perceptual) its corpus")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for http-fuzz-<server>.json")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="facecast-http-fuzz-") as tmp:
        target = TARGETS[args.server](Path(tmp), args)
        target.start()
        try:
            return run(target, args)
        finally:
            target.stop()


def run(target: Target, args) -> int:
    skip = len(target.stderr_path.read_text(errors="replace").splitlines())   # the start-up lines
    before = target.status()
    limits = target.stall_limits()
    slow_limit = limits["deadline"] + 15
    slow_threads, slow_results = _start_stalled_clients(target.port, args.slow, slow_limit)

    start = time.monotonic()
    tally = _fuzz(target, args)
    fuzz_seconds = time.monotonic() - start
    for t in slow_threads:
        t.join(slow_limit + 5)
    alive = target.check_alive()
    time.sleep(0.5)
    after = target.status()
    err = target.stderr_report(skip)
    result = _result(target, args, tally, fuzz_seconds, err, before, after, limits, slow_results, alive)
    text = json.dumps(result)
    print(text)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"http-fuzz-{target.name}.json").write_text(text + "\n")
    except OSError:
        pass
    return 0 if result["target_met"] else 1


def _start_stalled_clients(port: int, n: int, limit: float) -> tuple[list[threading.Thread], list[dict]]:
    """``n`` stalled clients (the four kinds in turn) beside the fuzz: (threads, results so far)."""
    kinds = ["silent", "short_body", "partial_headers", "trickle"]
    results: list[dict] = []
    threads = [threading.Thread(target=lambda k=kinds[i % 4]: results.append(
        stalled(port, k, limit)), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    return threads, results


@dataclasses.dataclass
class _Tally:
    """What the fuzzing clients saw, added to under ``lock``."""
    outcomes: Counter = dataclasses.field(default_factory=Counter)
    statuses: Counter = dataclasses.field(default_factory=Counter)
    by_kind: Counter = dataclasses.field(default_factory=Counter)
    per_kind: dict = dataclasses.field(default_factory=dict)
    leaks: list = dataclasses.field(default_factory=list)
    times: list = dataclasses.field(default_factory=list)
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)

    def add(self, kind: str, got: dict, leaked: bool, data: bytes) -> None:
        with self.lock:
            self.by_kind[kind] += 1
            self.outcomes[got["outcome"]] += 1
            self.per_kind[kind][got["outcome"]] += 1
            if got["status"] is not None:
                self.statuses[str(got["status"])] += 1
            self.times.append(got["seconds"])
            if leaked and len(self.leaks) < 5:
                self.leaks.append({"kind": kind, "request": data[:120].decode("latin-1")})
            elif leaked:
                self.leaks.append(None)


def _fuzz(target: Target, args) -> _Tally:
    """``args.requests`` generated requests, each drawn from its own seed (so the set sent
    does not depend on which worker takes it), over ``args.workers`` clients at once."""
    tally = _Tally()
    counter = iter(range(args.requests))

    def worker():
        while True:
            with tally.lock:
                i = next(counter, None)
            if i is None:
                return
            rng = random.Random(args.seed * 1_000_003 + i)
            kind, data = generate(rng, target)
            with tally.lock:
                tally.per_kind.setdefault(kind, Counter())
            try:
                got = exchange(target.port, data, args.timeout)
            except OSError as exc:                       # counted, never lost
                got = {"outcome": "client_error", "status": None, "seconds": 0.0, "error": str(exc)}
            leaked = any(s in got.get("raw", b"") for s in target.secrets)
            tally.add(kind, got, leaked, data)

    workers = [threading.Thread(target=worker) for _ in range(args.workers)]
    for t in workers:
        t.start()
    for t in workers:
        t.join()
    return tally


def _result(target: Target, args, tally: _Tally, fuzz_seconds: float, err: dict, before: dict,
            after: dict, limits: dict, slow_results: list[dict], alive: bool) -> dict:
    """The report, and whether the targets were met."""
    outcomes, statuses, by_kind, per_kind = tally.outcomes, tally.statuses, tally.by_kind, tally.per_kind
    leaks, times = tally.leaks, tally.times
    times.sort()
    slow_ok = all(r["seconds"] is not None and r["seconds"] <= (
        limits["deadline"] if r["kind"] == "trickle" else limits["per_read"]) + 3 for r in slow_results)
    result = {
        "server": target.name, "requests": args.requests, "seed": args.seed, "workers": args.workers,
        "client_timeout_s": args.timeout, "seconds": round(fuzz_seconds, 1),
        "kinds": {k: {"sent": by_kind[k], **dict(per_kind[k])} for k in sorted(by_kind)},
        "answered": outcomes["answered"], "status": dict(sorted(statuses.items())),
        "answered_without_status_line": outcomes["answered_http09"],
        "closed_without_answer": outcomes["closed"], "reset": outcomes["reset"],
        "timeouts": outcomes["timeout"], "connect_failed": outcomes["connect_failed"],
        "client_errors": outcomes["client_error"],
        "reply_seconds": {"p50": round(times[len(times) // 2], 4) if times else None,
                          "p99": round(times[int(len(times) * 0.99)], 4) if times else None,
                          "max": round(times[-1], 4) if times else None},
        **err, "leaks": len(leaks), "leak_sample": [x for x in leaks if x][:3],
        "rss_kb": {"before": before.get("VmRSS"), "after": after.get("VmRSS"),
                   "peak": after.get("VmHWM")},
        "threads": {"before": before.get("Threads"), "after": after.get("Threads")},
        "stall_limits_s": limits,
        "stalled_clients": sorted(slow_results, key=lambda r: (r["kind"], r["seconds"] or 1e9)),
        "valid_after": alive,
    }
    result["target_met"] = bool(result["tracebacks"] == 0 and result["timeouts"] == 0
                                and result["connect_failed"] == 0 and result["client_errors"] == 0
                                and not leaks and alive
                                and slow_ok and len(slow_results) == args.slow
                                and sum(outcomes.values()) == args.requests)
    return result


if __name__ == "__main__":
    sys.exit(main())
