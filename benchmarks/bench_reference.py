"""Mean against canonical reference shape, at the same number of model pixels.

Builds a model of the first ``--train`` clips with each reference plugin (the
builder scales every reference to the same hull area, so both spend about the
same number of pixels), evaluates face, mouth and eye PSNR on the last
``--test`` clips (never trained on), at 95% variance and, so that the
comparison is not one of parameter counts, with the canonical model cut to the
mean model's number of combined parameters. Writes docs/reference-shapes.png: a
held-out frame, and per reference the frame warped into it (the paper's Figure
5A) and its reconstruction.

    python benchmarks/bench_reference.py [--train 100] [--test 50] [--enlarge 1.5 2.0]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from _common import CORPUS, ROOT, need_corpus
from facecast.model.build import build_model
from facecast.model.combined import project, render
from facecast.model.warp import sample_frame
from facecast.corpus.reader import Corpus, iter_labelled_frames, open_corpus
from facecast.evaluation.reconstruct import reconstruct
from facecast.plugins.reference import REGIONS


def region_share(model) -> float:
    """Share of model pixels inside the hulls of the eyes and of the mouth in the reference."""
    h, w = model.reference.size
    mask = np.zeros((h, w), np.uint8)
    for idx in REGIONS.values():
        hull = cv2.convexHull(np.round(model.reference.points[list(idx)]).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 1)
    xs, ys = model.reference.pixels[:, 0], model.reference.pixels[:, 1]
    return float(mask[ys, xs].mean())


def shape_free_picture(model, image, landmarks) -> np.ndarray:
    """``image`` warped into the model's reference shape, with the mesh drawn (Figure 5A)."""
    ref = model.reference
    h, w = ref.size
    canvas = np.full((h, w, 3), 255, np.uint8)
    values = sample_frame(ref, image, landmarks)
    canvas[ref.pixels[:, 1], ref.pixels[:, 0]] = np.clip(values + 0.5, 0, 255).astype(np.uint8)
    big = cv2.resize(canvas, (2 * w, 2 * h), interpolation=cv2.INTER_CUBIC)
    mesh = big.copy()
    for tri in ref.triangles:
        pts = np.round(ref.points[tri] * 2 * 16).astype(np.int32)
        cv2.polylines(mesh, [pts], True, (255, 255, 255), 1, cv2.LINE_AA, 4)
    return cv2.addWeighted(big, 0.7, mesh, 0.3, 0)


def picture(models, test: Corpus, path: Path) -> None:
    """Original, then per model the frame in its reference shape and its reconstruction."""
    _, _, image, landmarks = next(iter(iter_labelled_frames(test, progress=False)))
    x0, y0 = np.floor(landmarks.min(axis=0)).astype(int) - 12
    x1, y1 = np.ceil(landmarks.max(axis=0)).astype(int) + 12
    crop = lambda frame: cv2.resize(frame[max(y0, 0):y1, max(x0, 0):x1], None, fx=2, fy=2,
                                    interpolation=cv2.INTER_CUBIC)
    tiles, labels = [crop(image)], ["original (held out)"]
    for model in models:
        pose, c = project(model, image, landmarks)
        name = model.meta["reference"]["name"]
        tiles += [shape_free_picture(model, image, landmarks), crop(render(model, pose, c, image))]
        labels += [f"{name}: shape-free", f"{name}: rebuilt, t={model.t_combined}"]
    height = max(t.shape[0] for t in tiles) + 24
    padded = []
    for tile, label in zip(tiles, labels):
        tile = np.pad(tile, ((24, height - 24 - tile.shape[0]), (0, 8), (0, 0)), constant_values=255)
        cv2.putText(tile, label, (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        padded.append(tile)
    tiles = padded
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(tiles, axis=1), cv2.COLOR_RGB2BGR))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--train", type=int, default=100)
    ap.add_argument("--test", type=int, default=50)
    ap.add_argument("--variance", type=float, default=0.95)
    ap.add_argument("--enlarge", type=float, nargs="+", default=[1.5, 2.0])
    ap.add_argument("--picture-only", action="store_true",
                    help="build on --train clips and write docs/reference-shapes.png only")
    args = ap.parse_args()
    corpus = open_corpus(need_corpus(Path(args.corpus)))
    train = Corpus(corpus.root, corpus.clips[:args.train])
    test = Corpus(corpus.root, corpus.clips[-args.test:])
    rows, models = [], []
    mean_t = None
    runs = [("mean", None, None)]
    for k in args.enlarge:
        runs += [("canonical", {"enlarge": k}, None), ("canonical", {"enlarge": k}, "equal_t")]
    if args.picture_only:
        models = [build_model(train, variance=args.variance, reference=n, reference_params=p,
                              progress=False)[0] for n, p, m in runs[:2]]
        picture(models, test, ROOT / "docs" / "reference-shapes.png")
        return
    for name, params, mode in runs:
        count = mean_t if mode == "equal_t" else None
        start = time.perf_counter()
        model, _ = build_model(train, variance=args.variance, count=count, reference=name,
                               reference_params=params, sub_variance=args.variance, progress=False)
        built = time.perf_counter() - start
        if name == "mean":
            mean_t = model.t_combined
        if mode is None and len(models) < 2:
            models.append(model)
        result = reconstruct(model, test, progress=False)
        rows.append({"reference": name, "params": params or {}, "selection":
                     f"{args.variance:.0%} variance" if count is None else f"t = {count} (mean's t)",
                     "n_pixels": model.reference.n_pixels, "eye_mouth_pixel_share": round(region_share(model), 3),
                     "t_combined": model.t_combined, "face_psnr_db": result["psnr_db"],
                     "mouth_psnr_db": result["mouth_psnr_db"], "eyes_psnr_db": result["eyes_psnr_db"],
                     "build_seconds": round(built, 1)})
        print(json.dumps(rows[-1]), flush=True)
    picture(models, test, ROOT / "docs" / "reference-shapes.png")
    print(json.dumps({"benchmark": "reference", "train_clips": args.train, "test_clips": args.test,
                      "test_frames": result["frames"], "results": rows}))


if __name__ == "__main__":
    main()
