"""How much landmarks move from frame to frame: the corpus's (dlib's) against an enrolment's tracked ones.

Why an enrolled model scores lower than the corpus model when both are scored with the
corpus landmarks (README "Enrolment"): the measure is the median over clips of the mean
second difference of every point, ``|x[t+1] - 2 x[t] + x[t-1]|``, in units of the clip's
mean outer-eye-corner distance (points 36 and 45), over the frames where both sets have
a face. ``WORK`` is an enrolment's work folder (``facecast enrol ... -o TALKER.fcm`` keeps
``TALKER.work/tracked/<clip>.npy``).

    python benchmarks/bench_landmark_jitter.py out/bench/enrol_grid/auto/talker.work [--clips 90]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from _common import CORPUS


def jitter(points: np.ndarray) -> float:
    """Mean second difference of every point, per mean eye-corner distance."""
    eyes = np.linalg.norm(points[:, 36] - points[:, 45], axis=1).mean()
    return float(np.linalg.norm(points[2:] - 2 * points[1:-1] + points[:-2], axis=2).mean() / eyes)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("work", type=Path, help="an enrolment's work folder (TALKER.work)")
    ap.add_argument("--corpus", type=Path, default=CORPUS)
    ap.add_argument("--clips", type=int, default=90, help="the first N tracked clips (default 90)")
    args = ap.parse_args()
    corpus_rows, tracked_rows = [], []
    for path in sorted((args.work / "tracked").glob("*.npy"))[:args.clips]:
        tracked = np.load(path, allow_pickle=False)
        corpus = np.load(args.corpus / "landmarks" / path.name, allow_pickle=False)
        n = min(len(tracked), len(corpus))
        both = np.isfinite(tracked[:n]).all((1, 2)) & np.isfinite(corpus[:n]).all((1, 2))
        if both.sum() < 3:
            continue
        tracked_rows.append(jitter(tracked[:n][both]))
        corpus_rows.append(jitter(corpus[:n][both]))
    result = {"benchmark": "landmark_jitter", "work": str(args.work), "clips": len(tracked_rows),
              "second_difference_per_eye_distance": {
                  "corpus_median": round(float(np.median(corpus_rows)), 5),
                  "tracked_median": round(float(np.median(tracked_rows)), 5)},
              "ratio": round(float(np.median(corpus_rows) / np.median(tracked_rows)), 2)}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
