"""The broadcast's rate on the wire against the bitstream's, and what aggregation costs in latency.

    python benchmarks/bench_net_rate.py [--model M] [--clip C] [--seconds 20] [--runs 3]
    python benchmarks/bench_net_rate.py --what fps [--clips 8]     # frame-rate conversion (below)

**wire** (the default): a held-out GRID clip is encoded at 2 and 4 kbit/s (two-pass,
one frame a packet, an intra packet every 0.5 s, as ``facecast encode`` does) and sent in
real time, looped, by a sender process of this script's own on a ZeroMQ XPUB socket on
127.0.0.1, in each wire format side by side in one run:

* ``v1``: the version-1 messages net/publisher.py sends today (a 32-byte envelope per
  packet, a HEADER with its info map before every intra packet);
* ``v2-0``, ``v2-40``, ``v2-120``, ``v2-250``: version 2 through ``net/batch.py``'s Batcher
  with ``max_delay_ms`` 0, 40, 120, 250 (the loop net/publisher.py is to run: the HEADER
  broadcast every 10 s, the welcome message for joiners).

A SUB socket subscribed to ``wire.TOPICS`` receives it through a TCP proxy of this script
that counts the bytes it passes. Per format, over ``--seconds`` of steady state (the
first second after the first packet left out):

* ``bitstream_kbps``: the bitstream packets' bytes received a second; ``wire_kbps``: the
  bytes of every ZeroMQ frame received (envelopes, HEADERs and all: what
  ``facecast play --json`` reports); ``overhead``: wire / bitstream - 1;
* ``tcp_kbps``: the bytes the TCP connection carried to the subscriber (the ZeroMQ frames
  plus ZMTP's framing, 2 bytes a frame below 256 bytes, 9 above; IP and TCP headers, some
  40-52 bytes a segment, are not seen by a proxy and not counted);
* ``latency_ms_p50`` / ``p99``: from each packet's ready time at the sender (when version
  1 sends it) to its arrival at the SUB socket: what aggregation adds, network included
  (the same machine's clock at both ends);
* ``schedule_wire_kbps``: the same wire rate computed exactly from the send schedule over
  whole passes of the clip (no sockets): the long-run figure, HEADERs at their average.

Medians of ``--runs`` runs, the formats interleaved in each. Then (``--play-seconds``,
once, 2 kbit/s) ``facecast play --json`` against the same sender for each format: its
``wire_kbps``, ``received_kbps`` and ``latency_ms_p50/p99`` (display time less the frame's
own time: the jitter buffer, 3 frames, plus the aggregation the player's buffer grows by).

**fps**: frame-rate conversion per interpolation plugin: every other frame of a held-out
GRID clip's decoded stream (2 kbit/s) is kept, a 12.5 fps stream, and each plugin
rebuilds the frames in between at 25 fps through the player's Timeline; the face PSNR
of those rebuilt frames against the real video, pooled over the clips, per plugin.

Prints one JSON object and writes out/bench/net_rate.json (wire) or net_rate_fps.json.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np
from _common import CORPUS, OUT, ROOT, median, need_corpus

FORMATS = {"v1": None, "v2-0": 0, "v2-40": 40, "v2-120": 120, "v2-250": 250}
DEFAULT_MODEL = ROOT / "out" / "bench" / "wire-m100-codec.fcm"
HOST = "127.0.0.1"


# ---------------------------------------------------------------- the sender (a child process)


def _stream_items(source, fps: float):
    """(ready time s, packet, pts offset) of the source looped for ever, as a publisher paces it."""
    first = source.packets[0].pts
    k = 0
    while True:
        for p in source.packets:
            yield (p.send_time + k * source.periods - first) / fps, p, k * source.periods
        k += 1


def _v1_messages(source, info, fps):
    """(time, a function building the message) as net/publisher.py sends version 1 today."""
    from facecast.net import wire

    def stamped(kind, counter, offset, *payload):
        env = wire.Envelope(kind, 1, counter, time.time_ns() // 1000, offset)     # when sent
        if kind == wire.HEADER:
            return wire.build_header_message(env, *payload)
        return wire.build_packet_message(env, *payload)

    for counter, (t, p, offset) in enumerate(_stream_items(source, fps)):
        if p.intra:
            yield t, lambda c=counter, o=offset: stamped(wire.HEADER, c, o, source.header.to_bytes(), info)
        yield t, lambda c=counter, o=offset, d=bytes(p): stamped(wire.PACKET, c, o, d)


def sender(args) -> int:
    """Bind an XPUB, wait for a subscriber, send the stream for ``--seconds``, END, and
    write each packet's ready time (ms, wall clock) to ``--out``."""
    import zmq
    from facecast.model.modelio import load_model
    from facecast.net import wire
    from facecast.net.batch import Batcher, timed_messages
    from facecast.net.publisher import stream_source

    model = load_model(args.model)
    source = stream_source(args.sender, model)
    fps = float(source.header.rate)
    info = {"model_port": 0, "model_bytes": Path(args.model).stat().st_size, "source": source.name[:64],
            "kbps": float(source.kbps)}
    pub = zmq.Context.instance().socket(zmq.XPUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind(f"tcp://{HOST}:*")
    Path(args.port_file).write_text(pub.getsockopt_string(zmq.LAST_ENDPOINT).rsplit(":", 1)[1])
    if not pub.poll(20_000):
        return 1
    pub.recv()                                       # a subscriber: start
    start, start_ms = time.monotonic(), time.time_ns() // 1_000_000
    max_delay = FORMATS[args.format]
    batcher, welcome = None, None
    if max_delay is None:
        messages = _v1_messages(source, info, fps)
    else:
        batcher = Batcher(1, max_delay)
        messages = timed_messages(batcher, source.header.to_bytes(), info, _stream_items(source, fps),
                                  wall_ms_at=lambda t: start_ms + round(t * 1000))
    for t, message in messages:
        if t > args.seconds:
            break
        while time.monotonic() < start + t:          # paced; subscriptions read and dropped
            if pub.poll(max(0, int((start + t - time.monotonic()) * 1000))):
                pub.recv(zmq.NOBLOCK)
        if batcher is None:
            message = message()                      # version 1 stamps its envelope as it sends
        elif batcher.welcome is not welcome:
            welcome = batcher.welcome
            pub.setsockopt(zmq.XPUB_WELCOME_MSG, welcome)
        pub.send_multipart(message)
    # Each packet's ready time, by its counter (packets are numbered from 0 in both
    # versions): the schedule itself, on the wall clock.
    items = _stream_items(source, fps)
    times = [start_ms + next(items)[0] * 1000 for _ in range(int(args.seconds * fps) + 100)]
    pub.send_multipart(wire.build_end_message(wire.Envelope(wire.END, 1, 0, 0)) if batcher is None
                       else wire.end_message(batcher.session))
    time.sleep(0.2)
    Path(args.out).write_text(json.dumps({"ready_ms": times, "start_ms": start_ms}))
    return 0


# ---------------------------------------------------------------- the receiving side


class CountingProxy:
    """A TCP proxy on 127.0.0.1 for one connection: what it passes downstream, counted with times."""

    def __init__(self, upstream_port: int):
        self.listener = socket.socket()
        self.listener.bind((HOST, 0))
        self.listener.listen(1)
        self.port = self.listener.getsockname()[1]
        self.upstream_port = upstream_port
        self.down: list[tuple[float, int]] = []     # (time, bytes) per chunk to the subscriber
        self.up = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        client, _ = self.listener.accept()
        server = socket.create_connection((HOST, self.upstream_port))
        for s in (client, server):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        peer = {client: server, server: client}
        while not self._stop.is_set():
            ready, _, _ = select.select([client, server], [], [], 0.1)
            for s in ready:
                data = s.recv(65536)
                if not data:
                    return
                peer[s].sendall(data)
                if s is server:
                    self.down.append((time.time(), len(data)))
                else:
                    self.up += len(data)

    def bytes_between(self, t0: float, t1: float) -> int:
        return sum(n for t, n in self.down if t0 <= t < t1)

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.listener.close()


def measure(stream: Path, model: Path, fmt: str, seconds: float, work: Path) -> dict:
    """One format's run: the sender in its own process, the SUB socket here behind the proxy."""
    import zmq
    from facecast.net import wire

    port_file, out = work / f"{fmt}.port", work / f"{fmt}.json"
    for f in (port_file, out):
        f.unlink(missing_ok=True)
    child = subprocess.Popen([sys.executable, __file__, "--sender", str(stream), "--model", str(model),
                              "--format", fmt, "--seconds", str(seconds + 1.5), "--port-file", str(port_file),
                              "--out", str(out)])
    try:
        while not port_file.exists() or not port_file.read_text():
            if child.poll() is not None:
                raise SystemExit(f"the {fmt} sender ended early")
            time.sleep(0.05)
        proxy = CountingProxy(int(port_file.read_text()))
        sub = zmq.Context.instance().socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        for topic in wire.TOPICS:
            sub.setsockopt(zmq.SUBSCRIBE, topic)
        sub.connect(f"tcp://{HOST}:{proxy.port}")
        got = []                                     # (arrival s, frame bytes, packet bytes, first counter, n)
        while True:
            if not sub.poll(10_000):
                raise SystemExit(f"the {fmt} sender went silent")
            frames = sub.recv_multipart()
            now = time.time()
            msg = wire.parse_message(frames)
            size = sum(len(f) for f in frames)
            if msg.envelope.kind == wire.END:
                break
            counter = msg.envelope.counter if msg.envelope.kind == wire.PACKET else None
            got.append((now, size, sum(len(p) for p in msg.packets), counter, len(msg.packets)))
        child.wait(10)
        sent = json.loads(out.read_text())
        sub.close(0)
        proxy.close()
    finally:
        if child.poll() is None:
            child.kill()
    first = next(t for t, _, _, c, _ in got if c is not None)
    t0, t1 = first + 1.0, first + 1.0 + seconds
    window = [g for g in got if t0 <= g[0] < t1]
    wire_bytes = sum(g[1] for g in window)
    packet_bytes = sum(g[2] for g in window)
    latencies = []
    for arrival, _, _, counter, n in window:
        if counter is None:
            continue
        for j in range(n):
            full = _full_counter(counter + j, len(sent["ready_ms"]))
            if full is not None:
                latencies.append(arrival * 1000 - sent["ready_ms"][full])
    return {"bitstream_kbps": 8 * packet_bytes / seconds / 1000, "wire_kbps": 8 * wire_bytes / seconds / 1000,
            "tcp_kbps": 8 * proxy.bytes_between(t0, t1) / seconds / 1000,
            "messages_per_s": len(window) / seconds,
            "latency_ms_p50": float(np.percentile(latencies, 50)),
            "latency_ms_p99": float(np.percentile(latencies, 99))}


def _full_counter(counter16: int, n: int) -> int | None:
    """The packet index whose counter mod 2**16 (version 2) or 2**32 is ``counter16``."""
    return counter16 if counter16 < n else None


def schedule_rate(stream: Path, model, model_bytes: int, fmt: str, passes: int = 40) -> float:
    """The wire rate, exactly, from the send schedule of ``passes`` passes of the clip."""
    from facecast.net import wire
    from facecast.net.batch import Batcher, timed_messages
    from facecast.net.publisher import stream_source

    source = stream_source(stream, model)
    fps = float(source.header.rate)
    info = {"model_port": 0, "model_bytes": model_bytes, "source": source.name[:64], "kbps": float(source.kbps)}
    seconds = passes * source.periods / fps
    items = [item for item, _ in zip(_stream_items(source, fps), range(passes * len(source.packets)))]
    if FORMATS[fmt] is None:
        total = 0
        for t, p, offset in items:
            env = wire.Envelope(wire.PACKET, 1, 0, 0, offset)
            if p.intra:
                total += sum(map(len, wire.build_header_message(env, source.header.to_bytes(), info)))
            total += sum(map(len, wire.build_packet_message(env, bytes(p))))
    else:
        batcher = Batcher(1, FORMATS[fmt])
        total = sum(len(m[0]) for _, m in timed_messages(batcher, source.header.to_bytes(), info, items))
    return 8 * total / seconds / 1000


def play(stream: Path, model: Path, fmt: str, seconds: float, work: Path) -> dict:
    """``facecast play --json`` against the sender of ``fmt`` for ``seconds``."""
    port_file, out = work / f"play-{fmt}.port", work / f"play-{fmt}.json"
    for f in (port_file, out):
        f.unlink(missing_ok=True)
    child = subprocess.Popen([sys.executable, __file__, "--sender", str(stream), "--model", str(model),
                              "--format", fmt, "--seconds", str(seconds + 5), "--port-file", str(port_file),
                              "--out", str(out)])
    try:
        while not port_file.exists() or not port_file.read_text():
            time.sleep(0.05)
        run = subprocess.run([sys.executable, "-m", "facecast", "play", "--connect",
                              f"tcp://{HOST}:{port_file.read_text()}", "--model", str(model), "--json",
                              "--timeout", str(seconds)], capture_output=True, text=True, timeout=seconds + 60,
                             check=False)
    finally:
        child.kill()
        child.wait()
    if run.returncode != 0:
        return {"error": run.stderr[-500:]}
    result = json.loads(run.stdout.strip().splitlines()[-1])
    return {k: result.get(k) for k in ("frames", "received_kbps", "wire_kbps", "latency_ms_p50", "latency_ms_p99",
                                       "lost_packets", "concealed_frames", "jitter_frames")}


def encode_clip(model_path: Path, corpus: Path, clip: str, kbps: float) -> Path:
    """The clip encoded as ``facecast encode --kbps K --intra 0.5 --frames-per-packet 1`` (cached)."""
    path = OUT / f"net-rate-{model_path.stem}-{clip}-{kbps:g}kbps.fcs"
    if not path.exists():
        OUT.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "facecast", "encode", str(model_path), str(corpus), "--clip", clip,
                        "-o", str(path), "--kbps", str(kbps), "--intra", "0.5", "--frames-per-packet", "1"],
                       check=True, stdout=subprocess.DEVNULL)
    return path


