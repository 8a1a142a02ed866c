"""The labelling page's predictions: a model of the frames done so far, fitted to the next.

Once ``K_FIRST`` frames are done, a facecast model is built from them alone
(``model.build.build_model`` with ``frames=``, the bootstrap's small model), with its
fitting appearance (``track.appearance.corpus_appearance``: the gray appearance of the
same frames on a reference grown beyond the jaw and brows) and the AAM's constants
(``track.aam.FittingModel``). Each frame the page is about to show is then fitted from
the model's mean shape in the detector's box, as the tracker starts a clip (30 + 20
iterations), and that fit is the prediction; the labeller then only corrects. (A second
start from the most similar done frame's points moved into the box was tried: it never
gave the better fit, in 43 frames of GRID and other talkers, so it went.)

Everything runs in one background thread: the page is answered at once with the best
points to hand (the template, or an older model's fit) and asks again while a better
one is pending. Builds coalesce: the thread rebuilds when frames were done since its
last build, so while a build runs, any number of newly done frames wait for the one
next build; there is never more than one model being built, and no build queue.
Measured on GRID and the other talkers (``benchmarks/bench_label.py``, the shared 2-core
machine at load 11): a build of 5-20 frames with its fitting constants takes 1-3 s (3.2 s
at 20 frames), a prediction is one fit, 7 ms, after its frame is decoded (tens of ms,
once per frame); from a frame done to the next one's prediction, 1.6 s (median).

Why ``K_FIRST`` = 5: a model of n frames has at most n - 1 shape modes; with fewer than
5 the fit has one or two modes and barely beats the template (measured on GRID: 3
frames 0.019 nme, 5 frames 0.017, 8 frames 0.015, template in the box 0.032).

The model's training landmarks go to ``LABELS/work/landmarks/<clip>.npy`` (NaN rows
except the done frames), beside the videos where they are: ``build_model`` reads a
corpus, and this is the smallest one that holds the labelled frames.
"""

from __future__ import annotations

import statistics
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facecast.corpus.reader import Clip, Corpus, iter_video
from facecast.enrol.label_session import Session
from facecast.enrol.label_template import default_box, template_in_box
from facecast.errors import FacecastError
from facecast.files import atomic_write
from facecast.model.build import build_model
from facecast.track.aam import FittingModel, to_gray
from facecast.track.appearance import corpus_appearance
from facecast.track.detect import BOX_OFFSET, BOX_SCALE
from facecast.track.tracker import DETECT_ITERATIONS, quality_of

__all__ = ["K_FIRST", "PREFETCH", "VARIANCE", "Prediction", "Predictor"]

K_FIRST = 5            # frames done before the first model (see the module's docstring)
PREFETCH = 3           # frames after the one on show predicted ahead, in page order
VARIANCE = 0.95        # kept by the labelling model's PCAs (the build's default)
IMAGE_CACHE = 8        # decoded frames kept for fitting
MAX_TIMINGS = 1000     # build and fit times kept for the status


@dataclass(frozen=True)
class Prediction:
    points: np.ndarray       # (68, 2) image pixels
    model_frames: int        # frames the model that made it was built from
    version: int             # which build made it (1, 2, ...)
    quality: float           # in [0, 1]: how much of the face the fit explains
    seconds: float           # wall time of the prediction (decode and fits)


@dataclass(frozen=True)
class _Model:
    fitting: FittingModel
    frames: int              # done frames it was built from
    version: int             # 1 for the first build, and so on
    changes: int             # the session's change count it was built at
    seconds: float


