"""Automatic 68-point landmarks from video alone (``facecast landmarks``).

dlib's HOG face detector finds the face and dlib's 68-point shape predictor places
the iBUG 68 points in it (Kazemi and Sullivan 2014; the predictor as trained by
Davis King on iBUG 300-W). Both come from the optional extra ``facecast[landmarks]``:
the ``dlib-bin`` wheel and the predictor file shipped inside the
``face-recognition-models`` package. Nothing is downloaded at run time; without the
extra, :class:`Detector` raises :class:`LandmarksExtraMissing`, one line naming the
extra and the hand-labelling alternative (``facecast label``).

The corpus :func:`write_landmarks_corpus` writes::

    CORPUS/video/<clip>.<ext>      a symbolic link to the source video (a copy with copy=True)
    CORPUS/landmarks/<clip>.npy    float32 (frames, 68, 2), x, y pixels, iBUG order; NaN rows: no face
    CORPUS/detect/<clip>.npy       float32 (frames,): the detector's score for the face taken; NaN: none
    CORPUS/detect/<clip>.json      where the clip came from (source path, size, mtime, frames, face)

``open_corpus`` reads only ``video/``, ``landmarks/`` and ``align/``, so ``detect/`` is
never taken for a clip. Each file is written whole through an exclusive temporary file
and a rename, in the order landmarks, scores, video, record: a clip shows up in the
corpus only once its landmarks are complete, and its record, written last, says it is
done. A run that is killed leaves whole files only; the next run redoes any clip whose
record is missing or no longer matches its source (size and modification time) and
skips the rest.

Which face: in the first frame (or once the face followed has been unseen for
:data:`LOST_FRAMES` frames of the video, searched or not) the ``face``-th largest
detection (1, the default, is the largest); after that, the detection overlapping the
previous box the most (intersection over union at least :data:`FOLLOW_IOU`), so another
face that grows larger (someone walking closer) does not take over. A frame where the
face followed is not found is NaN even when other faces are in view.

Detection scale: the detector's smallest window is about 80 pixels, so a frame where
the face wanted is not found, or is found in a box narrower than :data:`SMALL_BOX`
(the smallest windows fit a smaller face loosely: at half GRID's size the points'
error grows from 0.016 to 0.11 of the inter-ocular distance), is searched again at
twice the size (faces down to about 40 pixels; GRID's boxes are about 125). A frame
longer than :data:`DETECT_SIDE` pixels on either side is shrunk for detection only,
which bounds the detector's cost per frame whatever size a video declares; the points
are always placed on the full frame. The confidence is the HOG detector's score
(``run(image, upsample, 0)``: 0 at its decision threshold, larger is surer; GRID's
faces score about 2).

References
----------
V. Kazemi and J. Sullivan, "One millisecond face alignment with an ensemble of
regression trees", CVPR 2014. D. E. King, "Dlib-ml: a machine learning toolkit",
JMLR 10, 2009. C. Sagonas et al., "300 Faces in-the-wild challenge", ICCV-W 2013.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
import numbers
import os
import shutil
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from facecast.corpus.reader import VIDEO_SUFFIXES, count_frames, iter_video, list_videos

from facecast.errors import CorpusError, FacecastError
from facecast.files import atomic_write, temp_name, write_text
from facecast.progress import Progress

__all__ = [
    "VIDEO_SUFFIXES",
    "Detector",
    "LandmarksExtraMissing",
    "detect_clip",
    "read_confidence",
    "write_landmarks_corpus",
]

N_POINTS = 68
DETECT_SIDE = 640         # longest side of the image the detector searches (pixels)
UPSAMPLE_RETRY = 1        # pyramid doublings tried when the face wanted is not found at 1x
SMALL_BOX = 80            # a box narrower than this (detection pixels) is the detector's smallest
                          # window, larger than the face in it: look again at twice the size
FOLLOW_IOU = 0.3          # overlap with the previous box that keeps following one face
LOST_FRAMES = 25          # frames without the followed face before choosing anew by size (1 s at 25 fps)
MAX_FACE_RANK = 100       # --face N: more faces than this in one frame is no use case

PREDICTOR_PACKAGE = "face_recognition_models"
PREDICTOR_FILE = ("models", "shape_predictor_68_face_landmarks.dat")
RECORD_FORMAT = "facecast-detect-1"

# Accepted inside a folder given as input; a file named on its own is taken whatever its name.
_HOW_TO = ('pip install "facecast[landmarks]" (dlib-bin and face-recognition-models), '
           "or place the landmarks by hand with 'facecast label'")


class LandmarksExtraMissing(FacecastError, ImportError):
    """The optional extra ``facecast[landmarks]`` (dlib and its 68-point predictor) is
    not installed, or its predictor file cannot be read."""


# --------------------------------------------------------------------------- dlib


def _import_dlib():
    try:
        return importlib.import_module("dlib")
    except ImportError as exc:
        raise LandmarksExtraMissing(f"automatic landmarks need the optional extra 'landmarks' "
                                    f"(dlib: {exc}): {_HOW_TO}") from None


def predictor_path() -> Path:
    """The 68-point predictor file inside the installed ``face-recognition-models``.

    Found without importing that package (its ``__init__`` needs ``pkg_resources``,
    which recent setuptools no longer ships)."""
    try:
        spec = importlib.util.find_spec(PREDICTOR_PACKAGE)
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise LandmarksExtraMissing(f"automatic landmarks need the optional extra 'landmarks' "
                                    f"(the package face-recognition-models, which holds dlib's "
                                    f"68-point predictor, is not installed): {_HOW_TO}")
    path = Path(next(iter(spec.submodule_search_locations))).joinpath(*PREDICTOR_FILE)
    if not path.is_file():
        raise LandmarksExtraMissing(f"{path}: dlib's 68-point predictor is missing from "
                                    f"face-recognition-models: {_HOW_TO}")
    return path


@lru_cache(maxsize=1)
def _models(path: str):
    """(face detector, shape predictor), loaded once per process: the predictor is
    100 MB and takes about a second to read."""
    dlib = _import_dlib()
    try:
        predictor = dlib.shape_predictor(path)
    except RuntimeError as exc:
        raise LandmarksExtraMissing(f"{path}: cannot read dlib's 68-point predictor ({exc}); "
                                    f"reinstall: {_HOW_TO}") from None
    return dlib.get_frontal_face_detector(), predictor


def detector_version() -> str:
    dlib = _import_dlib()
    return f"dlib {getattr(dlib, '__version__', '?')} HOG frontal face + {PREDICTOR_FILE[-1]}"


# --------------------------------------------------------------------------- one image


def _iou(a, b) -> float:
    """Intersection over union of two boxes (left, top, right, bottom)."""
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _check_face(face) -> int:
    if face is None:
        return 1
    if isinstance(face, bool) or not isinstance(face, numbers.Integral) or not 1 <= face <= MAX_FACE_RANK:
        raise ValueError(f"face: expected None or a whole number in [1, {MAX_FACE_RANK}] "
                         f"(1 = the largest face), got {face!r}")
    return int(face)


class Detector:
    """68 iBUG points of one face per image, following that face from image to image.

    ``face``: which face to take when several are in view, by size (1 or None: the
    largest; 2: the second largest...). Successive calls of :meth:`landmarks` follow
    the face first chosen by its overlap with the previous box (see the module
    docstring); :meth:`reset` forgets it, for images that are not one video's frames.
    """

    def __init__(self, face: int | None = None):
        self.face = _check_face(face)
        self._rectangle = _import_dlib().rectangle
        self._detector, self._predictor = _models(str(predictor_path()))
        self.box: tuple[float, float, float, float] | None = None   # the face followed
        self._missed = 0

    def reset(self) -> None:
        """Forget the face followed: the next image chooses by size again."""
        self.box, self._missed = None, 0

    def _detect(self, small: np.ndarray, scale: float, upsample: int):
        """[(box in full-frame pixels, score)] at one upsampling."""
        rects, scores, _ = self._detector.run(small, upsample, 0.0)
        return [((r.left() / scale, r.top() / scale, (r.right() + 1) / scale, (r.bottom() + 1) / scale),
                 float(s)) for r, s in zip(rects, scores)]

    def _choose(self, found):
        """The detection to take, or None: by overlap when following, else by size rank."""
        if not found:
            return None
        if self.box is not None:
            overlap = [_iou(box, self.box) for box, _ in found]
            best = int(np.argmax(overlap))
            return found[best] if overlap[best] >= FOLLOW_IOU else None
        by_size = sorted(found, key=lambda d: (d[0][2] - d[0][0]) * (d[0][3] - d[0][1]), reverse=True)
        return by_size[self.face - 1] if len(by_size) >= self.face else None

    @staticmethod
    def _refine(chosen, finer):
        """The finer detection of the face ``chosen`` (the one overlapping it most), else ``chosen``."""
        overlap = [_iou(box, chosen[0]) for box, _ in finer]
        if overlap and max(overlap) >= FOLLOW_IOU:
            return finer[int(np.argmax(overlap))]
        return chosen

    def landmarks(self, image_rgb: np.ndarray) -> tuple[np.ndarray, float]:
        """(float32 (68, 2) x, y pixels in iBUG order, detector score); NaN and NaN when
        the face is not found."""
        image = np.asarray(image_rgb)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image_rgb: expected uint8 (h, w, 3), got {image.dtype} {image.shape}")
        image = np.ascontiguousarray(image)
        h, w = image.shape[:2]
        scale = min(1.0, DETECT_SIDE / max(h, w))
        small = image if scale == 1.0 else cv2.resize(
            image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        chosen = self._choose(self._detect(small, scale, 0))
        if chosen is None:
            chosen = self._choose(self._detect(small, scale, UPSAMPLE_RETRY))
        elif (chosen[0][2] - chosen[0][0]) * scale < SMALL_BOX:
            chosen = self._refine(chosen, self._detect(small, scale, UPSAMPLE_RETRY))
        if chosen is None:
            self._missed += 1
            if self._missed > LOST_FRAMES:
                self.reset()
            return np.full((N_POINTS, 2), np.nan, np.float32), math.nan
        box, score = chosen
        self.box, self._missed = box, 0
        # dlib's right and bottom are inclusive: at scale 1 this is the detector's own box.
        left, top, right, bottom = (round(v) for v in box)
        rect = self._rectangle(left, top, right - 1, bottom - 1)
        shape = self._predictor(image, rect)
        points = np.array([(p.x, p.y) for p in shape.parts()], np.float32)
        return points, score


# --------------------------------------------------------------------------- one clip


def _wanted(frames) -> set[int] | None:
    if frames is None:
        return None
    wanted = set()
    for index in frames:
        if isinstance(index, bool) or not isinstance(index, numbers.Integral) or index < 0:
            raise ValueError(f"frames: expected 0-based frame indices, got {index!r}")
        wanted.add(int(index))
    return wanted


def _detect_frames(detector: Detector, video, frames, progress: bool, label: str):
    wanted = _wanted(frames)
    detector.reset()
    total = count_frames(video) if progress else None
    points, scores = [], []
    nan_points = np.full((N_POINTS, 2), np.nan, np.float32)
    last_seen = -1
    with Progress(label, total, enabled=progress) as bar:
        for index, image in enumerate(iter_video(video)):
            if wanted is None or index in wanted:
                if detector.box is not None and index - last_seen > LOST_FRAMES:
                    detector.reset()    # sparse frames: a face unseen for a second is chosen anew
                p, s = detector.landmarks(image)
                if np.isfinite(s):
                    last_seen = index
            else:
                p, s = nan_points, math.nan
            points.append(p)
            scores.append(s)
            bar.update()
    if wanted and max(wanted) >= len(points):
        raise CorpusError(f"{video}: frame {max(wanted)} requested, but the video has "
                          f"{len(points)} frames")
    return np.stack(points).astype(np.float32), np.asarray(scores, np.float32)


def detect_clip(video, frames: Iterable[int] | None = None, face: int | None = None,
                progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(float32 (n, 68, 2) landmarks, float32 (n,) detector scores) of every frame of
    ``video``, NaN where no face was found; with ``frames`` (0-based indices) only those
    frames are searched and the others are NaN. One face is followed through the clip."""
    return _detect_frames(Detector(face), video, frames, progress, f"landmarks {Path(video).name}")


