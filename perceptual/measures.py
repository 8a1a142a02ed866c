"""Objective distances between a movie and its original, over the face.

Three measures, each pooled over every frame of a clip and reported as a
*distance* (0 for identical movies, growing as they part), so that one rule finds
the matching degradation level for all of them:

* ``psnr``: mean squared error of 8-bit RGB over the face mask (the hull of the 68
  landmarks shrunk by 3 px, ``facecast.model.regions.region_masks``); reported as PSNR.
* ``ssim``: 1 - SSIM (Wang, Bovik, Sheikh and Simoncelli 2004: Gaussian window
  sigma 1.5, K1 0.01, K2 0.03, on luma), its map averaged over the face mask.
* ``mouth_psnr``: a weighted MSE in which the mouth region (hull of points 48-59,
  grown by 3 px) carries half of the weight and the rest of the face the other
  half, whatever their areas; reported as PSNR. The mouth is about a tenth of the
  face, so this weights a mouth pixel about nine times a cheek pixel: the paper's
  "the mouth is the region that conveys most of the perceptually important
  information during speech" (section 5.2).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from facecast.model.regions import psnr_from_mse

MEASURES = ("psnr", "ssim", "mouth_psnr")
LABELS = {"psnr": "PSNR (face)", "ssim": "SSIM (face)", "mouth_psnr": "mouth-weighted PSNR"}

_C1 = (0.01 * 255) ** 2
_C2 = (0.03 * 255) ** 2
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The SSIM map of two RGB uint8 images (on luma), Gaussian window sigma 1.5."""
    x = a.astype(np.float32) @ _LUMA
    y = b.astype(np.float32) @ _LUMA

    def blur(z):
        return cv2.GaussianBlur(z, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    return ((2 * mx * my + _C1) * (2 * sxy + _C2)) / ((mx * mx + my * my + _C1) * (sxx + syy + _C2))


@dataclass(frozen=True)
class Masks:
    """Per-frame masks of one clip view: the face (n, h, w) and the mouth-weight map."""

    face: np.ndarray          # bool (n, h, w)
    weights: np.ndarray       # float32 (n, h, w): half the weight on the mouth, half elsewhere

    @classmethod
    def of(cls, face: np.ndarray, mouth: np.ndarray) -> "Masks":
        face = face.astype(bool)
        mouth = mouth.astype(bool) & face
        rest = face & ~mouth
        w = np.zeros(face.shape, dtype=np.float32)
        for i in range(len(face)):
            nm, nr = mouth[i].sum(), rest[i].sum()
            if nm and nr:
                w[i][mouth[i]] = 0.5 / nm
                w[i][rest[i]] = 0.5 / nr
            elif face[i].any():
                w[i][face[i]] = 1.0 / face[i].sum()
        return cls(face, w)


def distances(original: np.ndarray, movie: np.ndarray, masks: Masks) -> dict[str, float]:
    """The three distances of ``movie`` from ``original`` (both (n, h, w, 3) uint8).

    Returns MSE for ``psnr``, 1 - SSIM for ``ssim`` and the weighted MSE for
    ``mouth_psnr``: all 0 for identical movies and growing with the difference.
    """
    if original.shape != movie.shape:
        raise ValueError(f"movie {movie.shape} and original {original.shape} differ in shape")
    sse = count = 0.0
    ssim_sum = 0.0
    wsse = 0.0
    for i in range(len(original)):
        face = masks.face[i]
        if not face.any():
            continue
        diff = original[i].astype(np.float32) - movie[i].astype(np.float32)
        sq = (diff * diff).mean(axis=2)
        sse += float(sq[face].sum())
        count += float(face.sum())
        ssim_sum += float(ssim_map(original[i], movie[i])[face].sum())
        wsse += float((sq * masks.weights[i]).sum())
    frames = int(sum(bool(m.any()) for m in masks.face))
    return {"psnr": sse / max(count, 1.0),
            "ssim": 1.0 - ssim_sum / max(count, 1.0),
            "mouth_psnr": wsse / max(frames, 1)}


def as_score(measure: str, distance: float) -> float:
    """The distance shown the usual way: PSNR in dB, SSIM in [0, 1]."""
    if measure == "ssim":
        return 1.0 - distance
    return psnr_from_mse(distance)
