"""``facecast track``: one video in, one parameter file out (the encoder's input).

The parameter file is ``facecast.params``' .npz: ``pose`` (n, 4), ``c`` (n, t),
``fps``, ``pts``, ``quality`` (n,) in [0, 1] (below the tracker's threshold, 0.5 by
default, the frame was lost: its landmarks are the failed fit's, or the last good
frame's when no face was found at all) and ``landmarks`` (n, 68, 2).
"""

from __future__ import annotations

from fractions import Fraction
import numpy as np

from facecast.model.combined import Model
from facecast.corpus.reader import Corpus, iter_video, read_landmarks, video_rate
from facecast.model.clips import ClipParams
from facecast.errors import CorpusError
from facecast.params import Sequence, write_params
from facecast.progress import Progress
from facecast.track.aam import FittingModel
from facecast.track.tracker import DEFAULT_THRESHOLD, Tracker, TrackedFrame


def track_frames(model: Model, fitting: FittingModel, frames, threshold: float = DEFAULT_THRESHOLD,
                 start: np.ndarray | None = None, progress: bool = False) -> list[TrackedFrame]:
    """Track an iterable of RGB frames; one TrackedFrame each."""
    tracker = Tracker(model, fitting, threshold=threshold, start=start)
    out = []
    bar = Progress("tracking", enabled=progress)
    for frame in frames:
        out.append(tracker.track(frame))
        bar.update()
    bar.close()
    return out


def write_tracked(path, model: Model, results: list[TrackedFrame], fps: Fraction) -> None:
    """The tracked frames as a parameter file (see the module doc)."""
    if not results:
        raise CorpusError(f"{path}: no frames were tracked")
    pose = np.stack([r.frame.pose for r in results])
    c = np.stack([r.frame.c for r in results])
    quality = np.array([r.quality for r in results])
    landmarks = np.stack([r.landmarks for r in results])
    write_params(path, Sequence(pose, c, rate=fps), quality=quality, landmarks=landmarks,
                 model_id=model.model_id)


def track_video(model: Model, fitting: FittingModel, video, output,
                threshold: float = DEFAULT_THRESHOLD, progress: bool = True,
                start: np.ndarray | None = None) -> dict:
    """Track ``video`` and write ``output``; returns a summary.

    ``start`` (68, 2) replaces the detector on the first frame (landmarks imported
    from another tool); later losses still restart from the detector.
    """
    fps = video_rate(video)
    results = track_frames(model, fitting, iter_video(video), threshold, start=start,
                           progress=progress)
    write_tracked(output, model, results, fps)
    q = np.array([r.quality for r in results])
    seconds = sum(r.seconds for r in results)
    return {"output": str(output), "frames": len(results), "lost_frames": int(sum(r.lost for r in results)),
            "quality_median": round(float(np.median(q)), 4),
            "fps": round(len(results) / seconds, 1) if seconds else 0.0}


def tracked_clip_params(model: Model, corpus: Corpus, fitting, keep_images: bool = True):
    """Like ``clip_params``, but pose and c come from tracking each clip's video from
    scratch; the corpus landmarks only choose the frames scored and
    their face region. Every frame is tracked, so each starts from the one before."""
    for clip in corpus.clips:
        video = list(iter_video(clip))
        truth = read_landmarks(clip)
        tracked = track_frames(model, fitting, video)
        rows = [i for i in range(min(len(tracked), len(truth))) if np.all(np.isfinite(truth[i]))]
        if not rows:
            continue
        seq = Sequence(np.array([tracked[i].frame.pose for i in rows]), np.array([tracked[i].frame.c for i in rows]),
                       np.array(rows), len(truth), rate=video_rate(clip))
        yield ClipParams(clip, [video[i] for i in rows] if keep_images else [],
                         [truth[i] for i in rows], seq)
