"""The automatic landmarks (``facecast landmarks``, enrol/detect.py): accuracy, speed, detection.

* GRID s1, N clips spread over the corpus (every k-th by name): the normalised mean
  error of the detector's 68 points against the corpus's landmarks (mean point distance
  over the inter-ocular distance, outer eye corners 36 and 45, of the corpus's points),
  median and p90 over frames; the fraction of frames that agree exactly; frames per
  second of ``detect_clip`` (decoding included, wall clock and CPU time) and the
  detection rate. GRID's landmarks were made by the same dlib predictor, so this is
  agreement with the tool that made them, not accuracy against people.
* GRID frames resized (x0.4 to x3): other face sizes, against the corpus's points
  scaled alike.
* The four other talkers (no ground truth): detection rate, median confidence, median
  inter-ocular distance, and a PNG of one frame per talker with the points drawn.
* The synthetic talker (exact landmarks): the same error against its ground truth, at
  its own size and texture and at another geometry and texture (larger, off centre,
  another skin seed, 360x288).

    python benchmarks/bench_detect.py [--clips 20] [--png /tmp/facecast-detect-other-talkers.png]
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
import numpy as np
from _common import CORPUS, OUT, need_corpus

OTHER = CORPUS.parent / "other-talkers"
EYE_CORNERS = (36, 45)
# iBUG groups, for the per-region errors and for drawing.
GROUPS = {"jaw": range(17), "brows": range(17, 27), "nose": range(27, 36),
          "eyes": range(36, 48), "lips": range(48, 68)}
POLYLINES = [(0, 17, False), (17, 22, False), (22, 27, False), (27, 31, False), (31, 36, False),
             (36, 42, True), (42, 48, True), (48, 60, True), (60, 68, True)]


def nme(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per frame: mean point distance / inter-ocular distance of ``truth``; NaN where
    either has no face."""
    iod = np.linalg.norm(truth[:, EYE_CORNERS[0]] - truth[:, EYE_CORNERS[1]], axis=1)
    return np.linalg.norm(points - truth, axis=2).mean(axis=1) / iod


def group_nme(points: np.ndarray, truth: np.ndarray) -> dict:
    iod = np.linalg.norm(truth[:, EYE_CORNERS[0]] - truth[:, EYE_CORNERS[1]], axis=1)
    dist = np.linalg.norm(points - truth, axis=2) / iod[:, None]
    return {name: round(float(np.nanmedian(dist[:, list(idx)].mean(axis=1))), 4)
            for name, idx in GROUPS.items()}


def timed_detect(video, face=None):
    from facecast.enrol.detect import detect_clip

    wall, cpu = time.perf_counter(), time.process_time()
    points, scores = detect_clip(video, face=face)
    return points, scores, time.perf_counter() - wall, time.process_time() - cpu


