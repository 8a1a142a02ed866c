"""Degradation plugins: how the perceptual test spoils the reference movie.

The design paper's equivalence test (section 5.1) shows a synthesised movie beside
the original and lets the viewer degrade the original until the two look equally
bad. It names four ways of degrading; each is a plugin here:

=====================  ==========================================================
name                   what a level does (``size`` = the face's size in pixels,
                       the square root of its hull area; ``fps`` the frame rate)
=====================  ==========================================================
``gaussian_blur``      spatial Gaussian blur, sigma = level * 0.045 * size
                       (4.4 px on GRID's 98 px face at level 1)
``temporal_blur``      Gaussian blur along time, sigma = level^2 * 1 s * fps
                       (25 frames at 25 fps at level 1, 6 frames at 0.5;
                       squared so the slider spends its length where the eye
                       sees a change); level 1 is close to the clip's mean face
``morphological``      grey-level opening then closing by a disc of radius
                       level * 0.045 * size (fractional radii blend the two
                       neighbouring whole ones); removes small bright features
                       (teeth, the glint of the eyes) and small dark ones (the
                       gap between the lips, the pupils)
``temporal_warp``      time stops and jumps: within each 1 s period (25
                       frames at 25 fps) the first ``level`` of the period
                       shows the period's first frame, then the movie jumps
                       back into sync; level 1 is a slide show of one frame a
                       second. The frame at the boundary cross-fades.
=====================  ==========================================================

A plugin maps a clip (n, h, w, 3) uint8 and a level in [0, 1] to a degraded clip
of the same shape: level 0 returns the clip unchanged, and the distance from the
original (PSNR, SSIM, the mouth-weighted PSNR of ``facecast.perceptual.measures``)
grows with the level; ``tests/test_degradations.py`` checks both for every
registered plugin. Level 1 is meant to be worse than any model under test (the
paper: "at one end the reference is worse than, and at the other the reference is
better than the models under test"); the spatial scales follow the face, so the
same level means the same thing at any resolution.

Third-party degradations register through the entry-point group
``facecast.degradations`` (an object or class with ``name``, ``description`` and
``apply``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

from facecast.errors import FacecastError
from facecast.plugins.registry import Registry


class DegradationError(FacecastError, ValueError):
    """A degradation was given a level or a clip it cannot use; the message names which."""


class Degradation(Protocol):
    """What a degradation plugin provides."""

    name: str
    description: str

    def apply(self, frames: np.ndarray, level: float, size: float, fps: float) -> np.ndarray:
        """The clip ``frames`` (n, h, w, 3) uint8 degraded by ``level`` in [0, 1]."""
        ...


def check_clip(frames: np.ndarray, level: float, size: float, fps: float, who: str) -> np.ndarray:
    """Validate the arguments every plugin takes; returns the frames as an array."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise DegradationError(f"degradation {who!r}: frames must be (n, h, w, 3) uint8 with n >= 1, "
                               f"got {frames.shape} {frames.dtype}")
    if not (np.isfinite(level) and 0.0 <= level <= 1.0):
        raise DegradationError(f"degradation {who!r}: level must be in [0, 1], got {level}")
    if not (np.isfinite(size) and size > 0):
        raise DegradationError(f"degradation {who!r}: face size must be positive, got {size}")
    if not (np.isfinite(fps) and fps > 0):
        raise DegradationError(f"degradation {who!r}: fps must be positive, got {fps}")
    return frames


def _to_uint8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class GaussianBlur:
    name: str = "gaussian_blur"
    description: str = "spatial Gaussian blur, sigma up to 0.045 face sizes"
    max_sigma: float = 0.045         # in face sizes

    def apply(self, frames, level, size, fps):
        frames = check_clip(frames, level, size, fps, self.name)
        sigma = level * self.max_sigma * size
        if sigma < 1e-3:
            return frames.copy()
        # A kernel of +-4 sigma: a shorter one would make the blur stop growing.
        k = 2 * int(np.ceil(4 * sigma)) + 1
        return np.stack([cv2.GaussianBlur(f, (k, k), sigma, borderType=cv2.BORDER_REFLECT)
                         for f in frames])


