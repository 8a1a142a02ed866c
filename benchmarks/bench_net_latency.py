"""Late join and end-to-end latency on loopback, with the real commands.

1. **Late join.** ``facecast serve`` loops a held-out GRID clip (2 kbit/s, one frame
   per packet) for each intra interval; players holding the model start one after
   another at random moments and stop after 5 frames. Per join: ``first_message_s``
   (subscribing until the first message: TCP and ZeroMQ set-up), ``intra_wait_s``
   (first message to first correct frame decoded: the wait for HEADER and intra
   packet, to compare with one intra interval, 20 ms allowed for delivery),
   ``first_decoded_s`` (their sum) and ``first_frame_s`` (to the first rendered).
2. **Latency.** One player for ``--seconds`` of stream, writing an mp4, directly and
   through a relay, and with 10% simulated loss: end-to-end latency from the
   publisher's send to the rendered frame (median and 99th percentile; it includes
   the 3-frame jitter buffer, 120 ms at 25 fps), the network part alone, and the
   display clock's error against the stream's time stamps (A/V sync).

    python benchmarks/bench_net_latency.py [--joins 10] [--seconds 30]

Prints one JSON object and writes out/bench/net_latency.json.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_net_common import MODEL, OUT, play, relay, serve, stop, stream_file  # noqa: E402
from _common import median  # noqa: E402


def late_joins(intra: float, joins: int, rng: random.Random, cache: Path) -> dict:
    proc, info = serve(stream_file(2.0, intra))
    try:
        rows = []
        for _ in range(joins):
            time.sleep(rng.uniform(0.0, 1.0))
            # The joining receiver holds the model already (--model): joining is then the
            # subscription's set-up and the wait for the next HEADER and intra packet.
            r = play(info["bound"], "--frames", 5, "--cache", cache, "--model", MODEL)
            row = {k: r[k] for k in ("first_message_s", "first_decoded_s", "first_frame_s",
                                     "waiting_packets", "lost_packets")}
            row["intra_wait_s"] = round(r["first_decoded_s"] - r["first_message_s"], 4)
            rows.append(row)
    finally:
        stop(proc)
    interval = max(1, int(intra * 25 + 0.5)) / 25
    decoded = [r["first_decoded_s"] for r in rows]
    waits = [r["intra_wait_s"] for r in rows]
    return {"intra_s": interval, "joins": len(rows),
            "first_message_s_median": round(median([r["first_message_s"] for r in rows]), 4),
            "intra_wait_s_median": round(median(waits), 4), "intra_wait_s_max": max(waits),
            "intra_wait_within_one_interval": sum(w <= interval + 0.02 for w in waits),
            "first_decoded_s_median": round(median(decoded), 4), "first_decoded_s_max": max(decoded),
            "first_frame_s_median": round(median([r["first_frame_s"] for r in rows]), 4),
            "first_frame_s_max": max(r["first_frame_s"] for r in rows),
            "within_one_intra_interval": sum(d <= interval for d in decoded),
            "waiting_packets_max": max(r["waiting_packets"] for r in rows), "runs": rows}


def latency(seconds: float, cache: Path, via_relay: bool = False, loss: float = 0.0,
            fps: float | None = None, kbps: float = 2.0, intra: float = 0.5) -> dict:
    proc, info = serve(stream_file(kbps, intra))
    procs = [proc]
    try:
        endpoint = info["bound"]
        if via_relay:
            rproc, rinfo = relay(endpoint)
            procs.append(rproc)
            endpoint = rinfo["bound"]
        extra = ["--frames", int(seconds * (fps or 25)), "--cache", cache,
                 "-o", OUT / f"net-latency{'-relay' if via_relay else ''}.mp4"]
        if loss:
            extra += ["--simulate-loss", loss]
        if fps:
            extra += ["--fps", fps]
        r = play(endpoint, *extra, timeout=seconds * 3 + 60)
    finally:
        for p in reversed(procs):
            stop(p)
    keys = ("frames", "first_frame_s", "latency_ms_p50", "latency_ms_p99", "network_ms_p50",
            "network_ms_p99", "sync_error_ms_p99", "sync_error_ms_max", "lost_packets",
            "concealed_frames", "undecodable_packets", "fps")
    return {"kbps": kbps, "intra_s": intra, **{k: r.get(k) for k in keys}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--joins", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    cache = OUT / "net-player-cache"
    result = {"machine": "shared 2-core machine, loaded by other jobs; publisher, relay and "
                         "player in separate processes on 127.0.0.1", "late_join": {}}
    for intra in (0.5, 0.2):
        result["late_join"][f"intra{intra:g}s"] = late_joins(intra, args.joins, rng, cache)
    result["latency_direct"] = latency(args.seconds, cache)
    result["latency_relay"] = latency(args.seconds, cache, via_relay=True)
    result["latency_loss10"] = latency(args.seconds, cache, loss=0.10)
    result["latency_loss10_all_intra"] = latency(args.seconds, cache, loss=0.10, kbps=4.0, intra=0.04)
    result["latency_50fps"] = latency(args.seconds / 2, cache, fps=50.0)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "net_latency.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
