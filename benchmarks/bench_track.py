"""Tracking accuracy, speed and PSNR on held-out GRID clips, for one or more models.

Runs what ``facecast eval track MODEL CORPUS --json --clips N`` runs, for each
model given (default: a model of the 50 labelled frames, built here if absent),
one thread, and writes the JSON list to out/bench/track_eval.json.

    python benchmarks/bench_track.py [--clips 20] [--model M ...]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, need_corpus  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--corpus", type=Path, default=CORPUS)
    p.add_argument("--clips", type=int, default=20)
    p.add_argument("--model", type=Path, nargs="*", default=None)
    args = p.parse_args()
    corpus_root = need_corpus(args.corpus)
    import cv2

    cv2.setNumThreads(1)              # one core: no OpenCV worker threads either

    from facecast.model.build import build_model
    from facecast.model.modelio import load_model, save_model
    from facecast.corpus.reader import open_corpus, read_labelled_list
    from facecast.track.aam import FittingModel
    from facecast.track.appearance import fitting_appearance
    from facecast.track.evaluate import evaluate_tracking, held_out_clips

    corpus = open_corpus(corpus_root)
    paths = args.model
    if not paths:
        path = OUT / "track-l50.fcm"
        if not path.exists():
            model, _ = build_model(corpus, frames=read_labelled_list(corpus_root / "labelled-50.txt"),
                                   progress=False)
            save_model(model, path)
        paths = [path]
    results = []
    for path in paths:
        model = load_model(path)
        appearance, source = fitting_appearance(model, path, corpus)   # checked by clip hashes
        fitting = FittingModel(model, appearance=appearance)
        result = evaluate_tracking(model, fitting, held_out_clips(model, corpus, clips=args.clips),
                                   progress=False)
        result.update(model=str(path), fitting_appearance=source, load_average=os.getloadavg())
        results.append(result)
        print(json.dumps(result), flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "track_eval.json").write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
