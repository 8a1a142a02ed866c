"""Tracking speed on one thread, frames decoded beforehand: median of several passes.

The model of the 50 labelled frames (built if absent) tracks the first N held-out
clips, decoded into memory first; each pass tracks every clip from the detector.
Reports frames/s of the whole per-frame step (fit + the model's projection for
c + detection where needed) and of the fit alone, median over passes (the machine
is shared: the median discounts another job's bursts). ``cpu_fps`` divides by the
process's CPU time instead of the wall clock: on a machine with more runnable jobs
than cores it is the work one core does per frame, without the time spent waiting
for a core (the wall clock is still quoted; it includes that wait).

    python benchmarks/bench_track_speed.py [--clips 4] [--passes 5]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, median, need_corpus  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--corpus", type=Path, default=CORPUS)
    p.add_argument("--clips", type=int, default=4)
    p.add_argument("--passes", type=int, default=5)
    args = p.parse_args()
    root = need_corpus(args.corpus)

    from facecast.model.build import build_model
    from facecast.model.modelio import load_model, save_model
    from facecast.corpus.reader import iter_video, open_corpus, read_labelled_list
    from facecast.track.aam import FittingModel, to_gray
    from facecast.track.appearance import fitting_appearance
    from facecast.track.evaluate import held_out_clips
    from facecast.track.tracker import Tracker

    import cv2

    cv2.setNumThreads(1)              # one core: no OpenCV worker threads either
    corpus = open_corpus(root)
    path = OUT / "track-l50.fcm"
    if not path.exists():
        model, _ = build_model(corpus, frames=read_labelled_list(root / "labelled-50.txt"),
                               progress=False)
        save_model(model, path)
    model = load_model(path)
    appearance, _ = fitting_appearance(model, path, corpus)
    fitting = FittingModel(model, appearance=appearance)
    clips = held_out_clips(model, corpus, clips=args.clips).clips
    videos = [list(iter_video(c)) for c in clips]
    n = sum(len(v) for v in videos)

    whole, whole_cpu, fit_only = [], [], []
    for _ in range(args.passes):
        seconds = 0.0
        starts = []
        cpu0 = time.process_time()
        for frames in videos:
            tracker = Tracker(model, fitting)
            for frame in frames:
                r = tracker.track(frame)
                seconds += r.seconds
                starts.append(r.landmarks)
        whole_cpu.append(n / (time.process_time() - cpu0))
        whole.append(n / seconds)
        # The fit alone, from the landmarks the tracker found the frame before.
        t0 = time.perf_counter()
        i = 0
        for frames in videos:
            for k, frame in enumerate(frames):
                if k:
                    fitting.fit(to_gray(frame), starts[i - 1], tracker.iterations)
                i += 1
        fit_only.append((n - len(videos)) / (time.perf_counter() - t0))
    result = {"clips": [c.name for c in clips], "frames": n, "passes": args.passes,
              "fps": round(median(whole), 1), "fps_passes": [round(v, 1) for v in whole],
              "cpu_fps": round(median(whole_cpu), 1),
              "cpu_fps_passes": [round(v, 1) for v in whole_cpu],
              "fit_fps": round(median(fit_only), 1),
              "fit_fps_passes": [round(v, 1) for v in fit_only],
              "load_average": os.getloadavg()}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "track_speed.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
