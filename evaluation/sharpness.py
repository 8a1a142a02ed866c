"""Mouth sharpness: the gradient inside the open mouth, of a rebuild against its original.

A rebuild that blurs the mouth (a whole-face model's mean teeth) has a ratio below 1;
``eval reconstruct``, ``eval codec`` and ``eval segments`` report it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from facecast.model.combined import Model
from facecast.model.segments import openness
from facecast.plugins.segments import INNER_LIP, segment_models


@dataclass
class Sharpness:
    """Gradient magnitude summed inside the open mouth, of each rebuild and of the original
    frames it was measured on (per rebuild, so that measuring one frame at several rates
    counts the original once per rate, as the rebuilds are)."""

    rebuilt: dict[str, float] = field(default_factory=dict)
    original: dict[str, float] = field(default_factory=dict)
    frames: int = 0

    def ratio(self, name: str) -> float:
        base = self.original.get(name, 0.0)
        return self.rebuilt.get(name, 0.0) / base if base else float("nan")


def gradient_magnitude(image: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(gx * gx + gy * gy)


def default_mouth():
    """The mouth segment of the ``mam`` plugin at its defaults: its openness rule."""
    plugin = segment_models.get("mam")
    return next(s for s in plugin.segments(68, **plugin.defaults) if s.name == "mouth")


def mouth_is_open(model: Model, landmarks: np.ndarray) -> bool:
    """Whether the mouth is open, by the model's own mouth segment or else the mam plugin's."""
    for s in model.segments:
        if s.name == "mouth":
            return openness(s, landmarks) > s.threshold
    mouth = default_mouth()          # a model without a mouth segment: the mam plugin's rule
    return openness(mouth, landmarks) > mouth.threshold


def inner_mouth_mask(landmarks: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    mask = np.zeros(size, dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(landmarks[list(INNER_LIP)] * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    return mask.astype(bool)


def add_sharpness(sharp: Sharpness, model: Model, image, lm, rebuilt: dict) -> None:
    """Count one frame's mouth gradients (original and each rebuild) if its mouth is open."""
    if mouth_is_open(model, lm):
        mask = inner_mouth_mask(lm, image.shape[:2])
        original = float(gradient_magnitude(image)[mask].sum())
        for name, out in rebuilt.items():
            sharp.rebuilt[name] = sharp.rebuilt.get(name, 0.0) + float(gradient_magnitude(out)[mask].sum())
            sharp.original[name] = sharp.original.get(name, 0.0) + original
        sharp.frames += 1
