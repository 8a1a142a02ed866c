"""Which frames the labelling page shows, and in what order.

The labeller places points on a few frames only (the design paper's 50), and a model of
those few must cover the whole recording: a mouth never seen open in the labelled frames
is a mouth the model cannot open. The first N frames of a recording are the worst choice
(one sentence, one head position); evenly spaced frames follow the clock, not the face.
So the frames are ordered by **farthest-point sampling** of what they look like: the
first is the most typical frame, and each next one is the frame least like every frame
already chosen. Whatever N the labeller stops at, the first N frames span the variety
about as well as any N can: the largest distance from any frame to its nearest chosen
one is at most twice the best achievable for that N (Gonzalez, "Clustering to minimize
the maximum intercluster distance", Theoretical Computer Science 38, 1985).

What a frame looks like (``describe``): the face region that OpenCV's Haar detector
finds (``track.detect``), as a 24 x 24 gray thumbnail with its mean and contrast
removed (the model is fitted with brightness projected out, so exposure is not
variety it needs), projected on the first ``DESCRIPTOR_DIMS`` principal components of
all candidates' thumbnails, which keeps the modes that vary most (mouth, eyes, head
turn) and drops the pixel noise that would otherwise make every frame look unique. The
face region, not the whole frame, so that where the head sits in the picture (which the
model's pose absorbs) does not count as variety.

Candidates are every ``step``-th frame of every video, with ``step`` at least
``MIN_STEP`` (neighbouring frames at 25 fps are near copies) and large enough that there
are at most ``max_frames`` candidates. Frames in which the detector finds no face come
last, in time order: they are mostly not faces to label (a corrupt first frame, a head
turned away, an empty shot), and as outliers farthest-point sampling would put them
first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from facecast.corpus.reader import count_frames, iter_video, list_videos
from facecast.errors import CorpusError
from facecast.files import write_bytes
from facecast.progress import Progress, track
from facecast.track.aam import to_gray
from facecast.track.detect import detect_faces

__all__ = [
    "MAX_FRAMES",
    "MIN_STEP",
    "Candidate",
    "Video",
    "choose_candidates",
    "describe",
    "farthest_point_order",
    "find_face",
    "find_videos",
    "frame_jpeg_path",
]

MAX_FRAMES = 400          # candidates at most (default of --frames); the paper labelled 50
MAX_FRAMES_LIMIT = 5000   # what --frames may ask for: the page's state and FPS stay small
MIN_STEP = 3              # frames between candidates at least: neighbours are near copies
THUMBNAIL = 24            # side of the face thumbnail, pixels
DESCRIPTOR_DIMS = 16      # principal components of the thumbnails kept
JPEG_QUALITY = 92         # frames as the page shows them
# The detector looks for faces at least this fraction of the picture's shorter side: a
# talker being enrolled is filmed head and shoulders (GRID's faces are half the height),
# and the search is twice as fast as from the detector's default of 0.15. It looks in the
# picture scaled to DETECT_HEIGHT rows (a fifth of that is 32 pixels, above the cascade's
# 24-pixel window): twice as fast again as at GRID's 288 rows, and a box to 2 pixels is
# enough to start from.
MIN_FACE_FRACTION = 0.2
DETECT_HEIGHT = 160


@dataclass(frozen=True)
class Video:
    """One input video; ``clip`` (its file name's stem) names it in the labels."""

    clip: str
    path: Path


@dataclass(frozen=True)
class Candidate:
    """One frame the page may show: where it is, where its face is, what it looks like."""

    clip: str
    frame: int                                   # 0-based index in its video
    box: tuple[float, float, float, float] | None  # the detector's face (x, y, w, h), own frame
    descriptor: tuple[float, ...]                # DESCRIPTOR_DIMS numbers (zeros without a face)


def find_face(gray: np.ndarray) -> tuple[float, float, float, float] | None:
    """The largest face the detector finds in ``gray`` (x, y, w, h), or None."""
    factor = min(1.0, DETECT_HEIGHT / gray.shape[0])
    small = gray if factor == 1.0 else cv2.resize(
        np.clip(gray, 0, 255).astype(np.uint8),
        (max(1, round(gray.shape[1] * factor)), DETECT_HEIGHT), interpolation=cv2.INTER_AREA)
    boxes = detect_faces(small, MIN_FACE_FRACTION)
    return tuple(round(float(b) / factor, 2) for b in boxes[0]) if boxes else None


def _check_clip_name(name: str, path: Path) -> str:
    # labelled.txt lines are "clip frame", split on white space; pts/<clip>/ is a folder.
    if not name or name.startswith(".") or any(ch.isspace() for ch in name) or "/" in name:
        raise CorpusError(f"{path}: the clip name {name!r} (the file name without its "
                          "extension) must be a plain name without spaces; rename the file")
    return name


def find_videos(paths) -> list[Video]:
    """The videos named on the command line (corpus.reader.list_videos), by clip name."""
    if not paths:
        raise CorpusError("no videos given: name video files or folders of them")
    found = {_check_clip_name(f.stem, f): f for f in list_videos(paths)}
    return [Video(name, p.resolve()) for name, p in sorted(found.items())]


def _face_crop(gray: np.ndarray, box) -> np.ndarray:
    """The square around a detector box that holds the whole face (jaw to brows)."""
    x, y, w, _ = box
    side = 1.3 * w
    cx, cy = x + w / 2, y + w / 2 + 0.1 * w       # the landmarks sit a little below the box centre
    scale = THUMBNAIL / side
    m = np.array([[scale, 0.0, THUMBNAIL / 2 - scale * cx], [0.0, scale, THUMBNAIL / 2 - scale * cy]])
    # Blur to the thumbnail's sampling first (INTER_AREA is unavailable in warpAffine).
    sigma = max(0.5 / scale - 0.5, 0.0) * 0.5
    smooth = cv2.GaussianBlur(gray, (0, 0), sigma) if sigma > 0.3 else gray
    return cv2.warpAffine(smooth, m, (THUMBNAIL, THUMBNAIL), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def describe(gray: np.ndarray, box) -> np.ndarray:
    """The face's thumbnail (THUMBNAIL^2,) with mean 0 and unit contrast."""
    thumb = _face_crop(np.asarray(gray, np.float32), box).ravel().astype(np.float64)
    thumb -= thumb.mean()
    return thumb / max(float(np.linalg.norm(thumb)), 1e-6)


def farthest_point_order(descriptors: np.ndarray) -> list[int]:
    """Every row of ``descriptors`` (n, d) in farthest-point order: first the row nearest
    the mean, then each time the row farthest from all rows taken so far (ties: the
    lowest index). Deterministic."""
    x = np.asarray(descriptors, np.float64)
    n = len(x)
    if n == 0:
        return []
    first = int(np.argmin(((x - x.mean(axis=0)) ** 2).sum(axis=1)))
    order = [first]
    nearest = ((x - x[first]) ** 2).sum(axis=1)
    taken = np.zeros(n, bool)
    taken[first] = True
    for _ in range(n - 1):
        nearest[taken] = -1.0
        pick = int(np.argmax(nearest))
        order.append(pick)
        taken[pick] = True
        nearest = np.minimum(nearest, ((x - x[pick]) ** 2).sum(axis=1))
    return order


def _project(thumbs: np.ndarray, dims: int) -> np.ndarray:
    """The thumbnails on their first ``dims`` principal components (unwhitened)."""
    centred = thumbs - thumbs.mean(axis=0)
    if len(centred) < 2:
        return np.zeros((len(centred), dims))
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    k = min(dims, len(vt))
    out = np.zeros((len(centred), dims))
    out[:, :k] = centred @ vt[:k].T
    return out


def frame_jpeg_path(cache: Path, clip: str, frame: int) -> Path:
    return Path(cache) / clip / f"{int(frame)}.jpg"


def encode_jpeg(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise CorpusError("cannot encode a frame as JPEG")
    return data.tobytes()


def choose_candidates(videos: list[Video], max_frames: int = MAX_FRAMES, cache: Path | None = None,
                      progress: bool = True) -> tuple[list[Candidate], list[int], dict]:
    """(candidates in time order, their page order, per-clip facts {clip: {frames, width,
    height}}). Each candidate's frame is written as a JPEG under ``cache`` if given."""
    if not 1 <= max_frames <= MAX_FRAMES_LIMIT:
        raise CorpusError(f"--frames: {max_frames}, expected 1..{MAX_FRAMES_LIMIT}")
    counts = {}
    for v in track(videos, "counting frames", enabled=progress):
        counts[v.clip] = count_frames(v.path)
    total = sum(counts.values())
    if total == 0:
        raise CorpusError(f"{videos[0].path}: no frames in the videos given")
    step = max(MIN_STEP, math.ceil(total / max_frames))
    wanted = {v.clip: set(range(min(step // 2, counts[v.clip] - 1), counts[v.clip], step))
              for v in videos if counts[v.clip] > 0}
    facts: dict[str, dict] = {}
    found: list[tuple[str, int, tuple | None]] = []
    thumbs: list[np.ndarray] = []
    bar = Progress("choosing frames", total=sum(len(w) for w in wanted.values()), enabled=progress)
    for v in videos:
        want = wanted.get(v.clip, set())
        last = max(want) if want else -1
        for index, rgb in enumerate(iter_video(v.path)):
            if index == 0:
                facts[v.clip] = {"frames": counts[v.clip], "width": int(rgb.shape[1]),
                                 "height": int(rgb.shape[0])}
            if index in want:
                gray = to_gray(rgb)
                box = find_face(gray)
                found.append((v.clip, index, box))
                thumbs.append(describe(gray, box) if box else np.zeros(THUMBNAIL * THUMBNAIL))
                if cache is not None:
                    path = frame_jpeg_path(cache, v.clip, index)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    write_bytes(path, encode_jpeg(rgb))
                bar.update()
            if index >= last:
                break
    bar.close()
    if not found:
        raise CorpusError(f"{videos[0].path}: no frame could be read from the videos given")
    with_face = [i for i, (_, _, box) in enumerate(found) if box is not None]
    descriptors = np.zeros((len(found), DESCRIPTOR_DIMS))
    if with_face:
        descriptors[with_face] = _project(np.asarray([thumbs[i] for i in with_face]), DESCRIPTOR_DIMS)
    candidates = [Candidate(clip, index, box, tuple(round(float(d), 5) for d in descriptors[i]))
                  for i, (clip, index, box) in enumerate(found)]
    order = [with_face[i] for i in farthest_point_order(descriptors[with_face])] if with_face else []
    order += [i for i, (_, _, box) in enumerate(found) if box is None]
    return candidates, order, facts
