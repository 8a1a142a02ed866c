"""What the browser receiver's link carries, against the stream's own rate and the MJPEG
live view; and, in the same run, the page's latency, frame rate and frame budget (issue 15).

    python benchmarks/bench_web_bandwidth.py [--model M] [--clip C] [--seconds 30] [--mjpeg-seconds 30]

One run, on 127.0.0.1:

1. ``facecast serve MODEL CORPUS --clip C --loop --kbps 2 --websocket 0`` (default the
   20-clip GRID model out/bench/serve-m20.fcm, held-out clip pbai4n); headless Chromium
   (software GL: SwiftShader) opens the page, which fetches the codec model, joins and
   plays. Once it plays, over ``--seconds`` (30): the bytes the page received as WebSocket
   messages (``#stats`` ``wire_bytes``: every message, HEADERs included; the model's
   download is over HTTP and excluded), also with the WebSocket framing (2 bytes a server
   message under 126 bytes, 4 to 65535); the bitstream packets' bytes (``packet_bytes``);
   against the stream's own rate (serve's ``kbps``: the stream file's, header included)
   and its packets' rate. Target: the WebSocket within 25 % of the stream's own rate.
   No sound by default (``--no-audio``); with ``--audio`` the clip's sound (16 kbit/s
   Opus) goes too, is reported apart (``audio_kbps``), and the target compares the rest; the
   page plays it (``?sound=1``) and reports it (``sound``: packets decoded, played, late;
   ``av_sync_ms_*``: each frame drawn against the time its sound was scheduled for).
2. The page's figures at the end of those seconds: frames drawn a second; latency from
   each frame's ready time at the publisher to its message's arrival (``transit_ms``) and
   to the frame drawn (``latency_ms``: the jitter buffer, 3 frames plus the publisher's
   120 ms aggregation, included, as ``facecast play --json`` measures it); the time to
   decode a message and to render a frame (``timing=1``: waiting for the GPU), against
   the frame budget (1000 / fps ms).
3. Then, against the same publisher, ``facecast play --view 0``'s MJPEG live view:
   ``/stream.mjpg`` read for ``--mjpeg-seconds``: its bytes a second (frames a second, a
   frame's mean size).

Prints one JSON object and writes out/bench/web_bandwidth.json. Timings on a loaded machine
are that machine's.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, need_corpus

DEFAULT_MODEL = ROOT / "out" / "bench" / "serve-m20.fcm"
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--use-gl=angle", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader"]


def start(cmd: list[str], err: Path, pattern: str, wait: float = 300.0) -> tuple[subprocess.Popen, re.Match]:
    """A subprocess, once ``pattern`` appears on its stderr (written to ``err``)."""
    with open(err, "wb") as f:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=f,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
    end = time.monotonic() + wait
    while time.monotonic() < end:
        m = re.search(pattern, err.read_text(errors="replace"))
        if m:
            return proc, m
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    stop(proc)
    sys.exit(f"{cmd[3]} did not start:\n{err.read_text(errors='replace')[-3000:]}")


def stop(proc: subprocess.Popen) -> str:
    """SIGINT, then what it printed on stdout."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    return proc.stdout.read().decode(errors="replace") if proc.stdout else ""


