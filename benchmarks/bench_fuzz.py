"""Fuzz the reference decoder: at least 100,000 random and mutated packets, headers and files.

Every input must either decode or raise BitstreamError; anything else (IndexError,
struct.error, OverflowError, a hang) is a "foreign" exception and is counted,
with the first few inputs that caused one. The streams fuzzed are the spec's test
vectors (the plain stream and the one with two segments opening and closing) and a
longer synthetic stream with 24 c components, several frames per
packet and predicted packets; mutated packets are decoded both cold and after
their valid predecessors (so predicted-packet paths are reached).

    python benchmarks/bench_fuzz.py [--packets 100000] [--seed 0]

Prints one JSON object; exit status 1 if there was any foreign exception.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from fractions import Fraction
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from facecast.codec.bitstream import Decoder, StreamHeader, split_stream, stream_bytes
from facecast.params import FrameParams
from facecast.codec.encoder import EncoderSettings, encode_all
from facecast.errors import BitstreamError

VECTORS = Path(__file__).resolve().parents[1] / "spec" / "vectors"


def vector_stream():
    info = json.loads((VECTORS / "model.json").read_text())
    key = SimpleNamespace(model_id=info["model_id"], combined_variances=np.array(info["combined_variances"]))
    header = (VECTORS / "header.bin").read_bytes()
    _, packets = split_stream((VECTORS / "stream.fcs").read_bytes())
    return key, header, packets


def segment_vector_stream():
    """The spec's stream with two segments opening and closing."""
    info = json.loads((VECTORS / "model.json").read_text())
    seg = json.loads((VECTORS / "expected-segments.json").read_text())
    key = SimpleNamespace(model_id=info["model_id"], combined_variances=np.array(info["combined_variances"]),
                          segment_variances=[np.array(v) for v in seg["segment_variances"]])
    header, packets = split_stream((VECTORS / seg["stream_file"]).read_bytes())
    return key, header.to_bytes(), packets


def synthetic_stream(seed: int = 7):
    rng = np.random.default_rng(seed)
    n_c = 24
    header = StreamHeader("5a" * 16, Fraction(25), 150, (120, 121, 100, 99), (2900, 70, 1600, 1850),
                          (16, 15, 18, 18), (8, 8, 6, 6), 4, tuple(int(v) for v in rng.integers(0, 4, n_c)))
    variances = np.geomspace(2e6, 5e3, n_c)
    settings = EncoderSettings(header=header, variances=variances, intra_interval=13,
                               frames_per_packet=5, rdo=1.5)
    pose = np.array([350.0, 8.0, 160.0, 185.0]) + np.cumsum(rng.normal(0, [1.5, 1.5, .3, .3], (200, 4)), 0)
    c = np.cumsum(rng.normal(0, 80, (200, n_c)), 0) * 0.3 + rng.normal(0, 200, (200, n_c))
    _, packets = encode_all(settings, [FrameParams(i, pose[i], c[i]) for i in range(200)])
    key = SimpleNamespace(model_id=header.model_id, combined_variances=variances)
    return key, header.to_bytes(), [p.data for p in packets]


def mutate(data: bytes, rng: random.Random) -> bytes:
    data = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        kind = rng.choice(("flip", "set", "insert", "delete", "truncate", "extend", "swap"))
        i = rng.randrange(len(data)) if data else 0
        if kind == "flip" and data:
            data[i] ^= 1 << rng.randrange(8)
        elif kind == "set" and data:
            data[i] = rng.choice((0, 0xFF, 0x7F, 0x80, rng.randrange(256)))
        elif kind == "insert":
            data.insert(i, rng.randrange(256))
        elif kind == "delete" and data:
            del data[i]
        elif kind == "truncate":
            del data[i:]
        elif kind == "extend":
            data += bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif kind == "swap" and len(data) > 1:
            j = rng.randrange(len(data))
            data[i], data[j] = data[j], data[i]
    return bytes(data)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--packets", type=int, default=100_000, help="packets to fuzz (default 100000)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    streams = [vector_stream(), segment_vector_stream(), synthetic_stream()]
    counts = {"packets": 0, "packets_decoded": 0, "packets_rejected": 0, "headers": 0,
              "headers_rejected": 0, "files": 0, "files_rejected": 0, "foreign": 0}
    foreign_examples = []
    slowest = 0.0

    def attempt(fn, what: str, data: bytes) -> bool | None:
        nonlocal slowest
        start = time.perf_counter()
        try:
            fn(data)
            ok = True
        except BitstreamError:
            ok = False
        except Exception as exc:           # noqa: BLE001 - counting what must never happen
            counts["foreign"] += 1
            if len(foreign_examples) < 10:
                foreign_examples.append({"what": what, "error": repr(exc), "hex": data.hex()})
            ok = None
        slowest = max(slowest, time.perf_counter() - start)
        return ok

    start = time.perf_counter()
    while counts["packets"] < args.packets:
        key, header, packets = streams[rng.randrange(len(streams))]
        roll = rng.random()
        if roll < 0.05:                              # a header: random or mutated
            blob = mutate(header, rng) if rng.random() < 0.8 else rng.randbytes(rng.randint(0, 80))
            counts["headers"] += 1
            counts["headers_rejected"] += attempt(lambda d: Decoder(StreamHeader.from_bytes(d), key),
                                                  "header", blob) is False
            continue
        if roll < 0.08:                              # a whole stream file
            blob = mutate(stream_bytes(StreamHeader.from_bytes(header), packets), rng)
            counts["files"] += 1

            def whole(d, key=key):
                h, ps = split_stream(d)
                dec = Decoder(h, key)
                for p in ps:
                    try:
                        dec.decode(p)
                    except BitstreamError:
                        pass
            counts["files_rejected"] += attempt(whole, "file", blob) is False
            continue
        decoder = Decoder(header, key)
        k = rng.randrange(len(packets))
        if rng.random() < 0.5:                       # reach the predicted-packet paths
            for p in packets[:k]:
                decoder.decode(p)
        if rng.random() < 0.25:
            blob = rng.randbytes(rng.randint(0, 120))
            if blob and rng.random() < 0.5:
                blob = bytes([packets[k][0]]) + blob[1:]   # a plausible first byte
        else:
            blob = mutate(packets[k], rng)
        counts["packets"] += 1
        result = attempt(decoder.decode, "packet", blob)
        counts["packets_decoded"] += result is True
        counts["packets_rejected"] += result is False
    out = {"benchmark": "fuzz", **counts, "seconds": round(time.perf_counter() - start, 1),
           "slowest_input_ms": round(1000 * slowest, 2), "seed": args.seed,
           "foreign_examples": foreign_examples}
    print(json.dumps(out))
    return 1 if counts["foreign"] else 0


if __name__ == "__main__":
    sys.exit(main())
