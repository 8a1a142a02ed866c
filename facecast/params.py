"""Per-frame parameters, as every stage passes them, and their files.

``FrameParams`` is one frame (pts, pose, c, segment weights); ``Sequence`` a clip of
them at one frame rate, the time base declared once. The tracker and the synthesis
make them, the encoder codes them, the decoder returns them, the player interpolates
and renders them.

A parameter file is an ``.npz`` (NumPy's zip of ``.npy`` arrays, readable without
facecast and without pickle) holding, for n frames:

``pose``     (n, 4) float  similarity pose [a, b, tx, ty]: image = [[a, -b], [b, a]] @ shape + t
``c``        (n, t) float  combined model parameters
``fps``      (2,) int      frame rate as [numerator, denominator]
``pts``      (n,) int      frame numbers at that rate, strictly increasing (optional; default 0..n-1)
``quality``  (n,) float    fit quality in [0, 1], higher is better (optional; the tracker writes it)
``landmarks``(n, 68, 2) float  image-space landmarks of the fit (optional; the tracker writes it)
``model_id`` () str        the id of the model the parameters are for (32 hex digits; every facecast
                           writer records it, and the encoder refuses a file for another model)

Readers ignore arrays they do not know, so writers may add more.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
import re
from pathlib import Path

import numpy as np

from facecast.errors import FacecastError


N_POSE = 4      # a pose is the similarity (a, b, tx, ty)


@dataclass(frozen=True, eq=False)
class FrameParams:
    """One frame's parameters: pts in frame periods, pose (a, b, tx, ty), c (n_c,).

    ``segments`` holds, for each segment of a multi-segment model in model order,
    that segment's weights (a 1-D array) if the segment is open in this frame, or
    None if it is closed (the whole-face model then renders it). Empty for a stream
    without segments; an encoder treats missing trailing entries as closed.
    """

    pts: int
    pose: np.ndarray
    c: np.ndarray
    segments: tuple = ()

    @property
    def vector(self) -> np.ndarray:
        """pose then c, one flat vector: what interpolation works on."""
        return np.concatenate([self.pose, self.c])

    @classmethod
    def of_vector(cls, pts: int, vector: np.ndarray, segments: tuple = ()) -> "FrameParams":
        """The inverse of ``vector``."""
        return cls(pts, vector[:N_POSE], vector[N_POSE:], segments)


@dataclass(frozen=True, eq=False)
class Sequence:
    """Parameters of one clip: pose (n, 4) and c (n, t), at ``pts`` (default 0..n-1) in
    periods of ``rate`` frames per second.

    ``duration`` is the clip's length in frame periods (default: to its last pts),
    which the rate is measured over. ``segments``, for a multi-segment model, holds
    per frame a tuple with each segment's weights, or None where it is closed.
    """

    pose: np.ndarray
    c: np.ndarray
    pts: np.ndarray | None = None
    duration: int | None = None
    segments: list | None = None
    rate: Fraction = Fraction(25)      # the time base: pts and duration count 1/rate s

    def frames(self) -> list[FrameParams]:
        pts = range(len(self.pose)) if self.pts is None else [int(p) for p in self.pts]
        segs = self.segments
        return [FrameParams(p, self.pose[i], self.c[i], () if segs is None else tuple(segs[i]))
                for i, p in enumerate(pts)]

    @property
    def n_periods(self) -> int:
        if self.duration is not None:
            return self.duration
        return len(self.pose) if self.pts is None else int(self.pts[-1]) + 1


class ParamFileError(FacecastError, ValueError):
    """A parameter file cannot be used. The message names the file."""


@dataclass(frozen=True)
class ParamFile:
    """What a parameter file holds: the clip's parameters, and the tracker's diagnostics."""

    sequence: Sequence
    quality: np.ndarray | None = None
    landmarks: np.ndarray | None = None
    model_id: str | None = None       # the model they are for (None: a file that does not say)


def write_params(path, seq: Sequence, quality: np.ndarray | None = None,
                 landmarks: np.ndarray | None = None, model_id: str | None = None) -> None:
    """Write ``seq`` (pose, c, pts at its rate) as a parameter file for model ``model_id``."""
    fps = Fraction(seq.rate)
    pts = np.arange(len(seq.pose)) if seq.pts is None else seq.pts
    arrays = dict(pose=np.asarray(seq.pose, np.float64), c=np.asarray(seq.c, np.float64),
                  fps=np.array([fps.numerator, fps.denominator], np.int64),
                  pts=np.asarray(pts, np.int64))
    if quality is not None:
        arrays["quality"] = np.asarray(quality, np.float64)
    if landmarks is not None:
        arrays["landmarks"] = np.asarray(landmarks, np.float64)
    if model_id:                        # a model never saved has no id to record
        arrays["model_id"] = np.array(str(model_id))
    # np.savez appends ".npz" to names without it; write to an open file so the name is kept.
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def load_params(path) -> ParamFile:
    """Every array of a parameter file, checked; the error names the file and the array."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ParamFileError(f"{path}: not a readable parameter file (.npz): {exc}") from None
    for name in ("pose", "c", "fps"):
        if name not in arrays:
            raise ParamFileError(f"{path}: no array {name!r} (needs pose, c, fps; pts optional)")
    pose, c, fps = arrays["pose"], arrays["c"], arrays["fps"]
    if pose.ndim != 2 or pose.shape[1] != 4 or pose.dtype.kind != "f":
        raise ParamFileError(f"{path}: pose must be (n, 4) float, is {pose.shape} {pose.dtype}")
    if c.ndim != 2 or len(c) != len(pose) or c.dtype.kind != "f":
        raise ParamFileError(f"{path}: c must be (n, t) float with n = {len(pose)}, is {c.shape} {c.dtype}")
    if len(pose) == 0:
        raise ParamFileError(f"{path}: no frames")
    if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(c))):
        raise ParamFileError(f"{path}: pose or c holds NaN or infinity")
    try:
        if fps.size == 2 and fps.dtype.kind in "iu":
            rate = Fraction(int(fps.ravel()[0]), int(fps.ravel()[1]))
        elif fps.size == 1:
            rate = Fraction(float(fps.ravel()[0])).limit_denominator(1001)
        else:
            raise ValueError("expected a number or [num, den]")
        if not 0 < rate <= 1000:
            raise ValueError(f"{float(rate)} is outside (0, 1000]")
    except (ValueError, ZeroDivisionError, OverflowError) as exc:
        raise ParamFileError(f"{path}: fps: {exc}") from None
    n = len(pose)
    pts = arrays.get("pts")
    if pts is None:
        pts = np.arange(n)
    elif pts.shape != (n,) or pts.dtype.kind not in "iu" or (len(pts) and pts.min() < 0) \
            or np.any(np.diff(pts) <= 0):
        raise ParamFileError(f"{path}: pts must be ({n},) whole numbers >= 0, strictly increasing")
    quality = arrays.get("quality")
    if quality is not None and (quality.shape != (n,) or quality.dtype.kind != "f"):
        raise ParamFileError(f"{path}: quality must be ({n},) float, is {quality.shape} {quality.dtype}")
    landmarks = arrays.get("landmarks")
    if landmarks is not None and (landmarks.ndim != 3 or landmarks.shape[0] != n
                                  or landmarks.shape[2] != 2 or landmarks.dtype.kind != "f"):
        raise ParamFileError(f"{path}: landmarks must be ({n}, points, 2) float, is "
                             f"{landmarks.shape} {landmarks.dtype}")
    model_id = arrays.get("model_id")
    if model_id is not None:
        if model_id.shape != () or model_id.dtype.kind != "U" or \
                not re.fullmatch(r"[0-9a-f]{32}", str(model_id)):
            raise ParamFileError(f"{path}: model_id must be 32 hex digits, is {model_id!r}"[:200])
        model_id = str(model_id)
    seq = Sequence(pose.astype(np.float64), c.astype(np.float64), pts.astype(np.int64), rate=rate)
    return ParamFile(seq, None if quality is None else quality.astype(np.float64),
                     None if landmarks is None else landmarks.astype(np.float64), model_id)


def check_params_fit(path, params: ParamFile, model) -> Sequence:
    """The parameters of ``params`` if they are for ``model``: a file recording another
    model's id, or holding more or fewer c than the model has, is an error naming both."""
    if params.model_id is not None and params.model_id != model.model_id:
        raise ParamFileError(f"{path}: parameters for model {params.model_id}, not for "
                             f"{model.model_id}; track or synthesise again with this model")
    t = params.sequence.c.shape[1]
    if t != model.t_combined:
        raise ParamFileError(f"{path}: {t} components per frame, the model has {model.t_combined}: "
                             "the file is for another model")
    return params.sequence
