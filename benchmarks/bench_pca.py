"""Appearance PCA on real data: Gram matrix against randomised SVD, side by side.

For each training-set size, samples the first frames of the corpus into the
mean reference, then runs both methods on the same matrix and reports wall
time and the fraction of the total variance the kept components really capture
(measured by projecting the data, not taken from the methods' own eigenvalues).

    python benchmarks/bench_pca.py [--sizes 1000 3000 7476] [--variance 0.95]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from _common import CORPUS, need_corpus
from facecast.model.build import collect_shapes, hull_area, make_reference, sample_appearance
from facecast.model.pca import pca
from facecast.model.procrustes import generalised_procrustes
from facecast.corpus.reader import Corpus, open_corpus


def captured(data: np.ndarray, mean: np.ndarray, components: np.ndarray) -> float:
    total, kept = 0.0, 0.0
    mean32 = mean.astype(np.float32)
    for start in range(0, len(data), 1024):
        block = data[start:start + 1024] - mean32
        total += float(np.einsum("ij,ij->", block, block, dtype=np.float64))
        proj = block @ components.astype(np.float32)
        kept += float(np.einsum("ij,ij->", proj, proj, dtype=np.float64))
    return kept / total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 7476])
    ap.add_argument("--variance", type=float, default=0.95)
    ap.add_argument("--methods", nargs="+", default=["gram", "randomized"])
    args = ap.parse_args()
    corpus = open_corpus(need_corpus(__import__("pathlib").Path(args.corpus)))
    clips = max(1, int(np.ceil(max(args.sizes) / 75)) + 1)
    corpus = Corpus(corpus.root, corpus.clips[:clips])
    training = collect_shapes(corpus, progress=False)
    mean, _, _ = generalised_procrustes(training.shapes)
    area = float(np.mean([hull_area(s) for s in training.shapes[::10]]))
    ref, _ = make_reference(mean, "mean", None, area)
    data = sample_appearance(corpus, ref, training, progress=True)
    results = []
    for n in args.sizes:
        n = min(n, len(data))
        for method in args.methods:
            start = time.perf_counter()
            model = pca(data[:n], args.variance, method=method)
            seconds = time.perf_counter() - start
            results.append({"n_frames": n, "dims": data.shape[1], "method": method,
                            "seconds": round(seconds, 2), "modes": model.components.shape[1],
                            "captured": round(captured(data[:n], model.mean, model.components), 5)})
            print(json.dumps(results[-1]), flush=True)
    print(json.dumps({"benchmark": "pca", "variance": args.variance, "results": results}))


if __name__ == "__main__":
    main()