@dataclass(frozen=True)
class TemporalBlur:
    name: str = "temporal_blur"
    description: str = "Gaussian blur along time, sigma level^2 seconds"
    max_seconds: float = 1.0

    def apply(self, frames, level, size, fps):
        frames = check_clip(frames, level, size, fps, self.name)
        sigma = level * level * self.max_seconds * fps
        if sigma < 1e-3:
            return frames.copy()
        # The filter along time as an (n, n) matrix (the filter applied to the identity),
        # then one matrix product: the same operator, far faster than filtering every
        # pixel's time series with a kernel longer than the clip.
        n = len(frames)
        w = gaussian_filter1d(np.eye(n, dtype=np.float64), sigma, axis=0, mode="reflect",
                              truncate=4.0).astype(np.float32)
        out = w @ frames.reshape(n, -1).astype(np.float32)
        return _to_uint8(out.reshape(frames.shape))


def _open_close(frame: np.ndarray, radius: int) -> np.ndarray:
    if radius == 0:
        return frame
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    opened = cv2.morphologyEx(frame, cv2.MORPH_OPEN, disc, borderType=cv2.BORDER_REPLICATE)
    return cv2.morphologyEx(opened, cv2.MORPH_CLOSE, disc, borderType=cv2.BORDER_REPLICATE)


@dataclass(frozen=True)
class Morphological:
    name: str = "morphological"
    description: str = "grey-level opening then closing by a disc, radius up to 0.045 face sizes"
    max_radius: float = 0.045        # in face sizes

    def apply(self, frames, level, size, fps):
        frames = check_clip(frames, level, size, fps, self.name)
        radius = level * self.max_radius * size
        r0 = int(np.floor(radius))
        frac = radius - r0
        low = np.stack([_open_close(f, r0) for f in frames])
        if frac < 1e-6:
            return low.copy() if r0 == 0 else low
        high = np.stack([_open_close(f, r0 + 1) for f in frames])
        # Blending the two whole radii keeps the level continuous (a disc has whole radii).
        return _to_uint8((1.0 - frac) * low.astype(np.float32) + frac * high.astype(np.float32))


def warp_weights(n: int, level: float, period: int) -> tuple[np.ndarray, np.ndarray]:
    """(anchor, weight) per output frame: frame t shows ``weight`` of its period's first frame.

    The frozen frames of a level are a subset of those of any higher level, and a
    frozen frame always shows the same source (its period's first frame), so every
    pooled distance from the original can only grow with the level. A warp that
    slowed time down instead would show ever earlier frames, and the distance of a
    talking mouth from its past is not monotone in the delay (it opens and closes
    a few times a second): measured on GRID, such a warp stepped back by 10%.
    """
    t = np.arange(n)
    anchor = t // period * period
    frozen = level * period - (t - anchor)          # > 1: fully frozen, in (0, 1): the boundary
    return anchor, np.clip(frozen, 0.0, 1.0)


@dataclass(frozen=True)
class TemporalWarp:
    name: str = "temporal_warp"
    description: str = "time stops for a share of each 1 s period, then jumps; level 1 is a slide show"
    period_seconds: float = 1.0

    def apply(self, frames, level, size, fps):
        frames = check_clip(frames, level, size, fps, self.name)
        period = max(2, int(round(self.period_seconds * fps)))
        anchor, w = warp_weights(len(frames), level, period)
        out = frames.copy()
        for t in np.flatnonzero(w > 0):
            if w[t] >= 1.0:
                out[t] = frames[anchor[t]]
            else:
                out[t] = _to_uint8((1.0 - w[t]) * frames[t].astype(np.float32)
                                   + w[t] * frames[anchor[t]].astype(np.float32))
        return out


degradations: Registry[Degradation] = Registry("degradation", Degradation, "facecast.degradations")
for _plugin in (GaussianBlur(), TemporalBlur(), Morphological(), TemporalWarp()):
    degradations.register(_plugin)

# The paper's order (section 5.1): 1) Gaussian, 2) temporal blur, 3) morphological, 4) warp.
PAPER_ORDER = ("gaussian_blur", "temporal_blur", "morphological", "temporal_warp")


def degrade(name: str, frames: np.ndarray, level: float, size: float, fps: float = 25.0) -> np.ndarray:
    """Apply the registered degradation ``name``."""
    return degradations.get(name).apply(frames, float(level), float(size), float(fps))