# --------------------------------------------------------------------------- a corpus


def _source_stamp(path: Path) -> dict:
    st = path.stat()
    return {"source": str(path.resolve()), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns}


def _paths(root: Path, source: Path) -> dict[str, Path]:
    clip = source.stem
    return {"video": root / "video" / (clip + source.suffix),
            "landmarks": root / "landmarks" / f"{clip}.npy",
            "confidence": root / "detect" / f"{clip}.npy",
            "record": root / "detect" / f"{clip}.json"}


def _read_record(path: Path) -> dict | None:
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("format") == RECORD_FORMAT else None


def _is_done(paths: dict[str, Path], stamp: dict, face: int, copy: bool) -> dict | None:
    """The clip's record if its outputs exist and were made from this very source."""
    record = _read_record(paths["record"])
    if record is None or any(record.get(k) != v for k, v in stamp.items()):
        return None
    if record.get("face") != face or record.get("copy") != copy:
        return None
    if not paths["video"].exists():
        return None
    try:
        lm = np.load(paths["landmarks"], mmap_mode="r", allow_pickle=False)
        conf = np.load(paths["confidence"], mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError):
        return None
    n = record.get("frames")
    if lm.shape != (n, N_POINTS, 2) or conf.shape != (n,):
        return None
    return record


