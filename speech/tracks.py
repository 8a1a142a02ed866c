"""Per-frame parameters of corpus clips: the stand-in for tracking.

Every frame with landmarks is projected into the model (``project``: pose and c
from the corpus landmarks, as ``codec_eval.clip_params`` does); frames without
landmarks are filled by linear interpolation between their neighbours and
flagged ``valid = False``, so a trajectory is always defined at every frame.
Projection costs about a second per GRID clip, so results are cached in an
``.npz`` named by the model id (no pickle; arrays ``<clip>.pose``, ``<clip>.c``,
``<clip>.valid``, and ``<clip>.source``: the video and landmark files they came from,
so another corpus's clip of the same name is projected afresh).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facecast.model.combined import Model, project
from facecast.corpus.reader import Clip, Corpus, iter_video, read_landmarks
from facecast.progress import track
from facecast.speech.cache import is_current, read_cache, source_id, write_cache


@dataclass(frozen=True)
class Track:
    """One clip's parameters at every frame (frame k at time k / fps)."""

    pose: np.ndarray     # (n, 4)
    c: np.ndarray        # (n, t)
    valid: np.ndarray    # (n,) bool: the frame had landmarks (else interpolated)


def fill_gaps(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Rows where ``valid`` is false replaced by linear interpolation (edge rows held)."""
    values = np.array(values, dtype=np.float64, copy=True)
    if valid.all() or not valid.any():
        return values
    k = np.arange(len(values))
    for j in range(values.shape[1]):
        values[~valid, j] = np.interp(k[~valid], k[valid], values[valid, j])
    return values


def project_clip(model: Model, clip: Clip) -> Track:
    """Project every frame of ``clip`` with its corpus landmarks."""
    lms = read_landmarks(clip)
    n = len(lms)
    pose = np.zeros((n, 4))
    c = np.zeros((n, model.t_combined))
    valid = np.zeros(n, dtype=bool)
    for k, frame in enumerate(iter_video(clip)):
        if k >= n:
            break
        if np.all(np.isfinite(lms[k])):
            pose[k], c[k] = project(model, frame, lms[k])
            valid[k] = True
    return Track(fill_gaps(pose, valid), fill_gaps(c, valid), valid)


def corpus_tracks(model: Model, corpus: Corpus, cache: str | Path | None = None,
                  progress: bool = True) -> dict[str, Track]:
    """Tracks of every clip of ``corpus``; cached in ``cache`` (a folder) when given."""
    path = None if cache is None else Path(cache) / f"tracks-{model.model_id[:16]}.npz"
    stored = read_cache(path)
    out: dict[str, Track] = {}
    sources = {c.name: source_id(c.video, c.landmarks) for c in corpus.clips}
    todo = [clip for clip in corpus.clips
            if f"{clip.name}.c" not in stored or not is_current(stored, clip.name, sources[clip.name])]
    for clip in track(todo, "projecting clips", enabled=progress and bool(todo)):
        t = project_clip(model, clip)
        stored[f"{clip.name}.pose"], stored[f"{clip.name}.c"] = t.pose, t.c
        stored[f"{clip.name}.valid"] = t.valid
        stored[f"{clip.name}.source"] = np.array(sources[clip.name])
    if todo:
        write_cache(path, stored)
    for clip in corpus.clips:
        out[clip.name] = Track(stored[f"{clip.name}.pose"], stored[f"{clip.name}.c"],
                               stored[f"{clip.name}.valid"].astype(bool))
    return out
