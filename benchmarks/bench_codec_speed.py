"""Encode and decode frames per second on one thread, excluding projection and rendering.

Projects a few held-out GRID clips once (or, without the corpus, uses the
synthetic talker), plans one stream per rate from them, then times the encoder
(``encode_all`` on the plan) and the reference decoder (``Decoder.decode`` on the
packets) alone, over repeated passes; prints medians. Planning (the two-pass
analysis) is timed separately: a live encoder does not run it per stream.

    python benchmarks/bench_codec_speed.py [--model out/m100.fcm] [--clips 4] [--repeats 5]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from _common import CORPUS, ROOT, median, need_corpus  # noqa: E402
from facecast.codec.bitstream import Decoder  # noqa: E402
from facecast.codec.encoder import encode_all  # noqa: E402
from facecast.model.modelio import load_model  # noqa: E402
from facecast.codec.ratecontrol import plan_two_pass  # noqa: E402
from facecast.params import Sequence  # noqa: E402
from facecast.corpus.reader import held_out_corpus  # noqa: E402
from facecast.model.clips import clip_params  # noqa: E402
from facecast.corpus.reader import open_corpus  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--model", default=str(ROOT / "out" / "bench" / "build-100-mean.fcm"))
    ap.add_argument("--clips", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--kbps", type=float, nargs="+", default=[1.0, 2.0, 8.0])
    args = ap.parse_args()
    model = load_model(args.model)
    corpus = held_out_corpus(model, open_corpus(need_corpus(Path(args.corpus))), args.clips)
    seqs = [p.sequence for p in clip_params(model, corpus, keep_images=False)]
    joined = Sequence(np.concatenate([s.pose for s in seqs]), np.concatenate([s.c for s in seqs]))
    n = len(joined.pose)
    results = {}
    for kbps in args.kbps:
        start = time.perf_counter()
        settings, schedule = plan_two_pass(model, kbps, joined)
        plan_seconds = time.perf_counter() - start
        frames = joined.frames()
        enc, dec = [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            encoder, packets = encode_all(settings, frames, schedule)
            enc.append(n / (time.perf_counter() - start))
            decoder = Decoder(settings.header.to_bytes(), model)
            data = [p.data for p in packets]
            start = time.perf_counter()
            decoded = sum(len(decoder.decode(p)) for p in data)
            dec.append(n / (time.perf_counter() - start))
            assert decoded == n
        results[str(kbps)] = {"encode_fps": round(median(enc), 1), "decode_fps": round(median(dec), 1),
                              "plan_seconds": round(plan_seconds, 2), "n_c": settings.header.n_c,
                              "packets": len(packets)}
    print(json.dumps({"benchmark": "codec_speed", "frames": n, "clips": len(seqs), "threads": 1,
                      "t_combined": model.t_combined, "by_kbps": results}))


if __name__ == "__main__":
    main()
