"""Objective measures of a model on a corpus: reconstruction PSNR by face region.

Regions follow the issue's definition, from the frame's own 68 corpus landmarks:
the face is the convex hull shrunk by 3 pixels; the mouth the hull of points
48-59 and each eye the hull of 36-41 / 42-47, grown by 3 pixels. PSNR is over
8-bit RGB, errors pooled as MSE over all frames, then converted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from facecast.model.combined import Model, project, render
from facecast.corpus.reader import Corpus, FrameReport, iter_labelled_frames
from facecast.errors import CorpusError

MOUTH = list(range(48, 60))
RIGHT_EYE = list(range(36, 42))
LEFT_EYE = list(range(42, 48))
MARGIN = 3


def hull_mask(points: np.ndarray, size: tuple[int, int], grow: int = 0) -> np.ndarray:
    """Boolean (h, w) mask of the convex hull of ``points``, grown (or shrunk, if < 0) by |grow| px."""
    mask = np.zeros(size, dtype=np.uint8)
    hull = cv2.convexHull(np.round(points * 16).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1, cv2.LINE_8, 4)
    if grow:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(grow) + 1,) * 2)
        mask = (cv2.dilate if grow > 0 else cv2.erode)(mask, kernel)
    return mask.astype(bool)


def region_masks(landmarks: np.ndarray, size: tuple[int, int]) -> dict[str, np.ndarray]:
    """The face, mouth and eyes masks of one frame."""
    eyes = hull_mask(landmarks[RIGHT_EYE], size, MARGIN) | hull_mask(landmarks[LEFT_EYE], size, MARGIN)
    return {"face": hull_mask(landmarks, size, -MARGIN),
            "mouth": hull_mask(landmarks[MOUTH], size, MARGIN),
            "eyes": eyes}


def finite_or_none(value: float, digits: int) -> float | None:
    """``value`` rounded, or None (JSON null) if it is not finite (e.g. no open mouth)."""
    return round(float(value), digits) if np.isfinite(value) else None


def psnr_from_mse(mse: float) -> float:
    return float("inf") if mse <= 0 else float(10.0 * np.log10(255.0 ** 2 / mse))


@dataclass
class ErrorPool:
    """Squared error and pixel-value count per region, pooled over frames."""

    sse: dict[str, float] = field(default_factory=lambda: {"face": 0.0, "mouth": 0.0, "eyes": 0.0})
    count: dict[str, int] = field(default_factory=lambda: {"face": 0, "mouth": 0, "eyes": 0})

    def add(self, original: np.ndarray, rebuilt: np.ndarray, landmarks: np.ndarray) -> None:
        diff = original.astype(np.float32) - rebuilt.astype(np.float32)
        sq = (diff * diff).sum(axis=2)
        for name, mask in region_masks(landmarks, original.shape[:2]).items():
            self.sse[name] += float(sq[mask].sum())
            self.count[name] += int(mask.sum()) * original.shape[2]

    def psnr(self, region: str) -> float:
        return psnr_from_mse(self.sse[region] / max(self.count[region], 1))


def held_out_corpus(model: Model, corpus: Corpus, limit: int | None = None) -> Corpus:
    """The clips of ``corpus`` the model was not trained on (by name), the first ``limit``.

    The one definition of "held out" that every evaluation uses."""
    trained = set(model.meta.get("clips", []))
    clips = tuple(c for c in corpus.clips if c.name not in trained)[:limit]
    if not clips:
        raise CorpusError(f"{corpus.root}: no held-out clips; the model was trained on all "
                          f"{len(trained)} clips it names")
    return Corpus(corpus.root, clips)


def reconstruct(model: Model, corpus: Corpus, progress: bool = True,
                held_out: bool = False) -> dict:
    """Project every frame of ``corpus`` with its landmarks, render it back, and measure.

    ``held_out`` skips the clips the model was trained on (by name).
    """
    from facecast.model.segments import render_with_segments, segment_weights
    from facecast.evaluation.segments import Sharpness, add_sharpness

    if held_out:
        corpus = held_out_corpus(model, corpus)
    pool, report = ErrorPool(), FrameReport()
    sharp = Sharpness()
    render_seconds, frames = 0.0, 0
    for _clip, _index, image, landmarks in iter_labelled_frames(corpus, report, progress):
        pose, c = project(model, image, landmarks)
        # A multi-segment model is rebuilt as a decoder would: c plus its open segments.
        weights = segment_weights(model, image, landmarks, pose, c) if model.segments else None
        start = time.perf_counter()
        rebuilt = render_with_segments(model, pose, c, weights, image) if model.segments else \
            render(model, pose, c, image)
        render_seconds += time.perf_counter() - start
        pool.add(image, rebuilt, landmarks)
        add_sharpness(sharp, model, image, landmarks, {"rebuilt": rebuilt})
        frames += 1
    if frames == 0:
        raise CorpusError(f"{corpus.root}: no frame with landmarks to evaluate")
    return {
        "frames": frames,
        "clips": len(corpus.clips),
        "frames_skipped": report.frames_skipped,
        "psnr_db": round(pool.psnr("face"), 3),
        "mouth_psnr_db": round(pool.psnr("mouth"), 3),
        "eyes_psnr_db": round(pool.psnr("eyes"), 3),
        # mean gradient inside the open mouth, rebuilt over original (segments_eval)
        "mouth_sharpness_ratio": finite_or_none(sharp.ratio("rebuilt"), 4),
        "mouth_open_frames": sharp.frames,
        "fps": round(frames / render_seconds, 1) if render_seconds else 0.0,
        "t_combined": model.t_combined,
        "model_id": model.model_id,
    }
