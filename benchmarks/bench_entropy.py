"""Why the range coder: its bits against Exp-Golomb codes and the empirical entropy, on GRID.

Encodes held-out GRID clips two-pass at each rate, records every quantised
residual the encoder codes (by component and intra/predicted), and counts, for
the same indices:

- ``range_coder_bits``: what the bitstream's adaptive binary range coder spent on them;
- ``exp_golomb_bits``: the best Exp-Golomb code of order k (chosen per component and
  mode, the choice itself sent free) - Rice-like prefix codes cost >= 1 bit per value;
- ``ideal_static_bits``: the empirical entropy per component and mode, a static code
  that knew the clip's histograms exactly (and sent them free).

    python benchmarks/bench_entropy.py [--model out/m100.fcm] [--clips 10] [--kbps 1 2]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from _common import CORPUS, ROOT, need_corpus
from facecast.codec import encoder as encoder_module
from facecast.codec.encoder import encode_all
from facecast.codec.entropy import exp_golomb_bits, ideal_bits
from facecast.model.modelio import load_model
from facecast.codec.ratecontrol import plan_two_pass
from facecast.corpus.reader import held_out_corpus
from facecast.model.clips import clip_params
from facecast.corpus.reader import open_corpus


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--model", default=str(ROOT / "out" / "bench" / "build-100-mean.fcm"))
    ap.add_argument("--clips", type=int, default=10)
    ap.add_argument("--kbps", type=float, nargs="+", default=[1.0, 2.0])
    args = ap.parse_args()
    model = load_model(args.model)
    corpus = held_out_corpus(model, open_corpus(need_corpus(Path(args.corpus))), args.clips)
    seqs = [p.sequence for p in clip_params(model, corpus, keep_images=False)]
    real_encode = encoder_module.entropy.encode_residual
    out = {}
    for kbps in args.kbps:
        values: dict[tuple[int, int], list[int]] = {}
        spent = [0.0]
        frames = 0

        def recording(enc, probs, base, k, v, n_components):
            before_range, before_bytes = enc.range, len(enc.out)
            real_encode(enc, probs, base, k, v)
            spent[0] += math.log2(before_range / enc.range) + 8 * (len(enc.out) - before_bytes)
            j = recording.count % n_components
            recording.count += 1
            values.setdefault((j, int(base >= 225)), []).append(v)

        for seq in seqs:
            settings, schedule = plan_two_pass(model, kbps, seq)
            n = 4 + settings.header.n_c
            recording.count = 0
            encoder_module.entropy.encode_residual = \
                lambda e, p, b, k, v, n=n: recording(e, p, b, k, v, n)
            try:
                encode_all(settings, seq.frames(), schedule)
            finally:
                encoder_module.entropy.encode_residual = real_encode
            frames += len(seq.pose)
        eg = sum(min(exp_golomb_bits(v, k) for k in range(10)) for v in values.values())
        ideal = sum(ideal_bits(v) for v in values.values())
        out[str(kbps)] = {"frames": frames, "range_coder_bits_per_frame": round(spent[0] / frames, 2),
                          "exp_golomb_bits_per_frame": round(eg / frames, 2),
                          "ideal_static_bits_per_frame": round(ideal / frames, 2),
                          "range_coder_over_ideal": round(spent[0] / ideal, 3),
                          "exp_golomb_over_ideal": round(eg / ideal, 3)}
    print(json.dumps({"benchmark": "entropy", "clips": len(seqs), "by_kbps": out}))


if __name__ == "__main__":
    main()
