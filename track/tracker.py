"""Tracking a face through video, frame by frame, with a facecast model.

Each frame's fit starts from the previous frame's; the first frame, and any
frame after a loss, starts from the face detector (``detect``). A fit is judged
by how much of the sampled face the model explains (``quality``, in [0, 1]); a
fit below ``threshold`` is a loss: the tracker tries the detector on the same
frame, keeps the better fit, and if that is still poor, reports the frame as
lost and starts the next one from the detector. Nothing from the corpus is
used: only pixels.

The output of a frame is the pose and ``c`` of the facecast model, computed by
the model's own ``project(model, frame, tracked landmarks)`` (the same step the
encoder uses with hand-given landmarks), the landmarks and the quality. The
projection is folded once per model (``FoldedProjection``): the same ``c`` to float32
rounding, at a fifth of the memory traffic per frame.

Live, a frame may have a deadline (``track(frame, deadline=...)``): its fit stops
there, flagged ``cut_short``; and a frame with no time left at all is ``skip``-ped:
it repeats the last frame's parameters under its own pts, flagged ``start="skipped"``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from facecast.model.combined import Model, shape_params
from facecast.model.pointsets import model_landmarks
from facecast.model.warp import sample_frame
from facecast.params import FrameParams
from facecast.track.aam import FittingModel, FitResult, to_gray
from facecast.track.detect import BOX_OFFSET, BOX_SCALE, detect_faces

# A frame whose fit explains less than this is a loss (see ``quality``).
DEFAULT_THRESHOLD = 0.5
# Iterations per level (coarse, fine): from the previous frame, and from a detection.
# From the previous frame the fine level converges in about 4 (early stop) and more
# coarse iterations change nothing: (5, 10) and (1, 4) give the same nme to 5 digits
# on 8 GRID clips (benchmarks/track_notes.md).
TRACK_ITERATIONS = (1, 5)
DETECT_ITERATIONS = (30, 20)


@dataclass(frozen=True)
class TrackedFrame:
    """One frame's result: its parameters, as the encoder takes them (pts = the frame's
    index in the video tracked), and how the fit went. ``frame.pose``/``frame.c``/
    ``landmarks`` are finite even on a lost frame."""

    frame: FrameParams        # pts, pose (a, b, tx, ty), c (t,)
    landmarks: np.ndarray     # (p, 2) image pixels
    quality: float            # in [0, 1], higher is better
    lost: bool                # quality below the tracker's threshold
    start: str                # "previous", "detector", "none" (no face found) or "skipped"
    seconds: float = 0.0      # wall time spent on the frame (fit, projection, detection)
    cpu_seconds: float = 0.0  # the process's CPU time for the same (no wait for a core)
    cut_short: bool = False   # the fit stopped at the frame's deadline before it converged


def quality_of(fit: FitResult, reference_residual: float) -> float:
    """How well a fit explains the image, in [0, 1].

    Two things must hold for a good fit: the model explains most of the patch's
    contrast (a blank wall has none to explain, noise has plenty it cannot), and
    the residual it leaves is of the size the model leaves on its own talker
    (another face leaves more). Both are mapped to [0, 1] and multiplied.
    """
    explained = fit.explained
    ratio = fit.residual / max(reference_residual, 1e-6)
    # ratio ~1 on the talker; 2x the usual residual is a poor fit, 3x a failure.
    residual_term = 1.0 / (1.0 + max(ratio - 1.0, 0.0) ** 2 * 2.0)
    explained_term = float(np.clip((explained - 0.5) / 0.4, 0.0, 1.0))
    return float(np.clip(residual_term * explained_term, 0.0, 1.0))


class FoldedProjection:
    """``project(model, frame, landmarks)`` with the appearance half of equation (2) folded.

    ``c = Q^T [W_s b_s; A^T (g - mean)] = Q_s^T W_s b_s + (A Q_a)^T (g - mean)``, with
    ``Q_s``, ``Q_a`` the shape and appearance rows of the combined modes: one product with
    an (N, t) float32 matrix per frame instead of the (N, t_a) appearance modes (on a GRID
    model 4.5 MB against 24 MB read per frame; the product was 10 ms of a 12 ms frame on a
    loaded machine, memory-bound).
    """

    def __init__(self, model: Model):
        t_s = model.t_shape
        q = np.asarray(model.combined_modes, np.float64)
        self.model = model
        self.shape_rows = (q[:t_s] * model.shape_weight).T                    # (t, t_s)
        self.appearance = (np.asarray(model.appearance_modes, np.float32)
                           @ q[t_s:].astype(np.float32))                     # (N, t)
        self.mean = np.asarray(model.appearance_mean, np.float32)

    def __call__(self, frame: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        model = self.model
        pose, b_s = shape_params(model, landmarks)
        g = sample_frame(model.reference, frame, model_landmarks(model, landmarks)).ravel()
        c = self.shape_rows @ b_s + (self.appearance.T @ (g - self.mean)).astype(np.float64)
        return pose, c


@dataclass
class Tracker:
    """Track one video: call ``track(frame)`` on each RGB frame in order.

    ``threshold`` is the quality below which a frame is a loss. ``start`` may
    give the landmarks of the first frame (e.g. from an imported landmark file);
    by default the detector finds it.
    """

    model: Model
    fitting: FittingModel | None = None
    threshold: float = DEFAULT_THRESHOLD
    iterations: tuple[int, ...] = TRACK_ITERATIONS
    detect_iterations: tuple[int, ...] = DETECT_ITERATIONS
    start: np.ndarray | None = None
    _previous: np.ndarray | None = field(default=None, init=False, repr=False)
    _last_good: TrackedFrame | None = field(default=None, init=False, repr=False)
    _last: TrackedFrame | None = field(default=None, init=False, repr=False)  # what skip repeats
    _count: int = field(default=0, init=False, repr=False)      # frames tracked: the next pts
    _project: FoldedProjection | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if self.fitting is None:
            self.fitting = fitting_model(self.model)
        self._project = folded_projection(self.model)
        if self.start is not None:
            self._previous = np.asarray(self.start, np.float64)

    def reset(self) -> None:
        """Forget the previous fit: the next frame starts from the detector."""
        self._previous = None

    def track(self, frame: np.ndarray, deadline: float | None = None) -> TrackedFrame:
        """Fit ``frame`` (RGB); with ``deadline`` (a ``time.perf_counter()`` value) no
        fit iteration starts after it (the frame is then flagged ``cut_short``)."""
        t0, c0 = time.perf_counter(), time.process_time()
        pts, self._count = self._count, self._count + 1
        gray = to_gray(frame)
        fm = self.fitting
        best, start = None, "none"
        if self._previous is not None:
            best = fm.fit(gray, self._previous, self.iterations, deadline=deadline)
            best_q, start = self._quality(best), "previous"
        if best is None or best_q < self.threshold:
            for box in detect_faces(gray)[:2]:
                shape = fm.shape_from_box(box, BOX_OFFSET, BOX_SCALE)
                fit = fm.fit(gray, shape, self.detect_iterations, deadline=deadline)
                q = self._quality(fit)
                if best is None or q > best_q:
                    best, best_q, start = fit, q, "detector"
                if best_q >= self.threshold:
                    break
        if best is None:
            result = self._nothing(frame, pts, time.perf_counter() - t0, time.process_time() - c0)
            self._previous = None
            self._last = result
            return result
        lost = best_q < self.threshold
        pose, c = self._project(frame, best.landmarks)
        result = TrackedFrame(FrameParams(pts, pose, c), best.landmarks, best_q, lost, start,
                              time.perf_counter() - t0, time.process_time() - c0, best.cut_short)
        self._previous = None if lost else best.landmarks
        if not lost:
            self._last_good = result
        self._last = result
        return result

    def skip(self) -> TrackedFrame:
        """The next frame, not fitted (no time left for it): the last frame's parameters
        under the next pts, ``start="skipped"``; the next fit starts where the last one ended."""
        last = self._last
        if last is None:
            raise ValueError("skip: no frame tracked yet, so there are no parameters to repeat")
        pts, self._count = self._count, self._count + 1
        return TrackedFrame(FrameParams(pts, last.frame.pose, last.frame.c), last.landmarks,
                            last.quality, last.lost, "skipped")

    def track_all(self, frames) -> list[TrackedFrame]:
        """``track`` on every frame of an iterable, in order."""
        return [self.track(frame) for frame in frames]

    def _quality(self, fit: FitResult) -> float:
        return quality_of(fit, self.fitting.reference_residual)

    def _nothing(self, frame: np.ndarray, pts: int, seconds: float, cpu: float) -> TrackedFrame:
        """A lost frame with no face found: the last good fit's values, or the mean face centred."""
        if self._last_good is not None:
            g = self._last_good
            return TrackedFrame(FrameParams(pts, g.frame.pose, g.frame.c), g.landmarks, 0.0, True,
                                "none", seconds, cpu)
        h, w = frame.shape[:2]
        fm = self.fitting
        landmarks = fm.shape_from_box((w / 4, h / 4, w / 2, h / 2), BOX_OFFSET, BOX_SCALE)
        pose, _ = fm.project_shape(landmarks)
        return TrackedFrame(FrameParams(pts, pose, np.zeros(self.model.t_combined)),
                            fm.shape(pose, np.zeros(fm.model.t_shape)), 0.0, True, "none", seconds, cpu)


def fitting_model(model: Model, **options) -> FittingModel:
    """The fitting constants of ``model``, cached on it (a model is immutable)."""
    key = (id(model), tuple(sorted(options.items())))
    if key not in _CACHE or _CACHE[key][0] is not model:
        _CACHE[key] = (model, FittingModel(model, **options))
    return _CACHE[key][1]


def folded_projection(model: Model) -> FoldedProjection:
    """The folded projection of ``model``, made once per model object."""
    key = ("projection", id(model))
    if key not in _CACHE or _CACHE[key][0] is not model:
        _CACHE[key] = (model, FoldedProjection(model))
    return _CACHE[key][1]


# id(model) -> (model, fitting model or projection); the model is kept so its id is not reused.
_CACHE: dict = {}