def _videos_by_clip(folder: Path) -> dict[str, list[Path]]:
    """What ``folder`` (a corpus's video/) holds, by clip name, as open_corpus sees it."""
    held: dict[str, list[Path]] = {}
    for p in folder.iterdir():
        if not p.name.startswith("."):
            held.setdefault(p.stem, []).append(p)
    return held


def _check_other_videos(target: Path, held: dict[str, list[Path]]) -> None:
    """Refuse a clip name that video/ already holds under another suffix: open_corpus
    would see two videos for one clip, and the other file is not ours to delete."""
    for p in held.get(target.stem, []):
        if p.name != target.name:
            raise CorpusError(f"{p}: the corpus already holds a video for clip {target.stem!r}; "
                              f"remove it to take {target.name}")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _place_video(source: Path, target: Path, copy: bool) -> None:
    """Link (or copy) ``source`` to ``target``, replacing what was there in one rename."""
    if _same_file(source, target):
        if not target.is_symlink():
            return      # the source *is* this file (the corpus's own video/ as input): keep it
        if not copy:
            return      # the link is there already
    if copy:
        with atomic_write(target, "wb") as out, open(source, "rb") as src:
            shutil.copyfileobj(src, out, 1 << 20)
        return
    tmp = temp_name(target, ".link")
    os.symlink(source.resolve(), tmp)
    try:
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_write(path, "wb") as f:
        np.save(f, array, allow_pickle=False)