def page_phase(url: str, seconds: float, timing_seconds: float, sound: bool = False) -> dict:
    """The page as a viewer opens it for ``seconds`` (from the moment it plays: the model's
    download and load left out, the percentiles started afresh), then with ``timing=1``
    (each frame waits for the GPU) for ``timing_seconds``: the whole cost of a frame."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        # With --audio the page plays the sound (?sound=1; the flag stands for a viewer's click).
        browser = p.chromium.launch(executable_path=CHROMIUM,
                                    args=ARGS + (["--autoplay-policy=no-user-gesture-required"] if sound else []))
        errors = []
        out = {}
        view = "?sound=1" if sound else ""
        for phase, query, length in (("view", view, seconds), ("timing", "?timing=1", timing_seconds)):
            page = browser.new_page()
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url + query)

            def stats() -> dict:
                return json.loads(page.text_content("#stats") or "{}")

            end = time.monotonic() + 120
            while not (stats().get("frames", 0) > 50) and time.monotonic() < end:
                time.sleep(0.5)
            page.evaluate("facecastPage.resetMeasurements()")
            first = stats()
            if first.get("frames", 0) <= 50:
                sys.exit(f"the page did not play: {first}")
            t0 = time.monotonic()
            time.sleep(length)
            time.sleep(0.3)                      # the next #stats (every 250 ms) is past it
            last = stats()
            out[phase] = {"first": first, "last": last, "seconds": time.monotonic() - t0}
            page.close()
        browser.close()
    out["page_errors"] = errors[:5]
    return out


def mjpeg_phase(endpoint: str, seconds: float, work: Path) -> dict:
    proc, m = start([sys.executable, "-m", "facecast", "play", "--connect", endpoint, "--view", "0",
                     "--cache", str(work / "cache")], work / "play.stderr",
                    r"live view at http://127\.0\.0\.1:(\d+)/")
    port = int(m.group(1))
    try:
        time.sleep(3)                                      # the model fetched, playing
        sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        sock.sendall(b"GET /stream.mjpg HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        got, frames = 0, 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            chunk = sock.recv(1 << 16)
            if not chunk:
                break
            got += len(chunk)
            frames += chunk.count(b"\xff\xd8\xff")
        dt = time.monotonic() - t0
        sock.close()
    finally:
        stop(proc)
    return {"kbps": round(8 * got / dt / 1000, 2), "frames_per_s": round(frames / dt, 2),
            "frame_bytes_mean": round(got / max(frames, 1)), "seconds": round(dt, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--corpus", type=Path, default=CORPUS)
    ap.add_argument("--clip", default="pbai4n", help="a clip the model was not built from")
    ap.add_argument("--kbps", type=float, default=2.0)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--timing-seconds", type=float, default=10.0)
    ap.add_argument("--mjpeg-seconds", type=float, default=30.0)
    ap.add_argument("--audio", action="store_true",
                    help="send the clip's sound too (serve's default; here off: the face's stream "
                         "is what is compared with its own rate)")
    args = ap.parse_args()
    need_corpus(args.corpus)
    if not args.model.exists():
        sys.exit(f"no model at {args.model} (pass --model)")

    with tempfile.TemporaryDirectory(prefix="facecast-bench-web-") as tmp:
        work = Path(tmp)
        serve, m = start([sys.executable, "-m", "facecast", "serve", str(args.model), str(args.corpus),
                          "--clip", args.clip, "--bind", "tcp://127.0.0.1:*", "--loop", "--kbps",
                          str(args.kbps), "--websocket", "0", "--json"] + ([] if args.audio else ["--no-audio"]),
                         work / "serve.stderr", r'(\{"bound".*"page": "http://127\.0\.0\.1:\d+/"[^\n]*\})')
        started = json.loads(m.group(1))
        try:
            shown = page_phase(started["page"], args.seconds, args.timing_seconds, args.audio)
            mjpeg = mjpeg_phase(started["bound"], args.mjpeg_seconds, work)
        finally:
            out = stop(serve)
        served = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}

    view, timing = shown["view"], shown["timing"]
    first, last, dt = view["first"], view["last"], view["seconds"]

    def rate(key: str) -> float:
        return 8 * (last[key] - first[key]) / dt / 1000

    messages = last["messages"] - first["messages"]
    ws_kbps = rate("wire_bytes")
    # Server frames are unmasked: 2 bytes of framing a message under 126 bytes, 4 up to 65535
    # (a HEADER); counted here at 2, a lower bound.
    framed_kbps = ws_kbps + 8 * 2 * messages / dt / 1000
    stream_kbps = started["kbps"]
    fps = (last["frames"] - first["frames"]) / dt
    t_last = timing["last"]
    result = {
        "model": str(args.model), "model_id": started["model_id"], "model_bytes": started["model_bytes"],
        "clip": args.clip, "audio": args.audio, "seconds": round(dt, 1),
        "stream_kbps": stream_kbps,
        "bitstream_kbps": round(rate("packet_bytes"), 3),
        "audio_kbps": round(rate("audio_bytes"), 3),
        "websocket_kbps": round(ws_kbps, 3),
        "websocket_framed_kbps": round(framed_kbps, 3),
        "websocket_messages_per_s": round(messages / dt, 2),
        # The face's part (the sound's messages left out, with --audio) against its own rate.
        "websocket_face_kbps": round(ws_kbps - rate("audio_bytes"), 3),
        "websocket_over_stream": round((ws_kbps - rate("audio_bytes")) / stream_kbps - 1, 4),
        "target_within_25pct": abs((ws_kbps - rate("audio_bytes")) / stream_kbps - 1) <= 0.25,
        "mjpeg": mjpeg,
        "mjpeg_over_websocket": round(mjpeg["kbps"] / ws_kbps, 1) if ws_kbps else None,
        "page": {
            "fps": round(fps, 2), "renderer": last["renderer"], "size": [last["width"], last["height"]],
            "latency_ms_p50": last["latency_ms_p50"], "latency_ms_p99": last["latency_ms_p99"],
            "transit_ms_p50": last["transit_ms_p50"], "transit_ms_p99": last["transit_ms_p99"],
            "jitter_frames": last["jitter_frames"], "lost_packets": last["lost_packets"] - first["lost_packets"],
            "frames": last["frames"] - first["frames"],
            "concealed_frames": last["concealed_frames"] - first["concealed_frames"],
            "skipped_frames": last["skipped_frames"] - first["skipped_frames"],
            "dropped_messages": last["dropped_messages"],
            "decode_ms_p50": last["decode_ms_p50"], "decode_ms_p99": last["decode_ms_p99"],
            "frame_ms_cpu_p50": last["frame_ms_p50"], "frame_ms_cpu_p99": last["frame_ms_p99"],
        },
        # --audio: the page's sound, each 20 ms packet scheduled at the display clock's time for
        # it; av_sync: a frame drawn against the instant its sound was scheduled (the audio
        # device's own output latency is not in it).
        "sound": {k: (last.get(k, 0) - first.get(k, 0)) if k.startswith("audio_") and k != "audio_kbps"
                  else last.get(k)
                  for k in ("sound", "audio_packets_in", "audio_decoded", "audio_played", "audio_started_late", "audio_late",
                            "audio_overflow", "audio_decode_errors", "av_sync_ms_p50", "av_sync_ms_p99",
                            "av_sync_ms_max")} if args.audio else None,
        "frame_budget": {
            "budget_ms": round(1000 / 25, 1), "seconds": round(timing["seconds"], 1),
            "fps": round((t_last["frames"] - timing["first"]["frames"]) / timing["seconds"], 2),
            "frame_ms_p50": t_last["frame_ms_p50"], "frame_ms_p99": t_last["frame_ms_p99"],
            "decode_ms_p50": t_last["decode_ms_p50"],
            "note": "timing=1: each frame's render waits for SwiftShader to finish it",
        },
        "page_errors": shown["page_errors"],
        "server_web": served.get("web", {}),
        "note": "loopback, one 2-core machine shared with other work: timings are that machine's",
    }
    text = json.dumps(result)
    print(text)
    try:
        OUT.mkdir(parents=True, exist_ok=True)
        (OUT / "web_bandwidth.json").write_text(json.dumps(result, indent=1) + "\n")
    except OSError:
        pass
    return 0 if result["target_within_25pct"] else 1


if __name__ == "__main__":
    sys.exit(main())
