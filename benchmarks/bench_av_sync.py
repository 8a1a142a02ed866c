"""Sound beside the face: A/V sync at the receiver, and what the sound costs on the wire.

    python benchmarks/bench_av_sync.py [--model M] [--clip C] [--seconds 20] [--audio-kbps 16]

A held-out GRID clip (its speech: the clip video's mp2 track, resampled to 48 kHz mono)
is served on 127.0.0.1 by the real command, ``facecast serve MODEL CORPUS --clip C --kbps 2
--loop --wire-delay 120`` (the face encoded one-pass at 2 kbit/s, the sound Opus at
``--audio-kbps``), and played by ``facecast play --json --timeout S``, each in its own
process; then the same with ``--no-audio``, side by side. Per run:

* ``sync_error_ms_p99`` (and ``av_sync_ms_p50``, ``av_sync_ms_max``): for each audio
  packet the player presents, |its presentation time - the time the video showed the same
  source instant| (spec/wire.md "Audio", "Playing"); the display clock is the player's
  real one, so this is a timing of this machine (under whatever load it has);
* ``wire_kbps``: every byte of every ZeroMQ frame received a second (``play --json``), the
  face's and the sound's; ``received_kbps``: the face's bitstream packets alone;
  ``audio_kbps``: the Opus packets alone; ``audio_wire_kbps`` (from ``serve --json``'s
  counts: the AUDIO messages' bytes over the time sent): the sound's share with its
  envelopes;
* ``audio_packets``, ``audio_lost``, ``audio_late``, ``audio_unmatched``, ``frames``,
  ``skipped_frames``: what happened.

Prints one JSON object and writes out/bench/av_sync.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, need_corpus
from bench_net_common import ENV, facecast, free_port, start, stop

DEFAULT_MODEL = ROOT / "out" / "bench" / "wire-m100.fcm"     # the first 100 GRID clips
HELD_OUT = "pbai4n"
KEYS = ("frames", "skipped_frames", "wire_kbps", "received_kbps", "audio_kbps", "audio_packets",
        "audio_lost", "audio_late", "audio_unmatched", "audio_concealed_ms", "av_sync_ms_p50",
        "av_sync_ms_p99", "av_sync_ms_max", "sync_error_ms_p99", "display_lateness_ms_p99",
        "latency_ms_p50", "latency_ms_p99", "lost_packets", "malformed")


def run(args, audio: bool) -> dict:
    port = free_port()
    serve = facecast("serve", args.model, args.corpus, "--clip", args.clip, "--kbps", args.kbps,
                     "--bind", f"tcp://127.0.0.1:{port}", "--loop", "--wire-delay", args.wire_delay,
                     "--warmup", 2, "--json", "--audio-kbps", args.audio_kbps,
                     *([] if audio else ["--no-audio"]))
    proc, started = start(serve, "serve")
    began = time.monotonic()
    try:
        play = subprocess.run(facecast("play", "--connect", f"tcp://127.0.0.1:{port}", "--json",
                                       "--cache", OUT / "av-sync-cache", "--timeout", args.seconds),
                              capture_output=True, text=True, env=ENV, timeout=args.seconds + 120)
        if play.returncode != 0:
            raise SystemExit(f"play failed ({play.returncode}): {play.stderr[-2000:]}")
        result = json.loads(play.stdout.strip().splitlines()[-1])
    finally:
        sent_s = time.monotonic() - began
        stop(proc)
    served = {}
    out = proc.stdout.read().strip().splitlines()
    if out:
        served = json.loads(out[-1])
    row = {k: result.get(k) for k in KEYS}
    if served.get("audio_wire_bytes"):
        row["audio_wire_kbps"] = round(8 * served["audio_wire_bytes"] / max(sent_s - 2.0, 1e-9) / 1000, 3)
    row["serve"] = {k: served.get(k) for k in ("messages", "wire_bytes", "audio_messages", "audio_packets",
                                               "audio_bytes", "audio_wire_bytes", "packets", "bytes")}
    row["source_kbps"] = started.get("kbps")
    return row


def schedule_table(args) -> list[dict]:
    """The sound's wire rate computed exactly from the send schedule (no sockets): the
    clip's speech encoded at 12, 16 and 24 kbit/s and aggregated at several --wire-delay
    values through net/batch.py's Batcher, each packet added at its ready time."""
    from fractions import Fraction

    from facecast.corpus.reader import open_corpus
    from facecast.net.audio import FRAME_SAMPLES, SAMPLE_RATE, file_audio
    from facecast.net.batch import Batcher

    video = open_corpus(args.corpus).clip(args.clip).video
    rows = []
    for kbps in (12.0, 16.0, 24.0):
        feed = file_audio(video, 75, Fraction(25), kbps)
        packets = list(feed.take(3.1))
        seconds = len(feed.pcm) / SAMPLE_RATE
        for delay in (0, 20, 40, 120, 250):
            batcher = Batcher(session=1, max_delay_ms=delay, wall_ms=lambda: 0)
            for pts, data in packets:
                t = (pts + FRAME_SAMPLES) / SAMPLE_RATE
                if batcher.deadline() <= t:
                    batcher.flush(t)
                batcher.audio(pts, data, t)
            batcher.flush()
            s = batcher.audio_stats
            rows.append({"audio_kbps_target": kbps, "wire_delay_ms": delay,
                         "opus_kbps": round(8 * s["audio_bytes"] / seconds / 1000, 3),
                         "audio_wire_kbps": round(8 * s["audio_wire_bytes"] / seconds / 1000, 3),
                         "messages_per_s": round(s["audio_messages"] / seconds, 2)})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--corpus", type=Path, default=CORPUS)
    ap.add_argument("--clip", default=HELD_OUT)
    ap.add_argument("--kbps", type=float, default=2.0)
    ap.add_argument("--audio-kbps", type=float, default=16.0)
    ap.add_argument("--wire-delay", type=int, default=120)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    need_corpus(args.corpus)
    table = schedule_table(args)
    with_audio = run(args, True)
    without = run(args, False)
    report = {"benchmark": "av_sync", "model": str(args.model), "clip": args.clip, "kbps": args.kbps,
              "audio_kbps_target": args.audio_kbps, "wire_delay_ms": args.wire_delay, "seconds": args.seconds,
              "with_audio": with_audio, "no_audio": without, "audio_schedule": table,
              "sound_costs_wire_kbps": None if None in (with_audio["wire_kbps"], without["wire_kbps"])
              else round(with_audio["wire_kbps"] - without["wire_kbps"], 3),
              "note": "loopback; timings on a shared, loaded machine"}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "av_sync.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