def read_confidence(root, clip: str) -> np.ndarray:
    """float32 (frames,) detector scores of ``clip`` in a corpus written here; NaN: no face."""
    path = Path(root) / "detect" / f"{clip}.npy"
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise CorpusError(f"{path}: cannot read the detector scores: {exc}") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 1 or not np.issubdtype(arr.dtype, np.floating):
        raise CorpusError(f"{path}: expected a 1-D float array of scores")
    return arr.astype(np.float32)


def _clip_summary(record: dict, skipped: bool) -> dict:
    return {"clip": record["clip"], "frames": record["frames"], "detected": record["detected"],
            "median_confidence": record["median_confidence"], "skipped": skipped}


def _write_clip(paths: dict[str, Path], source: Path, copy: bool, points: np.ndarray,
                scores: np.ndarray, record: dict) -> None:
    """A clip's files, each whole, in an order that leaves a usable corpus at every step:
    landmarks and scores, then the video (the clip appears), then the record (done)."""
    steps = ((paths["landmarks"], lambda: _save_npy(paths["landmarks"], points)),
             (paths["confidence"], lambda: _save_npy(paths["confidence"], scores)),
             (paths["video"], lambda: _place_video(source, paths["video"], copy)),
             (paths["record"], lambda: write_text(paths["record"], json.dumps(record, indent=1) + "\n")))
    for path, write in steps:
        try:
            write()
        except OSError as exc:
            raise CorpusError(f"{path}: cannot write: {exc.strerror or exc}") from None


