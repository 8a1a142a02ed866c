"""render(pose, c) frames per second at 360x288 on one thread: the decoder's hot path.

Loads (or builds, first run) the model of the first 100 clips at 95% variance,
projects 150 frames of held-out clips once, then times render alone over
repeated passes, bicubic (the default) and bilinear side by side, and prints
medians and their ratio.

    python benchmarks/bench_render.py [--model out/bench/build-100-mean.fcm] [--repeats 7]
"""

from __future__ import annotations

import os

# One thread: set before numpy is imported anywhere.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402

from _common import CORPUS, OUT, median, need_corpus  # noqa: E402
from facecast.model import combined as model_ops  # noqa: E402
from facecast.model.modelio import load_model  # noqa: E402
from facecast.corpus.reader import Corpus, iter_labelled_frames, open_corpus  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--model", default=str(OUT / "build-100-mean.fcm"))
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    corpus_path = need_corpus(Path(args.corpus))
    cv2.setNumThreads(1)
    if not Path(args.model).exists():
        Path(args.model).parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "facecast", "build", str(corpus_path), "-o", args.model,
                        "--clips", "100", "-q"], check=True)
    model = load_model(args.model)
    corpus = open_corpus(corpus_path)
    held_out = Corpus(corpus.root, corpus.clips[150:152])
    items = [(model_ops.project(model, image, lm), image)
             for _, _, image, lm in iter_labelled_frames(held_out, progress=False)]
    variants = {"bicubic": cv2.INTER_CUBIC, "bilinear": cv2.INTER_LINEAR}
    rates = {name: [] for name in variants}
    for _ in range(args.repeats):
        for name, interp in variants.items():        # interleaved: both see the same load
            model_ops.RENDER_INTERPOLATION = interp
            start = time.perf_counter()
            for (pose, c), image in items:
                model_ops.render(model, pose, c, image)
            rates[name].append(len(items) / (time.perf_counter() - start))
    model_ops.RENDER_INTERPOLATION = variants["bicubic"]
    h, w = items[0][1].shape[:2]
    out = {"benchmark": "render", "frame_size": [w, h], "frames": len(items), "threads": 1,
           "t_combined": model.t_combined, "n_pixels": model.reference.n_pixels,
           "fps_median": {k: round(median(v), 1) for k, v in rates.items()},
           "fps_all": {k: [round(x) for x in v] for k, v in rates.items()}}
    out["bicubic_over_bilinear"] = round(out["fps_median"]["bicubic"] / out["fps_median"]["bilinear"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
