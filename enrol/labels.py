"""A labels folder: hand-placed (or corrected) landmarks of a few frames of a recording.

The folder ``LABELS`` that ``facecast label`` writes and ``facecast enrol --labels`` reads:

* ``LABELS/labelled.txt``: one line ``clip frame`` per labelled frame (0-based frame
  index), the format of ``labelled-50.txt``, so ``facecast bootstrap`` takes it too;
* ``LABELS/pts/<clip>/<frame>.pts``: the frame's 68 iBUG points as a menpo/iBUG ``.pts``
  file. Those files count pixels from 1, as iBUG's own do (the centre of the top-left
  pixel is (1, 1)); :func:`read_labels` returns them in facecast's convention (from 0),
  the convention of ``landmarks/<clip>.npy``.

Every write goes through an exclusive temporary file and a rename, so a labeller's
work is never half-written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facecast.corpus.reader import _read_pts, read_labelled_list
from facecast.errors import CorpusError
from facecast.files import write_text

LIST_NAME = "labelled.txt"
N_POINTS = 68
PTS_OFFSET = 1.0            # iBUG .pts count from 1; facecast's landmarks from 0

_HEADER = "# clip frame_index (0-based): frames labelled by hand (facecast label)\n"


def pts_path(folder, clip: str, frame: int) -> Path:
    return Path(folder) / "pts" / clip / f"{int(frame)}.pts"


def format_pts(points: np.ndarray) -> str:
    """``points`` (68, 2) in facecast's convention as the text of an iBUG .pts file."""
    pts = np.asarray(points, np.float64) + PTS_OFFSET
    body = "".join(f"{x:.3f} {y:.3f}\n" for x, y in pts)
    return f"version: 1\nn_points: {len(pts)}\n{{\n{body}}}\n"


def _check_points(points, what: str) -> np.ndarray:
    pts = np.asarray(points, np.float64)
    if pts.shape != (N_POINTS, 2):
        raise CorpusError(f"{what}: expected {N_POINTS} points (x, y), got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise CorpusError(f"{what}: points must be finite numbers")
    return pts


def read_labels(folder) -> dict[tuple[str, int], np.ndarray]:
    """(clip, frame) -> float32 (68, 2) in facecast's pixel convention, in list order."""
    folder = Path(folder)
    listing = folder / LIST_NAME if folder.is_dir() else folder
    if folder.is_file():
        folder = folder.parent
    if not listing.is_file():
        raise CorpusError(f"{listing}: no labels list (write one with 'facecast label')")
    labels: dict[tuple[str, int], np.ndarray] = {}
    for clip, frame in read_labelled_list(listing):
        path = pts_path(folder, clip, frame)
        if not path.is_file():
            raise CorpusError(f"{listing}: lists {clip} {frame}, but {path} is missing")
        pts = _check_points(_read_pts(path), str(path))
        labels[(clip, frame)] = (pts - PTS_OFFSET).astype(np.float32)
    return labels


def write_labels(folder, labels: dict[tuple[str, int], np.ndarray]) -> None:
    """Write ``labels`` ((clip, frame) -> (68, 2), facecast's convention) as a labels folder.

    The .pts files first, then the list, so a list never names a file not yet there.
    Files of frames no longer labelled are left in place but unlisted.
    """
    folder = Path(folder)
    for (clip, frame), points in labels.items():
        if not clip or "/" in clip or clip.startswith("."):
            raise CorpusError(f"clip name {clip!r}: not a plain file name")
        pts = _check_points(points, f"{clip} frame {frame}")
        path = pts_path(folder, clip, frame)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, format_pts(pts))
    lines = "".join(f"{clip} {int(frame)}\n" for clip, frame in labels)
    folder.mkdir(parents=True, exist_ok=True)
    write_text(folder / LIST_NAME, _HEADER + lines)
