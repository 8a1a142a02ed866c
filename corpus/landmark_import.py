"""Landmarks from other tools, into the corpus format: float32 (frames, 68, 2), NaN = no face.

For users who bring their own recording with landmarks made elsewhere:

* iBUG / menpo ``.pts``: one file (one frame) or a folder of them (natural name
  order, one per frame), read as the corpus reads them (no offset applied; iBUG
  files conventionally count pixels from 1, pass ``offset=-1`` to shift).
* OpenFace 2 ``FeatureExtraction`` CSV: columns ``frame`` (from 1), ``face_id``,
  ``success`` and ``x_0..x_67``, ``y_0..y_67`` (2-D landmarks in pixels; headers
  may carry leading spaces). Rows with ``success`` 0 become NaN; with several
  faces the lowest ``face_id`` is kept.

The result goes to ``CORPUS/landmarks/<clip>.npy`` beside ``CORPUS/video/<clip>.*``,
and ``facecast build`` then makes a model of it (or ``bootstrap`` with a list of
the frames to trust).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from facecast.corpus.reader import read_landmarks
from facecast.errors import FacecastError

N_POINTS = 68


class LandmarkImportError(FacecastError, ValueError):
    """A landmark file cannot be imported. The message names the file and the field."""


def import_landmarks(source, frames: int | None = None, offset: float = 0.0) -> np.ndarray:
    """Landmarks of ``source`` (a .pts file, a folder of .pts, an OpenFace .csv) as (n, 68, 2) float32.

    ``frames`` pads the end with NaN rows to that many frames (a video longer than
    its landmark file); fewer frames than the file holds is an error.
    """
    path = Path(source)
    if path.is_dir() or path.suffix.lower() == ".pts":
        if not path.exists():
            raise LandmarkImportError(f"{path}: not found")
        try:
            arr = read_landmarks(path) if path.is_dir() else _single_pts(path)
        except FacecastError as exc:
            raise LandmarkImportError(str(exc)) from None
    elif path.suffix.lower() == ".csv":
        arr = read_openface_csv(path)
    else:
        raise LandmarkImportError(f"{path}: expected a .pts file, a folder of .pts files or an "
                                  f"OpenFace .csv")
    if arr.shape[1] != N_POINTS:
        raise LandmarkImportError(f"{path}: {arr.shape[1]} points per frame, facecast needs "
                                  f"the iBUG {N_POINTS}")
    arr = arr.astype(np.float32) + np.float32(offset)
    if frames is not None:
        if frames < len(arr):
            raise LandmarkImportError(f"{path}: holds {len(arr)} frames, more than --frames {frames}")
        arr = np.concatenate([arr, np.full((frames - len(arr), N_POINTS, 2), np.nan, np.float32)])
    return arr


def _single_pts(path: Path) -> np.ndarray:
    import tempfile

    # The corpus reader reads folders of .pts; give it a folder holding this one file.
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / path.name
        link.symlink_to(path.resolve())
        return read_landmarks(Path(tmp))


def read_openface_csv(path) -> np.ndarray:
    """OpenFace 2 CSV landmarks as (frames, 68, 2) float32 (see module doc)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise LandmarkImportError(f"{path}: cannot read: {exc}") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise LandmarkImportError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    index = {name: i for i, name in enumerate(header)}
    needed = ["frame"] + [f"x_{k}" for k in range(N_POINTS)] + [f"y_{k}" for k in range(N_POINTS)]
    missing = [n for n in needed if n not in index]
    if missing:
        raise LandmarkImportError(f"{path}: no column {missing[0]!r} (an OpenFace FeatureExtraction "
                                  f"CSV has frame, face_id, success, x_0..x_67, y_0..y_67)")
    xs = [index[f"x_{k}"] for k in range(N_POINTS)]
    ys = [index[f"y_{k}"] for k in range(N_POINTS)]
    found: dict[int, tuple[int, np.ndarray]] = {}
    for line_no, row in enumerate(rows[1:], start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise LandmarkImportError(f"{path}:{line_no}: {len(row)} fields, the header has {len(header)}")
        try:
            frame = int(float(row[index["frame"]]))
            face = int(float(row[index["face_id"]])) if "face_id" in index else 0
            ok = float(row[index["success"]]) > 0.5 if "success" in index else True
            pts = np.array([[float(row[i]), float(row[j])] for i, j in zip(xs, ys)])
        except (ValueError, OverflowError) as exc:
            raise LandmarkImportError(f"{path}:{line_no}: not a number: {exc}") from None
        if frame < 1:
            raise LandmarkImportError(f"{path}:{line_no}: frame {frame}; OpenFace counts frames from 1")
        if not ok or not np.all(np.isfinite(pts)):
            pts = np.full((N_POINTS, 2), np.nan)
        if frame not in found or face < found[frame][0]:
            found[frame] = (face, pts)
    if not found:
        raise LandmarkImportError(f"{path}: no frames")
    # OpenFace writes every frame; a frame number far beyond the rows is a broken file
    # (and would otherwise allocate an array for it).
    if max(found) > 4 * len(found) + 1000:
        raise LandmarkImportError(f"{path}: frame numbers run to {max(found)} with only "
                                  f"{len(found)} frames of rows")
    out = np.full((max(found), N_POINTS, 2), np.nan, np.float32)
    for frame, (_face, pts) in found.items():
        out[frame - 1] = pts
    return out


def first_face(source) -> np.ndarray:
    """The first frame with a face (68, 2) of a landmark file: .npy (corpus format), .pts or .csv."""
    path = Path(source)
    if path.suffix.lower() == ".npy":
        try:
            arr = read_landmarks(path)
        except FacecastError as exc:
            raise LandmarkImportError(str(exc)) from None
    else:
        arr = import_landmarks(path)
    ok = np.flatnonzero(np.isfinite(arr).all(axis=(1, 2)))
    if arr.shape[1] != N_POINTS or not len(ok):
        raise LandmarkImportError(f"{path}: no frame with {N_POINTS} finite landmarks")
    return arr[ok[0]].astype(np.float64)


def save_landmarks(path, landmarks: np.ndarray) -> None:
    """Write landmarks as the corpus reads them: a float32 .npy (frames, points, 2)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            np.save(f, np.asarray(landmarks, np.float32))
    except OSError as exc:
        raise LandmarkImportError(f"{path}: cannot write: {exc}") from None