def wire_rates(args) -> dict:
    from facecast.codec.bitstream import read_stream
    from facecast.model.modelio import load_model

    from facecast.progress import track

    need_corpus(Path(args.corpus))
    model_path = Path(args.model)
    model = load_model(model_path)
    streams = {kbps: encode_clip(model_path, Path(args.corpus), args.clip, kbps) for kbps in (2.0, 4.0)}
    runs: dict = {k: {f: [] for f in FORMATS} for k in streams}
    with tempfile.TemporaryDirectory(prefix="facecast-net-rate-") as tmp:
        jobs = [(r, k, f) for r in range(args.runs) for k in streams for f in FORMATS]
        for _, kbps, fmt in track(jobs, "runs"):
            runs[kbps][fmt].append(measure(streams[kbps], model_path, fmt, args.seconds, Path(tmp)))
        played = {}
        if args.play_seconds > 0:
            for fmt in track(list(FORMATS), "play"):
                played[fmt] = play(streams[2.0], model_path, fmt, args.play_seconds, Path(tmp))
    result = {"model": str(model_path), "clip": args.clip, "seconds": args.seconds, "runs": args.runs,
              "streams": {}, "play_2kbps": played}
    for kbps, path in streams.items():
        header, packets = read_stream(path)
        n_packets = sum(1 for _ in packets)
        # The codec's own rate: the stream file's bytes (header and LEB128 lengths included)
        # per second of stream, what `facecast encode` prints.
        file_kbps = 8 * path.stat().st_size * float(header.rate) / n_packets / 1000
        per = {}
        for fmt, values in runs[kbps].items():
            med = {key: round(median([v[key] for v in values]), 3) for key in values[0]}
            med["overhead"] = round(med["wire_kbps"] / med["bitstream_kbps"] - 1, 3)
            med["over_file_rate"] = round(med["wire_kbps"] / file_kbps - 1, 3)
            med["schedule_wire_kbps"] = round(schedule_rate(path, model, model_path.stat().st_size, fmt), 3)
            # Not measured: IP and TCP headers, 52 bytes a segment, about a segment a message.
            med["ip_tcp_headers_kbps_estimate"] = round(med["messages_per_s"] * 52 * 8 / 1000, 3)
            per[fmt] = med
        result["streams"][f"{kbps:g}"] = {"file": path.name, "header_bytes": len(header.to_bytes()),
                                          "packets": n_packets, "file_kbps": round(file_kbps, 3),
                                          "formats": per}
    return result