def _log(message: str) -> None:
    try:
        print(f"facecast label: {' '.join(str(message).split())[:300]}", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def box_of(session: Session, i: int) -> tuple[float, float, float, float]:
    """Frame ``i``'s face box: its own, else the nearest-in-time chosen frame's of the same
    clip, else a centred guess."""
    c = session.candidates[i]
    if c.box is not None:
        return c.box
    same = [(abs(o.frame - c.frame), o.box) for o in session.candidates
            if o.clip == c.clip and o.box is not None]
    if same:
        return min(same, key=lambda t: t[0])[1]
    return default_box(*session.size(i))


def template_points(session: Session, i: int) -> np.ndarray:
    """The iBUG template in frame ``i``'s face box: the points before any model."""
    return template_in_box(box_of(session, i))


class Predictor:
    """The background thread that builds models and predicts frames (``start``, ``stop``)."""

    def __init__(self, session: Session, k: int = K_FIRST, prefetch: int = PREFETCH,
                 variance: float = VARIANCE):
        self.session = session
        self.k = int(k)
        self.prefetch = int(prefetch)
        self.variance = float(variance)
        self._cond = threading.Condition()
        self._stopping = False
        self._model: _Model | None = None
        self._built_at = -1               # session.changes of the last build attempt
        self._predictions: dict[int, Prediction] = {}
        self._wanted: int | None = None
        self._images: OrderedDict = OrderedDict()
        self._build_seconds: list[float] = []
        self._fit_seconds: list[float] = []
        self._error: str | None = None
        self._building = False
        self._thread = threading.Thread(target=self._run, name="facecast-label-predictor",
                                        daemon=True)

    # ------------------------------------------------------------------ the page's side

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=30)

    def want(self, i: int) -> None:
        """The page shows frame ``i``: predict it first, then the few after it."""
        with self._cond:
            self._wanted = i
            self._cond.notify_all()

    def changed(self) -> None:
        """Frames were done or undone: a rebuild is due."""
        with self._cond:
            self._cond.notify_all()

    def prediction(self, i: int) -> Prediction | None:
        with self._cond:
            return self._predictions.get(i)

    def pending(self, i: int) -> bool:
        """A (newer) prediction of frame ``i`` is on its way."""
        with self._cond:
            if self._building or self._due_build():
                return True
            if self._model is None:
                return False
            have = self._predictions.get(i)
            return have is None or have.version != self._model.version

    def status(self) -> dict:
        with self._cond:
            return {"k": self.k, "model_frames": None if self._model is None else self._model.frames,
                    "building": self._building or self._due_build(), "error": self._error,
                    "builds": len(self._build_seconds),
                    "build_seconds": round(self._build_seconds[-1], 3) if self._build_seconds else None,
                    "fit_seconds": round(statistics.median(self._fit_seconds), 4)
                    if self._fit_seconds else None}

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until nothing is left to build or predict (tests and benchmarks)."""
        end = time.monotonic() + timeout
        with self._cond:
            while self._building or self._due_build() or self._next_target() is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
        return True

    # ------------------------------------------------------------------ the thread

    def _done_count(self) -> int:
        return self.session.counts()["done"]

    def _due_build(self) -> bool:
        return self.session.changes != self._built_at and self._done_count() >= self.k

    def _next_target(self) -> int | None:
        """The next frame to predict: the one on show, then the next PREFETCH in page order."""
        if self._model is None:
            return None
        order = self.session.order
        start = self._wanted if self._wanted is not None else self.session.current
        position = order.index(start) if start in order else 0
        looked = 0
        for k in range(len(order)):
            i = order[(position + k) % len(order)]
            state = self.session.state_of(i).state
            if state != "todo" and k > 0:
                continue
            if state in ("done", "skip"):
                continue
            have = self._predictions.get(i)
            if have is None or have.version != self._model.version:
                return i
            looked += 1
            if looked > self.prefetch:
                break
        return None

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._stopping and not self._due_build() and self._next_target() is None:
                    self._cond.wait(0.5)
                if self._stopping:
                    return
                build = self._due_build()
                target = None if build else self._next_target()
                if build:
                    self._building = True
            try:
                if build:
                    self._build()
                elif target is not None:
                    self._predict(target)
            except FacecastError as exc:
                with self._cond:
                    self._error = str(exc)
                _log(f"prediction: {exc}")
            except Exception as exc:  # noqa: BLE001 - the page keeps working without predictions
                with self._cond:
                    self._error = f"{type(exc).__name__}: {exc}"
                _log(f"prediction failed: {type(exc).__name__}: {exc}")
            finally:
                with self._cond:
                    self._building = False
                    self._cond.notify_all()

    def _build(self) -> None:
        changes = self.session.changes
        labels = self.session.done_labels()
        with self._cond:
            self._built_at = changes
        if len(labels) < self.k:
            with self._cond:
                self._model = None
            return
        t0 = time.perf_counter()
        corpus = self._working_corpus(labels)
        model, _ = build_model(corpus, variance=self.variance, frames=list(labels), progress=False)
        fitting = FittingModel(model, appearance=corpus_appearance(model, corpus))
        seconds = time.perf_counter() - t0
        with self._cond:
            self._model = _Model(fitting, len(labels), len(self._build_seconds) + 1, changes, seconds)
            self._build_seconds = (self._build_seconds + [seconds])[-MAX_TIMINGS:]
            self._error = None

    def _working_corpus(self, labels: dict) -> Corpus:
        """A corpus of the videos with the done frames' landmarks (NaN elsewhere)."""
        root = self.session.folder / "work"
        (root / "landmarks").mkdir(parents=True, exist_ok=True)
        by_clip: dict[str, dict[int, np.ndarray]] = {}
        for (clip, frame), points in labels.items():
            by_clip.setdefault(clip, {})[frame] = points
        clips = []
        for video in self.session.videos:
            if video.clip not in by_clip:
                continue
            rows = np.full((self.session.facts[video.clip]["frames"], 68, 2), np.nan, np.float32)
            for frame, points in by_clip[video.clip].items():
                rows[frame] = points
            path = root / "landmarks" / f"{video.clip}.npy"
            with atomic_write(path) as f:
                np.save(f, rows)
            clips.append(Clip(video.clip, Path(video.path), path, None))
        return Corpus(root, tuple(clips))

    def _image(self, clip: str, frame: int) -> np.ndarray:
        key = (clip, frame)
        if key in self._images:
            self._images.move_to_end(key)
            return self._images[key]
        video = next(v for v in self.session.videos if v.clip == clip)
        gray = None
        for index, rgb in enumerate(iter_video(video.path)):
            if index == frame:
                gray = to_gray(rgb)
                break
        if gray is None:
            raise FacecastError(f"{video.path}: has no frame {frame}")
        self._images[key] = gray
        while len(self._images) > IMAGE_CACHE:
            self._images.popitem(last=False)
        return gray

    def _predict(self, i: int) -> None:
        model = self._model
        t0 = time.perf_counter()
        c = self.session.candidates[i]
        gray = self._image(c.clip, c.frame)
        fm = model.fitting
        start = fm.shape_from_box(box_of(self.session, i), BOX_OFFSET, BOX_SCALE)
        fit = fm.fit(gray, start, DETECT_ITERATIONS)
        quality = quality_of(fit, fm.reference_residual)
        seconds = time.perf_counter() - t0
        with self._cond:
            self._predictions[i] = Prediction(np.asarray(fit.landmarks, np.float64), model.frames,
                                              model.version, float(quality), seconds)
            self._fit_seconds = (self._fit_seconds + [seconds])[-MAX_TIMINGS:]
