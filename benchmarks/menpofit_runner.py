"""The menpofit side of benchmarks/menpofit_side_by_side.py; runs inside its own venv.

menpofit 0.7.1 needs numpy<2 and scipy<1.14, so this script imports nothing of
facecast. It builds a HolisticAAM of the labelled frames (corpus landmarks used
for that and for scoring only), then tracks each clip: the first frame from the
same Haar cascade and the same box-to-shape rule as facecast's tracker, every
later frame from the previous fit. Prints one JSON object.

    python menpofit_runner.py CORPUS LABELS --clips a b c --algorithm po|wiberg
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import av
import cv2
import numpy as np

# The same constants as track/detect.py (kept in step by hand: this side
# cannot import facecast).
BOX_OFFSET = (0.007, 0.127)
BOX_SCALE = 2.50


def frames_of(video: Path):
    with av.open(str(video)) as c:
        for f in c.decode(video=0):
            yield f.to_ndarray(format="rgb24")


def to_image(frame: np.ndarray, channels: str):
    from menpo.image import Image

    if channels == "gray":
        g = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0
        return Image(g[None])
    return Image(np.moveaxis(frame.astype(np.float64) / 255.0, -1, 0))


def pointcloud(xy: np.ndarray):
    from menpo.shape import PointCloud

    return PointCloud(np.asarray(xy, np.float64)[:, ::-1].copy())   # menpo is (y, x)


def detect(frame: np.ndarray):
    cascade = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
    g = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    side = max(20, int(min(g.shape) * 0.15))
    found = cascade.detectMultiScale(g, scaleFactor=1.05, minNeighbors=3, minSize=(side, side))
    if len(found) == 0:
        return None
    return max((tuple(map(float, b)) for b in found), key=lambda b: b[2] * b[3])


def nme(tracked: np.ndarray, truth: np.ndarray) -> float:
    io = np.linalg.norm(truth[36] - truth[45])
    return float(np.linalg.norm(tracked - truth, axis=1).mean() / io)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("corpus")
    p.add_argument("labels")
    p.add_argument("--clips", nargs="+", required=True)
    p.add_argument("--algorithm", choices=["po", "wiberg"], default="po")
    p.add_argument("--diagonal", type=int, default=150)
    p.add_argument("--channels", choices=["gray", "rgb"], default="gray")
    p.add_argument("--iterations", type=int, default=15)
    args = p.parse_args()
    cv2.setNumThreads(1)              # one core, as on the facecast side

    corpus = Path(args.corpus)
    images = _labelled_images(corpus, Path(args.labels), args.channels)
    aam, fitter, build_seconds = _aam_fitter(images, args)
    mean = aam.reference_shape.points[:, ::-1]                # (x, y)
    unit = mean - mean.mean(axis=0)
    unit /= np.linalg.norm(unit)
    run = _Tracking()
    for clip in args.clips:
        _track_clip(fitter, unit, corpus, clip, args, run)
    e = np.asarray(run.errors)
    json.dump({
        "side": "menpofit", "algorithm": args.algorithm, "channels": args.channels,
        "diagonal": args.diagonal, "iterations": args.iterations, "clips": len(args.clips),
        "frames": run.frames, "scored_frames": len(e),
        "nme": round(float(e.mean()), 5), "nme_p95": round(float(np.percentile(e, 95)), 5),
        "lost_frames": int((e > 0.05).sum()), "frames_without_detection": run.no_detection,
        "fps": round(run.frames / run.seconds, 2), "cpu_fps": round(run.frames / run.cpu_seconds, 2),
        "build_seconds": round(build_seconds, 1),
    }, sys.stdout)
    print()
    return 0


def _labelled_images(corpus: Path, labels: Path, channels: str) -> list:
    """The frames the labels file lists, as menpo images with their corpus landmarks."""
    pairs = []
    for line in labels.read_text().splitlines():
        body = line.split("#", 1)[0].split()
        if len(body) == 2:
            pairs.append((body[0], int(body[1])))
    images = []
    for clip, index in pairs:
        lm = np.load(corpus / "landmarks" / f"{clip}.npy", allow_pickle=False)
        video = next((corpus / "video").glob(f"{clip}.*"))
        for i, frame in enumerate(frames_of(video)):
            if i == index:
                image = to_image(frame, channels)
                image.landmarks["PTS"] = pointcloud(lm[i])
                images.append(image)
                break
    return images


def _aam_fitter(images: list, args):
    """(the HolisticAAM of ``images``, its Lucas-Kanade fitter, seconds the AAM took to build)."""
    from menpo.feature import no_op
    from menpofit.aam import (HolisticAAM, LucasKanadeAAMFitter, ProjectOutInverseCompositional,
                              WibergInverseCompositional)

    t0 = time.perf_counter()
    aam = HolisticAAM(images, group="PTS", diagonal=args.diagonal, scales=(0.5, 1.0),
                      holistic_features=no_op, verbose=False)
    build_seconds = time.perf_counter() - t0
    algorithm = WibergInverseCompositional if args.algorithm == "wiberg" else ProjectOutInverseCompositional
    fitter = LucasKanadeAAMFitter(aam, lk_algorithm_cls=algorithm, n_shape=[5, 15],
                                  n_appearance=[30, 100])
    return aam, fitter, build_seconds


class _Tracking:
    """Sums over the tracked clips."""

    def __init__(self):
        self.errors: list[float] = []
        self.seconds = 0.0
        self.cpu_seconds = 0.0
        self.frames = 0
        self.no_detection = 0


def _start_shape(frame: np.ndarray, unit: np.ndarray) -> np.ndarray | None:
    """The unit mean shape placed in the detector's box by facecast's rule, or None."""
    box = detect(frame)
    if box is None:
        return None
    x, y, w, h = box
    centre = np.array([x + w / 2 + BOX_OFFSET[0] * w, y + h / 2 + BOX_OFFSET[1] * w])
    return unit * BOX_SCALE * w + centre


def _track_clip(fitter, unit: np.ndarray, corpus: Path, clip: str, args, run: _Tracking) -> None:
    """Track one clip, each frame from the previous fit (the first from a detection)."""
    lm = np.load(corpus / "landmarks" / f"{clip}.npy", allow_pickle=False)
    video = next((corpus / "video").glob(f"{clip}.*"))
    shape = None
    for i, frame in enumerate(frames_of(video)):
        image = to_image(frame, args.channels)
        start, cpu_start = time.perf_counter(), time.process_time()
        if shape is None:
            shape = _start_shape(frame, unit)
            if shape is None:
                run.no_detection += 1
                run.seconds += time.perf_counter() - start
                run.cpu_seconds += time.process_time() - cpu_start
                run.frames += 1
                continue
        result = fitter.fit_from_shape(image, pointcloud(shape), max_iters=args.iterations)
        shape = result.final_shape.points[:, ::-1].copy()
        run.seconds += time.perf_counter() - start
        run.cpu_seconds += time.process_time() - cpu_start
        run.frames += 1
        if i < len(lm) and np.all(np.isfinite(lm[i])):
            run.errors.append(nme(shape, lm[i].astype(np.float64)))


if __name__ == "__main__":
    sys.exit(main())