def bench_grid(root: Path, n_clips: int) -> dict:
    from facecast.corpus.reader import open_corpus, read_landmarks

    clips = open_corpus(root).clips
    step = max(1, len(clips) // n_clips)
    chosen = clips[::step][:n_clips]
    errors, found, truth_found, wall, cpu, frames = [], [], [], 0.0, 0.0, 0
    for clip in chosen:
        truth = read_landmarks(clip)
        points, scores, w, c = timed_detect(clip.video)
        if len(points) != len(truth):
            raise SystemExit(f"{clip.video}: {len(points)} frames decoded, {len(truth)} landmarks")
        errors.append(nme(points, truth))
        found.append(np.isfinite(scores))
        truth_found.append(np.isfinite(truth).all(axis=(1, 2)))
        wall, cpu, frames = wall + w, cpu + c, frames + len(points)
    e = np.concatenate(errors)
    f, t = np.concatenate(found), np.concatenate(truth_found)
    scored = e[np.isfinite(e)]
    return {"clips": len(chosen), "frames": frames,
            "nme_median": round(float(np.median(scored)), 5),
            "nme_p90": round(float(np.percentile(scored, 90)), 5),
            "nme_max": round(float(scored.max()), 5),
            "frames_agreeing_exactly": round(float(np.mean(scored == 0)), 4),
            "detection_rate": round(float(f.mean()), 4),
            "corpus_detection_rate": round(float(t.mean()), 4),
            "found_where_corpus_has_none": int((f & ~t).sum()),
            "missed_where_corpus_has_one": int((~f & t).sum()),
            "fps_wall": round(frames / wall, 1), "fps_cpu": round(frames / cpu, 1)}


def bench_scales(root: Path, n_clips: int, scales=(0.4, 0.5, 0.7, 1.5, 2.0, 3.0)) -> dict:
    """GRID frames resized (every 5th frame of ``n_clips`` clips): the faces of other sizes
    a recording may have, against the corpus's points scaled alike."""
    import cv2
    from facecast.corpus.reader import iter_video, open_corpus, read_landmarks
    from facecast.enrol.detect import Detector

    clips = open_corpus(root).clips
    chosen = clips[:: max(1, len(clips) // n_clips)][:n_clips]
    frames = []
    for clip in chosen:
        truth = read_landmarks(clip)
        frames += [(img, truth[i]) for i, img in enumerate(iter_video(clip.video))
                   if i % 5 == 0 and np.isfinite(truth[i]).all()]
    out = {}
    for scale in scales:
        detector, errors, found, wall, cpu = Detector(), [], 0, 0.0, 0.0
        for image, truth in frames:
            resized = cv2.resize(image, None, fx=scale, fy=scale,
                                 interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC)
            start, start_cpu = time.perf_counter(), time.process_time()
            points, score = detector.landmarks(resized)
            wall += time.perf_counter() - start
            cpu += time.process_time() - start_cpu
            found += bool(np.isfinite(score))
            errors.append(nme(points[None], ((truth + 0.5) * scale - 0.5)[None])[0])
        e = np.array(errors)
        e = e[np.isfinite(e)]
        out[f"x{scale:g}"] = {"frames": len(frames), "image": f"{round(360 * scale)}x{round(288 * scale)}",
                              "detection_rate": round(found / len(frames), 4),
                              "nme_median": round(float(np.median(e)), 4) if e.size else None,
                              "nme_p90": round(float(np.percentile(e, 90)), 4) if e.size else None,
                              "fps_wall": round(len(frames) / wall, 1),
                              "fps_cpu": round(len(frames) / cpu, 1)}
    return out


def draw(image: np.ndarray, points: np.ndarray, label: str) -> np.ndarray:
    import cv2

    out = cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    if np.isfinite(points).all():
        pts = np.round(points * 2 + 0.5).astype(np.int32)
        for start, end, closed in POLYLINES:
            cv2.polylines(out, [pts[start:end]], closed, (0, 255, 0), 1, cv2.LINE_AA)
        for x, y in pts:
            cv2.circle(out, (int(x), int(y)), 2, (255, 40, 40), -1, cv2.LINE_AA)
    cv2.putText(out, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    return out


def bench_other(folder: Path, png: Path) -> dict:
    import cv2
    from facecast.corpus.reader import iter_video

    results, tiles = {}, []
    for video in sorted(folder.glob("*.mpg")):
        points, scores, w, c = timed_detect(video)
        ok = np.isfinite(scores)
        iod = np.linalg.norm(points[ok, EYE_CORNERS[0]] - points[ok, EYE_CORNERS[1]], axis=1)
        results[video.stem] = {"frames": len(scores), "detection_rate": round(float(ok.mean()), 4),
                               "median_confidence": round(float(np.median(scores[ok])), 3) if ok.any() else None,
                               "min_confidence": round(float(scores[ok].min()), 3) if ok.any() else None,
                               "median_inter_ocular_px": round(float(np.median(iod)), 1) if ok.any() else None,
                               "fps_wall": round(len(scores) / w, 1), "fps_cpu": round(len(scores) / c, 1)}
        middle = len(scores) // 2
        image = next(img for i, img in enumerate(iter_video(video)) if i == middle)
        tiles.append(draw(image, points[middle], f"{video.stem} frame {middle}  score {scores[middle]:.2f}"))
    if tiles:
        while len(tiles) % 2:
            tiles.append(np.zeros_like(tiles[0]))
        rows = [np.hstack(tiles[i:i + 2]) for i in range(0, len(tiles), 2)]
        png.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(png), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
    return results


def bench_synthetic(n_clips: int, workdir: Path) -> dict:
    from facecast.corpus.synthetic import (
        _encode,
        lossless_pix_fmt,
        render_face,
        synthetic_clip,
    )

    variants = {"own (160x128, seed 0)": ((160, 128), None, 0),
                "other (360x288, x1.9, off centre, seed 3)": ((360, 288), (1.9, (60.0, 25.0)), 3)}
    out = {}
    for name, (size, geometry, seed) in variants.items():
        errors, found, truths, pointss = [], [], [], []
        for i in range(n_clips):
            clip = synthetic_clip(i, n_frames=30)
            truth, frames = clip.landmarks, clip.frames
            if geometry is not None:
                zoom, (dx, dy) = geometry
                centre = np.array([80.0, 64.0], np.float32)
                target = np.array([size[0] / 2 + dx, size[1] / 2 + dy], np.float32)
                truth = ((truth - centre) * zoom + target).astype(np.float32)
                frames = np.stack([render_face(lm, size, seed=seed) for lm in truth])
            video = workdir / f"syn-{seed}-{i}.mkv"
            _encode(str(video), frames, 25, lossless_pix_fmt())
            points, scores, _, _ = timed_detect(video)
            errors.append(nme(points, truth))
            found.append(np.isfinite(scores))
            truths.append(truth)
            pointss.append(points)
        e = np.concatenate(errors)
        scored = e[np.isfinite(e)]
        out[name] = {"clips": n_clips, "frames": int(e.size),
                     "detection_rate": round(float(np.concatenate(found).mean()), 4),
                     "nme_median": round(float(np.median(scored)), 4) if scored.size else None,
                     "nme_p90": round(float(np.percentile(scored, 90)), 4) if scored.size else None,
                     "nme_median_by_region": group_nme(np.concatenate(pointss), np.concatenate(truths))}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--corpus", type=Path, default=CORPUS)
    p.add_argument("--other", type=Path, default=OTHER, help="folder of other talkers' videos")
    p.add_argument("--clips", type=int, default=20, help="GRID clips, spread over the corpus")
    p.add_argument("--scale-clips", type=int, default=4, help="GRID clips for the rescaled faces")
    p.add_argument("--synthetic-clips", type=int, default=3)
    p.add_argument("--png", type=Path, default=Path("/tmp/facecast-detect-other-talkers.png"))
    args = p.parse_args()
    root = need_corpus(args.corpus)

    import tempfile

    import cv2

    cv2.setNumThreads(1)
    result = {"grid": bench_grid(root, args.clips),
              "grid_rescaled": bench_scales(root, args.scale_clips)}
    if args.other.is_dir():
        result["other_talkers"] = bench_other(args.other, args.png)
        result["png"] = str(args.png)
    with tempfile.TemporaryDirectory() as work:
        result["synthetic"] = bench_synthetic(args.synthetic_clips, Path(work))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "detect.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
