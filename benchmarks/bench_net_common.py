"""Shared helpers of the broadcast benchmarks (not a benchmark itself).

Publisher, relay and player run as the real commands (``python -m facecast serve|relay|play``)
in their own processes on 127.0.0.1, so the figures are the product's, not a
thread's sharing one interpreter lock.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT  # noqa: E402

MODEL = ROOT / "out" / "m100-codec.fcm"      # the codec model of the first 100 GRID clips (3.4 MB)
HELD_OUT_CLIP = "pbai4n"                      # a clip after the first 100 (not trained on)
ENV = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")


def facecast(*args) -> list[str]:
    return [sys.executable, "-m", "facecast", *map(str, args)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stream_file(kbps: float = 2.0, intra: float = 0.5, clip: str = HELD_OUT_CLIP, model=MODEL) -> Path:
    """A GRID clip encoded one frame per packet (cached under out/bench)."""
    path = OUT / f"net-{clip}-{kbps:g}kbps-intra{intra:g}.fcs"
    if not path.exists():
        OUT.mkdir(parents=True, exist_ok=True)
        subprocess.run(facecast("encode", model, CORPUS, "--clip", clip, "-o", path, "--kbps", kbps,
                                "--intra", intra, "--frames-per-packet", 1), check=True, env=ENV,
                       stdout=subprocess.DEVNULL)
    return path


def start(args, name: str) -> tuple[subprocess.Popen, dict]:
    """Start ``facecast serve`` or ``relay``; (process, the JSON line it prints when bound)."""
    proc = subprocess.Popen(args, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV)
    line = proc.stderr.readline()
    try:
        return proc, json.loads(line)
    except json.JSONDecodeError:
        proc.kill()
        raise SystemExit(f"{name} did not start: {line}{proc.stderr.read()}")


def serve(stream, bind="tcp://127.0.0.1:*", *extra, model=MODEL):
    return start(facecast("serve", model, stream, "--bind", bind, "--loop", *extra), "serve")


def relay(connect, bind="tcp://127.0.0.1:*", cache=None):
    cache = cache or OUT / "net-relay-cache"
    return start(facecast("relay", "--connect", connect, "--bind", bind, "--cache", cache), "relay")


def play(connect, *extra, timeout=120) -> dict:
    run = subprocess.run(facecast("play", "--connect", connect, "--json", *extra), capture_output=True,
                         text=True, env=ENV, timeout=timeout)
    if run.returncode != 0:
        raise SystemExit(f"play failed ({run.returncode}): {run.stderr[-2000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
