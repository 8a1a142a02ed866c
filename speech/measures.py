"""Objective measures of a synthesised trajectory against the recorded one."""

from __future__ import annotations

import numpy as np

MOUTH_POINTS = list(range(48, 68))
OUTER_EYE_CORNERS = (36, 45)


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 0 else 0.0


def dtw_cost(a: np.ndarray, b: np.ndarray) -> float:
    """Dynamic time warping cost between (n, d) and (m, d) trajectories, per step of the path.

    Euclidean frame distances, steps (1,0), (0,1), (1,1); the total is divided by
    n + m so that clips of different lengths compare.
    """
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    n, m = d.shape
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, n + 1):
        row, prev = acc[i], acc[i - 1]
        di = d[i - 1]
        # the diagonal and vertical moves are vectorised; the horizontal one is a running min
        best = np.minimum(prev[1:], prev[:-1]) + di
        for j in range(1, m + 1):
            row[j] = min(best[j - 1], row[j - 1] + di[j - 1])
    return float(acc[n, m] / (n + m))


def mouth_nme(pred: np.ndarray, true: np.ndarray) -> float:
    """Mean mouth-point error over frames, each normalised by the true outer-eye-corner distance."""
    err = np.linalg.norm(pred[:, MOUTH_POINTS] - true[:, MOUTH_POINTS], axis=2).mean(axis=1)
    iod = np.linalg.norm(true[:, OUTER_EYE_CORNERS[0]] - true[:, OUTER_EYE_CORNERS[1]], axis=1)
    return float(np.mean(err / iod))


def lip_opening(landmarks: np.ndarray) -> np.ndarray:
    """(frames,) distance between the inner-lip midpoints (iBUG 62 and 66)."""
    return np.linalg.norm(landmarks[:, 62] - landmarks[:, 66], axis=1)


def mouth_width(landmarks: np.ndarray) -> np.ndarray:
    """(frames,) distance between the mouth corners (iBUG 48 and 54)."""
    return np.linalg.norm(landmarks[:, 48] - landmarks[:, 54], axis=1)
