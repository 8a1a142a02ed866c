"""Build time and peak memory of a model of the first N clips (default 100, ~7,500 frames).

Runs ``facecast build`` in a child process so its peak resident memory is
measured alone (getrusage of the children), repeats it, and prints medians.

    python benchmarks/bench_build.py [--clips 100] [--repeats 1] [--variance 0.95]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

from _common import CORPUS, OUT, median, need_corpus


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--clips", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--variance", type=float, default=0.95)
    ap.add_argument("--reference", default="mean")
    args = ap.parse_args()
    corpus = need_corpus(__import__("pathlib").Path(args.corpus))
    OUT.mkdir(parents=True, exist_ok=True)
    model = OUT / f"build-{args.clips}-{args.reference}.fcm"
    seconds, peaks = [], []
    for _ in range(args.repeats):
        start = time.perf_counter()
        # Each child is measured alone: ru_maxrss of RUSAGE_CHILDREN is the largest child so far,
        # so run one child per process of this script when repeats > 1 is used for memory.
        subprocess.run([sys.executable, "-m", "facecast", "build", str(corpus), "-o", str(model),
                        "--clips", str(args.clips), "--variance", str(args.variance),
                        "--reference", args.reference, "-q"], check=True)
        seconds.append(time.perf_counter() - start)
        peaks.append(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024 ** 2)
    info = json.loads(subprocess.run([sys.executable, "-m", "facecast", "info", str(model), "--json"],
                                     check=True, capture_output=True, text=True).stdout)
    print(json.dumps({"benchmark": "build", "clips": args.clips, "variance": args.variance,
                      "reference": args.reference, "n_train": info["n_train"],
                      "t_combined": info["t_combined"], "t_appearance": info["t_appearance"],
                      "seconds_median": round(median(seconds), 1),
                      "seconds": [round(s, 1) for s in seconds],
                      "peak_rss_gb": round(max(peaks), 2), "model": str(model)}))


if __name__ == "__main__":
    main()
