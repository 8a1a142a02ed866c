"""Face regions of a frame's landmarks, and PSNR measured over them.

From the frame's own 68 landmarks (iBUG order): the face is the convex hull
shrunk by 3 pixels; the mouth the hull of points 48-59 and each eye the hull of
36-41 / 42-47, grown by 3 pixels. PSNR is over 8-bit RGB, errors pooled as MSE
over all frames, then converted. Every measure in facecast uses these regions:
the rate control's pixel weights, the evaluations, the perceptual test.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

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
