"""Named subsets of the corpus's iBUG 68 landmarks that a model can be built on.

A model of a region (``facecast build --points mouth``) keeps the indices of its
points in ``meta["points"]``; wherever a frame's full landmarks meet the model
(projection, fitting, measuring), ``model_landmarks`` takes the model's points
out of them, so corpora and landmark files stay as they are.

Why a mouth model: on GRID the first components of a whole-face c are the
lighting and head placement of each recording, and inside a sentence head motion,
shading and blinks; only the mouth's own variation follows the phones
(benchmarks/speech_notes.md). The paper's talker sat still in one sitting, so its
c was speech; a model of the mouth region restores that for synthesis.

| name  | points (0-based iBUG)          | what it covers                      |
|-------|--------------------------------|-------------------------------------|
| all   | every landmark                 | the whole face (the default)        |
| mouth | 31-35 (nose base), 48-67 (lips) | nose base to lower lip, cheek to cheek |
"""

from __future__ import annotations

import numpy as np

from facecast.errors import ModelError

POINT_SETS: dict[str, tuple[int, ...] | None] = {
    "all": None,
    "mouth": tuple(range(31, 36)) + tuple(range(48, 68)),
}


def point_set(name: str) -> tuple[int, ...] | None:
    """The landmark indices called ``name`` (None: every landmark)."""
    if name not in POINT_SETS:
        raise ModelError(f"--points: unknown point set {name!r}; choose one of "
                         f"{', '.join(POINT_SETS)}")
    return POINT_SETS[name]


def take_points(points: tuple[int, ...] | None, landmarks: np.ndarray, where: str) -> np.ndarray:
    """``landmarks`` (..., P, 2) restricted to ``points`` (all of them when None)."""
    if points is None:
        return landmarks
    if landmarks.shape[-2] <= max(points):
        raise ModelError(f"{where}: {landmarks.shape[-2]} landmarks per frame, but the point set "
                         f"needs index {max(points)} (the iBUG 68-point scheme)")
    return landmarks[..., list(points), :]


def model_points(model) -> tuple[int, ...] | None:
    """The corpus landmark indices a model was built on (None: all of them)."""
    pts = model.meta.get("points")
    return None if pts is None else tuple(int(i) for i in pts)


def model_landmarks(model, landmarks: np.ndarray) -> np.ndarray:
    """A frame's landmarks as the model sees them: its own points out of a full set.

    Landmarks that already have the model's number of points pass unchanged (the
    renderer's output, a tracker's estimate)."""
    lm = np.asarray(landmarks)
    points = model_points(model)
    if points is None or lm.shape[-2] == len(points):
        return lm
    return take_points(points, lm, "landmarks")


def full_scheme(model, landmarks: np.ndarray, n_full: int = 68) -> np.ndarray:
    """The model's landmarks (..., p, 2) placed at their corpus indices in a NaN-filled
    (..., n_full, 2) array, so measures written for the full scheme index them alike."""
    points = model_points(model)
    lm = np.asarray(landmarks, dtype=np.float64)
    if points is None:
        return lm
    out = np.full(lm.shape[:-2] + (max(n_full, max(points) + 1), 2), np.nan)
    out[..., list(points), :] = lm
    return out
