"""Frame-rate conversion per interpolation plugin: rebuild the frames in between.

A 50 or 60 fps display of a 25 fps stream shows frames between the stream's;
there is no ground truth for those, so this measures the same operation one
octave down: every other frame of a held-out GRID clip's decoded stream (2
kbit/s) is kept, a 12.5 fps stream, and each plugin rebuilds the frames in
between at 25 fps through the player's Timeline; the face PSNR of those rebuilt
frames against the real video, pooled over the clips, per plugin. The decoded
frames themselves (no interpolation) are the reference.

    python benchmarks/bench_net_rate.py [--clips 8]

Prints one JSON object and writes out/bench/net_rate.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, need_corpus  # noqa: E402

import numpy as np  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=str(ROOT / "out" / "m100-codec.fcm"))
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--kbps", type=float, default=2.0)
    args = ap.parse_args(argv)

    from facecast.model.modelio import load_model
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_two_pass
    from facecast.corpus.reader import held_out_corpus
    from facecast.model.clips import clip_params
    from facecast.params import FrameParams
    from facecast.corpus.reader import open_corpus
    from facecast.model.regions import ErrorPool
    from facecast.net.loopback import reference_decode
    from facecast.player.timeline import Timeline
    from facecast.plugins.interpolation import interpolators
    from facecast.progress import track

    need_corpus(Path(args.corpus))
    model = load_model(args.model)
    corpus = held_out_corpus(model, open_corpus(args.corpus), args.clips)
    renderer = model.renderer
    pad = lambda v: np.concatenate([v[4:], np.zeros(model.t_combined - len(v) + 4)])  # noqa: E731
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
    result = {"model": args.model, "clips": args.clips, "kbps": args.kbps, "frames_rebuilt": n_between,
              "psnr_decoded_db": round(decoded_pool.psnr("face"), 3),
              "plugins": {name: {"psnr_db": round(pool.psnr("face"), 3),
                                 "mouth_psnr_db": round(pool.psnr("mouth"), 3),
                                 "below_decoded_db": round(decoded_pool.psnr("face") - pool.psnr("face"), 3)}
                          for name, pool in pools.items()},
              "note": "12.5 fps -> 25 fps, the in-between frames against the real video"}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "net_rate.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
