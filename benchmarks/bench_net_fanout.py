"""100 receivers through one relay at 25 fps, without loss at the receivers (issue 5, point 6).

``facecast serve`` loops a GRID stream (2 kbit/s, one frame per packet) into
``facecast relay``; this process opens ``--receivers`` SUB sockets on the relay
(lightweight receivers: one process, one poller; they count and check packets
but do not decode or render, which 100 renderers on 2 cores could not do at 25
fps). After every socket has its first packet, it listens for ``--seconds``; a
receiver passes if every PACKET counter from its first to its last is there, in
order, each byte-identical to the stream file's packet at that position.
Arrival delay is measured against the publisher's send time in the envelope.

    python benchmarks/bench_net_fanout.py [--receivers 100] [--seconds 20]

Prints one JSON object and writes out/bench/net_fanout.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_net_common import OUT, relay, serve, stop, stream_file  # noqa: E402

import numpy as np  # noqa: E402
import zmq  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--receivers", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args(argv)

    from facecast.codec.bitstream import read_stream

    path = stream_file(2.0, 0.5)
    _, expected = read_stream(path)
    pproc, pinfo = serve(path)
    rproc, rinfo = relay(pinfo["bound"])
    ctx = zmq.Context()
    socks = _subscribers(ctx, args.receivers, rinfo["bound"])
    try:
        received = _listen(socks, expected, args.seconds)
    finally:
        for s in socks:
            s.close(0)
        ctx.term()
        stop(rproc)
        stop(pproc)
    result = _fanout_result(args, received)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "net_fanout.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0 if result["receivers_without_loss"] == args.receivers else 1


def _subscribers(ctx: zmq.Context, n: int, address: str) -> list[zmq.Socket]:
    """``n`` SUB sockets on the relay, subscribed to the stream's topic."""
    from facecast.net import wire

    socks = []
    for _ in range(n):
        s = ctx.socket(zmq.SUB)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVHWM, 100000)
        for topic in wire.TOPICS:          # every wire version the receivers read
            s.setsockopt(zmq.SUBSCRIBE, topic)
        s.connect(address)
        socks.append(s)
    return socks


class _Received:
    """What each receiver got: PACKET counters in arrival order, and its faults."""

    def __init__(self, n: int):
        self.counters = [[] for _ in range(n)]
        self.bad_bytes = [0] * n
        self.malformed = [0] * n
        self.delays_ms = []


def _listen(socks: list[zmq.Socket], expected: list[bytes], seconds: float) -> _Received:
    """Poll every socket until all have a packet, then for ``seconds`` more."""
    poller = zmq.Poller()
    for s in socks:
        poller.register(s, zmq.POLLIN)
    received = _Received(len(socks))
    index = {id(s): i for i, s in enumerate(socks)}
    started = time.monotonic()
    listen_from = None
    while True:
        now = time.monotonic()
        if listen_from is None and all(received.counters):
            listen_from = now
        if listen_from is not None and now - listen_from > seconds:
            break
        if now - started > seconds + 60:
            raise SystemExit("receivers never all got a packet within 60 s")
        for sock, _ in poller.poll(100):
            _drain(sock, index[id(sock)], expected, received)
    return received


def _drain(sock: zmq.Socket, i: int, expected: list[bytes], received: _Received) -> None:
    """Read every message waiting on receiver ``i``'s socket, checking each PACKET."""
    from facecast.net import wire

    while True:
        try:
            frames = sock.recv_multipart(zmq.NOBLOCK)
        except zmq.Again:
            break
        try:
            msg = wire.parse_message(frames)
        except wire.WireError:
            received.malformed[i] += 1
            continue
        if msg.envelope.kind != wire.PACKET:
            continue
        # A version-2 message carries several packets, numbered from its counter (mod
        # 2**16: a run of this benchmark sends far fewer). The delay is the message's.
        for k, packet in enumerate(msg.packets):
            n = msg.envelope.counter + k
            received.counters[i].append(n)
            if packet != expected[n % len(expected)]:
                received.bad_bytes[i] += 1
        received.delays_ms.append(time.time_ns() / 1e6 - msg.envelope.send_us / 1e3)


def _fanout_result(args, received: _Received) -> dict:
    """The benchmark's figures: receivers without loss, packets lost or corrupt, delays."""
    counters, bad_bytes, malformed = received.counters, received.bad_bytes, received.malformed
    delays_ms = received.delays_ms
    gaps = []
    for c in counters:
        c = np.array(c, dtype=np.int64)
        gaps.append(int(np.sum(np.diff(c) - 1)) if len(c) > 1 else 0)
    ok = [g == 0 and b == 0 and m == 0 and len(c) > 1 for g, b, m, c in
          zip(gaps, bad_bytes, malformed, counters)]
    counts = [len(c) for c in counters]
    return {
        "receivers": args.receivers, "seconds": args.seconds, "fps": 25,
        "receivers_without_loss": sum(ok),
        "packets_lost_total": int(sum(gaps)),
        "packets_corrupt_total": int(sum(bad_bytes)),
        "malformed_total": int(sum(malformed)),
        "packets_per_receiver_min": min(counts), "packets_per_receiver_max": max(counts),
        "packets_per_receiver_expected": int(args.seconds * 25),
        "delay_ms_p50": round(float(np.percentile(delays_ms, 50)), 3),
        "delay_ms_p99": round(float(np.percentile(delays_ms, 99)), 3),
        "delay_ms_max": round(float(np.max(delays_ms)), 3),
        "machine": "shared 2-core machine, loaded by other jobs; publisher and relay in their own "
                   "processes, the 100 SUB sockets in this one (count and check, no rendering)",
    }


if __name__ == "__main__":
    sys.exit(main())