def write_landmarks_corpus(videos, output, copy: bool = False, face: int | None = None,
                           progress: bool = True) -> dict:
    """Write a corpus (module docstring) of ``videos`` (files, or folders of them) to ``output``.

    Clips already done from the same source are skipped, so an interrupted run resumes.
    Returns a summary: output, clips, written, skipped, frames, detected, detection_rate
    and ``per_clip`` (clip, frames, detected, median_confidence, skipped)."""
    sources = list_videos(videos)
    face = _check_face(face)
    root = Path(output)
    if root.exists() and not root.is_dir():
        raise CorpusError(f"{root}: not a folder")
    if (root / "video").is_dir():
        held = _videos_by_clip(root / "video")
        for source in sources:
            _check_other_videos(_paths(root, source)["video"], held)
    # A missing extra stops here, before anything is written; the predictor itself (a
    # second to load) is read only when a clip needs it, so a finished run re-checks fast.
    version = detector_version()
    predictor_path()
    detector: Detector | None = None
    made = [p for p in (root, root / "video", root / "landmarks", root / "detect") if not p.exists()]
    for sub in ("video", "landmarks", "detect"):
        try:
            (root / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CorpusError(f"{root / sub}: cannot make the folder: {exc.strerror or exc}") from None
    clips, faceless = [], []
    for number, source in enumerate(sources, 1):
        paths = _paths(root, source)
        try:
            stamp = _source_stamp(source)
        except OSError as exc:
            raise CorpusError(f"{source}: cannot read: {exc.strerror or exc}") from None
        record = _is_done(paths, stamp, face, copy)
        if record is not None:
            clips.append(_clip_summary(record, skipped=True))
            continue
        detector = detector or Detector(face)
        label = f"landmarks {number}/{len(sources)} {source.stem}"
        points, scores = _detect_frames(detector, source, None, progress, label)
        found = np.isfinite(scores)
        if not found.any():
            # A clip with no face in any frame would be a corpus entry of NaN rows that every
            # later command refuses; it is left out, named, and an error if nothing else is.
            faceless.append((source, len(scores)))
            continue
        record = {"format": RECORD_FORMAT, "clip": source.stem, **stamp, "frames": len(scores),
                  "detected": int(found.sum()), "face": face, "copy": copy,
                  "median_confidence": float(np.median(scores[found])),
                  "detector": version}
        _write_clip(paths, source, copy, points, scores, record)
        clips.append(_clip_summary(record, skipped=False))
    if faceless and not clips:
        _remove_empty_folders(root, made)
        names = ", ".join(f"{source} ({n} frames)" for source, n in faceless)
        raise CorpusError(f"{names}: no face found in any frame; nothing written "
                          "(a frontal face must be in view: see the README's \"Your own talker\")")
    frames = sum(c["frames"] for c in clips)
    detected = sum(c["detected"] for c in clips)
    return {"output": str(root), "clips": len(clips),
            "written": sum(not c["skipped"] for c in clips),
            "skipped": sum(c["skipped"] for c in clips), "frames": frames, "detected": detected,
            "detection_rate": detected / frames if frames else 0.0, "per_clip": clips,
            "no_face": [str(source) for source, _ in faceless]}


def _remove_empty_folders(root: Path, made: list[Path]) -> None:
    """Undo the folders this run made, where they are still empty."""
    for folder in reversed(made):
        try:
            folder.rmdir()
        except OSError:
            pass
