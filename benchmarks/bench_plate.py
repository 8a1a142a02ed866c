"""The background plate: whole-frame PSNR with the plate, against today's grey, and the feather.

A codec model is made from a full model with and without a plate (``save_compact(...,
plate_corpus=...)``: the training frame nearest the mean shape). On held-out clips (not in
the model's ``clips``), each clip's parameters (landmarks -> ``project``, with the codec
model) are coded two-pass at ``--kbps`` and decoded, and every decoded frame is drawn:

* ``whole_frame_psnr_plate_db``: the face composited into the plate (model/plate.py), all
  pixels of the frame against the original video frame;
* ``whole_frame_psnr_grey_db``: today's receiver, the face on grey (128), all pixels;
* ``whole_frame_psnr_plate_alone_db``: the plate with no face drawn (what the plate alone
  explains: the talker's head and shoulders sit elsewhere in other recordings);
* ``whole_frame_psnr_own_first_frame_plate_db``: for comparison, the face composited into
  each clip's own first frame (a plate from the same recording, which a model file made
  once cannot carry);
* ``model_frame_choice``: the whole-frame PSNR with the plate ``choose_frame(..., "model")``
  picks (the most neutral expression wherever the head was) instead of the default;
* ``face_psnr_db``: the face alone, as ``facecast eval codec`` reports it (the face drawn
  onto the original frame, the frame's own landmarks' hull shrunk by 3 px);
* ``feathers``: per feather width (reference pixels), the whole-frame PSNR, the PSNR of a
  seam band (pixels within ``--band`` px of the drawn face's edge, both sides), and the
  seam's false edges: the output's mean luma gradient (Sobel magnitude) on the drawn face's
  edge (+-1 px) where the original frame is smooth (gradient < SMOOTH), beside the
  original's on the same pixels (``original_gradient_on_smooth_seam``): a visible seam is an
  edge the original does not have. Every measure against the original favours a hard edge
  (the original has no seam to hide), so the default ``plate.FEATHER_PX`` is the smallest
  width whose false edges come within 10 % of the widest's (what is left is the plate's
  content, not the seam), for what it costs in whole-frame PSNR.

It also reports the plate's PNG bytes and the codec model's size with and without it (a
receiver accepts at most 4 MB: MAX_MODEL_BYTES is larger, the issue's budget is 4 MB).

    python benchmarks/bench_plate.py [--model out/bench/scale/build-100x1-memory.fcm] \\
        [--clips 3] [--kbps 2] [--feathers 0 1 2 4 6 8]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from _common import CORPUS, ROOT, need_corpus
from facecast.corpus.reader import held_out_corpus, open_corpus
from facecast.evaluation.codec import code_and_decode
from facecast.codec.ratecontrol import plan_two_pass
from facecast.model.clips import clip_params
from facecast.model.combined import render
from facecast.model.compact import save_compact
from facecast.model.modelio import load_model
from facecast.model.plate import (FEATHER_PX, AlphaRenderer, blend, choose_frame, feather_alpha,
                                  plate_of, read_corpus_frame)
from facecast.model.regions import ErrorPool, psnr_from_mse


SMOOTH = 40.0       # Sobel luma gradient below which the original frame is smooth (skin, backdrop)


class Sum:
    """Squared error and value count of a set of pixels, pooled over frames."""

    def __init__(self):
        self.sse, self.n = 0.0, 0

    def add(self, a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> None:
        d = a.astype(np.float64) - b.astype(np.float64)
        sq = (d * d).sum(axis=2)
        self.sse += float(sq.sum() if mask is None else sq[mask].sum())
        self.n += 3 * (sq.size if mask is None else int(mask.sum()))

    def psnr(self) -> float:
        return round(psnr_from_mse(self.sse / max(self.n, 1)), 3)


def gradient(image: np.ndarray) -> np.ndarray:
    """Sobel gradient magnitude of the luma, (h, w) float."""
    y = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    return np.hypot(cv2.Sobel(y, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(y, cv2.CV_32F, 0, 1, ksize=3))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--corpus", default=str(CORPUS))
    ap.add_argument("--model", default=str(ROOT / "out" / "bench" / "scale" / "build-100x1-memory.fcm"))
    ap.add_argument("--clips", type=int, default=3)
    ap.add_argument("--kbps", type=float, default=2.0)
    ap.add_argument("--feathers", type=float, nargs="+", default=[0, 0.5, 1, 1.5, 2, 3, 4, 8])
    ap.add_argument("--band", type=int, default=6, help="seam band half-width, image pixels")
    args = ap.parse_args()
    corpus = open_corpus(need_corpus(Path(args.corpus)))
    full = load_model(args.model)

    with tempfile.TemporaryDirectory(prefix="bench-plate-") as folder:
        bare_path, plate_path = Path(folder) / "bare.fcm", Path(folder) / "plate.fcm"
        save_compact(full, bare_path)
        start = time.perf_counter()
        save_compact(full, plate_path, plate_corpus=corpus)
        plate_seconds = time.perf_counter() - start
        bare_bytes, plate_bytes = bare_path.stat().st_size, plate_path.stat().st_size
        model = load_model(plate_path)
    plate = plate_of(model)
    # The other way to choose the frame (plate.choose_frame's "model": the most neutral
    # expression wherever the head was), for comparison.
    other_frame = choose_frame(full, corpus, "model")
    other = read_corpus_frame(corpus, *other_frame)
    png_bytes = len(cv2.imencode(".png", plate.image[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])[1])

    feathers = sorted(set(args.feathers) | {FEATHER_PX})
    alphas = {w: AlphaRenderer(model, feather_alpha(model.reference, w)) for w in feathers}
    edge = AlphaRenderer(model, np.full(model.reference.n_pixels, 255, np.uint8))
    kernel = np.ones((2 * args.band + 1,) * 2, np.uint8)
    plate_sum, grey_sum, face = Sum(), Sum(), ErrorPool()
    alone_sum, own_sum, other_sum = Sum(), Sum(), Sum()
    feather_whole = {w: Sum() for w in feathers}
    feather_band = {w: Sum() for w in feathers}
    # A visible seam is an edge the original does not have: the output's mean gradient on
    # the drawn face's edge (+-1 px) where the original is smooth there (gradient < SMOOTH),
    # against the original frame's on the same pixels.
    seam_grad = {w: [0.0, 0] for w in feathers}
    orig_grad = [0.0, 0]
    frames, bits, seconds, composite_s, render_s = 0, 0, 0.0, [], []
    held = held_out_corpus(model, corpus, args.clips)
    grey = np.full_like(plate.image, 128)
    for item in clip_params(model, held):
        seq = item.sequence
        settings, schedule = plan_two_pass(model, args.kbps, seq)
        data, decoded = code_and_decode(settings, seq, schedule, model)
        bits += 8 * len(data)
        seconds += len(seq.pose) / float(settings.header.rate)
        last = None
        own = item.images[0]           # the clip's own first frame: a plate from the same recording
        for i, frame in enumerate(seq.frames()):
            f = decoded.get(frame.pts, last)
            last = f
            if f is None:
                continue
            image, lm = item.images[i], item.landmarks[i]
            pose = np.asarray(f.pose, np.float64)
            c = np.concatenate([f.c, np.zeros(model.t_combined - len(f.c))])
            t0 = time.perf_counter()
            colour = model.renderer.render(pose, c, plate.image)
            render_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            a = alphas[FEATHER_PX].render(pose, c, np.zeros_like(image))[..., 0]
            blend(plate.image, colour, a)
            composite_s.append(time.perf_counter() - t0)
            inside = edge.render(pose, c, np.zeros_like(image))[..., 0] > 0
            band = (cv2.dilate(inside.astype(np.uint8), kernel) > 0) & \
                ~(cv2.erode(inside.astype(np.uint8), kernel) > 0)
            ring = (cv2.dilate(inside.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0) & \
                ~(cv2.erode(inside.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
            g = gradient(image)
            ring &= g < SMOOTH
            orig_grad[0] += float(g[ring].sum())
            orig_grad[1] += int(ring.sum())
            for w, r in alphas.items():
                out = blend(plate.image, colour, r.render(pose, c, np.zeros_like(image))[..., 0])
                feather_whole[w].add(image, out)
                feather_band[w].add(image, out, band)
                seam_grad[w][0] += float(gradient(out)[ring].sum())
                seam_grad[w][1] += int(ring.sum())
                if w == FEATHER_PX:
                    plate_sum.add(image, out)
            grey_sum.add(image, render(model, pose, c, grey))
            alone_sum.add(image, plate.image)
            a = alphas[FEATHER_PX].render(pose, c, np.zeros_like(image))[..., 0]
            own_sum.add(image, blend(own, model.renderer.render(pose, c, own), a))
            other_sum.add(image, blend(other, model.renderer.render(pose, c, other), a))
            face.add(image, render(model, pose, c, image), lm)
            frames += 1

    print(json.dumps({
        "benchmark": "plate", "model": args.model, "model_clips": len(full.meta["clips"]),
        "held_out_clips": [c.name for c in held.clips], "frames": frames, "kbps_target": args.kbps,
        "kbps": round(bits / seconds / 1000, 3),
        "plate": {"clip": plate.clip, "frame": plate.frame, "width": plate.size[0],
                  "height": plate.size[1], "png_bytes": png_bytes,
                  "seconds_to_make": round(plate_seconds, 1)},
        "codec_model_bytes": bare_bytes, "codec_model_bytes_with_plate": plate_bytes,
        "under_4mb": plate_bytes < 4 * 2**20,
        "whole_frame_psnr_plate_db": plate_sum.psnr(),
        "whole_frame_psnr_grey_db": grey_sum.psnr(),
        "whole_frame_psnr_plate_alone_db": alone_sum.psnr(),
        "whole_frame_psnr_own_first_frame_plate_db": own_sum.psnr(),
        "model_frame_choice": {"clip": other_frame[0], "frame": other_frame[1],
                               "whole_frame_psnr_db": other_sum.psnr()},
        "face_psnr_db": round(face.psnr("face"), 3),
        "feather_px": FEATHER_PX,
        "feathers": [{"feather_px": w, "whole_frame_psnr_db": feather_whole[w].psnr(),
                      "seam_band_psnr_db": feather_band[w].psnr(),
                      "seam_false_edge": round(seam_grad[w][0] / max(seam_grad[w][1], 1), 2)}
                     for w in feathers],
        "original_gradient_on_smooth_seam": round(orig_grad[0] / max(orig_grad[1], 1), 2),
        "seam_band_px": args.band,
        "render_ms_median": round(1000 * float(np.median(render_s)), 2),
        "alpha_and_blend_ms_median": round(1000 * float(np.median(composite_s)), 2),
        "note": "timings on a shared, loaded machine",
    }))


if __name__ == "__main__":
    main()