# ---------------------------------------------------------------- frame-rate conversion


def frame_rate_conversion(args) -> dict:
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_two_pass
    from facecast.corpus.reader import held_out_corpus, open_corpus
    from facecast.model.clips import clip_params
    from facecast.model.modelio import load_model
    from facecast.model.regions import ErrorPool
    from facecast.net.loopback import reference_decode
    from facecast.player.timeline import Timeline
    from facecast.plugins.interpolation import interpolators

    from facecast.params import FrameParams
    from facecast.progress import track

    need_corpus(Path(args.corpus))
    model = load_model(args.model)
    corpus = held_out_corpus(model, open_corpus(args.corpus), args.clips)
    renderer = model.renderer
    pad = lambda v: np.concatenate([v[4:], np.zeros(model.t_combined - len(v) + 4)])
    pools = {p.name: ErrorPool() for p in interpolators}
    decoded_pool = ErrorPool()
    n_between = 0
    for item in track(list(clip_params(model, corpus)), "clips"):
        seq = item.sequence
        settings, sched = plan_two_pass(model, args.kbps, seq, 25, intra_seconds=0.5)
        _, packets = encode_all(settings, seq.frames(), sched)
        decoded = reference_decode(settings.header, packets, model)
        images = {int(p): (img, lm) for p, img, lm in zip(seq.pts, item.images, item.landmarks)}
        kept = sorted(p for p in decoded if p % 2 == 0)
        between = [p for p in range(kept[0] + 1, kept[-1]) if p % 2 and p in images and p in decoded]
        for p in between:
            image, lm = images[p]
            decoded_pool.add(image, renderer.render(decoded[p][:4], pad(decoded[p]), image), lm)
        n_between += len(between)
        for plugin in interpolators:
            # The 12.5 fps stream (pts in its own periods) shown at 25 fps.
            tl = Timeline(plugin, 12.5, out_fps=25.0, jitter_frames=3)
            for p in kept:
                tl.add(1, FrameParams.of_vector(p // 2, decoded[p]), 0, 0.0)
            samples = {}
            while True:
                s = tl.pop()
                samples[round(2 * s.stream_time)] = s.frame.vector
                if s.stream_time >= kept[-1] // 2:
                    break
            for p in between:
                image, lm = images[p]
                v = samples[p]
                pools[plugin.name].add(image, renderer.render(v[:4], pad(v), image), lm)
    return {"model": args.model, "clips": args.clips, "kbps": args.kbps, "frames_rebuilt": n_between,
            "psnr_decoded_db": round(decoded_pool.psnr("face"), 3),
            "plugins": {name: {"psnr_db": round(pool.psnr("face"), 3),
                               "mouth_psnr_db": round(pool.psnr("mouth"), 3),
                               "below_decoded_db": round(decoded_pool.psnr("face") - pool.psnr("face"), 3)}
                        for name, pool in pools.items()},
            "note": "12.5 fps -> 25 fps, the in-between frames against the real video"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--what", choices=["wire", "fps"], default="wire")
    ap.add_argument("--model", default=None, help=f"default {DEFAULT_MODEL} (fps: out/m100-codec.fcm)")
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clip", default="pbai4n", help="wire: the clip sent (default pbai4n, held out)")
    ap.add_argument("--seconds", type=float, default=20.0, help="wire: seconds measured per format and run")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--play-seconds", type=float, default=12.0, help="wire: facecast play per format (0: none)")
    ap.add_argument("--clips", type=int, default=8, help="fps: held-out clips")
    ap.add_argument("--kbps", type=float, default=2.0, help="fps: the stream's rate")
    # the sender process (internal)
    ap.add_argument("--sender", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--format", choices=list(FORMATS), default="v1", help=argparse.SUPPRESS)
    ap.add_argument("--port-file", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.sender:
        return sender(args)
    if args.what == "fps":
        args.model = args.model or str(ROOT / "out" / "m100-codec.fcm")
        result, name = frame_rate_conversion(args), "net_rate_fps.json"
    else:
        args.model = args.model or str(DEFAULT_MODEL)
        result, name = wire_rates(args), "net_rate.json"
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / name).write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
