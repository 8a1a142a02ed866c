"""Where the face is when there is no previous fit: OpenCV's Haar cascade.

The cascade (Viola and Jones, CVPR 2001; the frontal-face model that ships with
opencv in ``cv2.data.haarcascades``) gives a square box; the 68-point mean shape
is placed in it by a fixed relation between that box and the iBUG 68-point
layout: the shape's centroid sits ``BOX_OFFSET`` box widths from the box centre
and its unit-norm mean shape is scaled by ``BOX_SCALE`` box widths. The
constants were measured once on the 50 labelled GRID frames (centre offset
(0.007, 0.127) with spread 0.005, scale 2.50 with spread 0.05); they describe
the cascade and the landmark convention, not one talker, and the fit corrects
what they miss.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from facecast.errors import FacecastError

BOX_OFFSET = (0.007, 0.127)
BOX_SCALE = 2.50
CASCADE = "haarcascade_frontalface_default.xml"
# Detection runs on an image at most this many pixels high (it is only a start).
DETECT_HEIGHT = 360


class DetectorError(FacecastError, RuntimeError):
    """The face detector cannot be loaded."""


@functools.lru_cache(maxsize=None)
def _cascade(name: str = CASCADE) -> cv2.CascadeClassifier:
    path = cv2.data.haarcascades + name
    cascade = cv2.CascadeClassifier(path)
    if cascade.empty():
        raise DetectorError(f"{path}: cannot load the face detector (is opencv complete?)")
    return cascade


def detect_faces(gray: np.ndarray, min_size_fraction: float = 0.15) -> list[tuple[float, float, float, float]]:
    """Face boxes (x, y, w, h) in pixels of ``gray`` (uint8 or float), largest first."""
    image = np.asarray(gray)
    if image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    h, w = image.shape[:2]
    factor = min(1.0, DETECT_HEIGHT / h)
    if factor < 1.0:
        image = cv2.resize(image, (round(w * factor), round(h * factor)), interpolation=cv2.INTER_AREA)
    side = max(20, int(min(image.shape[:2]) * min_size_fraction))
    found = _cascade().detectMultiScale(image, scaleFactor=1.05, minNeighbors=3, minSize=(side, side))
    boxes = [tuple(float(v) / factor for v in box) for box in np.asarray(found).reshape(-1, 4)]
    return sorted(boxes, key=lambda b: -b[2] * b[3])
