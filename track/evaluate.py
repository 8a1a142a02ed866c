"""``facecast eval track``: track held-out clips from scratch and score against the corpus.

The corpus landmarks are used only to score: nme (mean point-to-point error over
the 68 points divided by the outer-eye-corner distance, points 36 and 45), its
95th percentile, lost frames (nme above 0.05), and the face-region PSNR of
``render(tracked pose, tracked c)`` against the frame beside the same with the
corpus landmarks projected instead (``psnr_landmarks_db``; regions as in
``facecast.model.regions``). fps counts tracking work only (fit, projection,
detection when needed) on one thread, decoding excluded; ``cpu_fps`` the same per
second of the process's CPU time.

Each clip is one job (``track_and_score``), run here or as a Dask task
(``model.engine.in_order``): the results come back in clip order and are pooled as one
process pools them, so the figures are the same (fps and cpu_fps apart: timings).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from facecast.model.combined import Model, project, render
from facecast.corpus.reader import Clip, Corpus, iter_video, read_landmarks
from facecast.errors import CorpusError
from facecast.model.engine import FrameErrors, in_order
from facecast.model.regions import ErrorPool
from facecast.corpus.reader import held_out_corpus
from facecast.progress import track
from facecast.track.aam import FittingModel
from facecast.track.tracker import DEFAULT_THRESHOLD, Tracker

LOST_NME = 0.05
OUTER_EYE_CORNERS = (36, 45)


def nme(tracked: np.ndarray, truth: np.ndarray) -> float:
    """Mean point-to-point error divided by the outer-eye-corner distance."""
    io = float(np.linalg.norm(truth[OUTER_EYE_CORNERS[0]] - truth[OUTER_EYE_CORNERS[1]]))
    return float(np.linalg.norm(tracked - truth, axis=1).mean() / max(io, 1e-9))


def held_out_clips(model: Model, corpus: Corpus, held_out: bool = True,
                   clips: int | None = None) -> Corpus:
    """The clips to evaluate: without the model's training clips, the first ``clips`` of them."""
    if held_out:
        return held_out_corpus(model, corpus, clips)
    return Corpus(corpus.root, tuple(corpus.clips[:clips]))


@dataclass(frozen=True)
class ScoreJob:
    """One clip to track from the detector and score: the clip (paths) and the settings."""

    clip: Clip
    threshold: float
    psnr: bool


@dataclass
class ClipScores:
    """What one clip adds to ``eval track``'s figures."""

    errors: list[float] = field(default_factory=list)      # nme of each scored frame
    qualities: list[float] = field(default_factory=list)   # of every frame tracked
    flagged_lost: int = 0
    detector_starts: int = 0
    frames: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    tracked: FrameErrors = field(default_factory=FrameErrors)      # render of the tracked fit
    landmarks: FrameErrors = field(default_factory=FrameErrors)    # projection of the corpus's


def track_and_score(job: ScoreJob, model: Model, fitting: FittingModel) -> ClipScores:
    """Track one clip from the detector and score each frame against its corpus landmarks."""
    out = ClipScores()
    truth = read_landmarks(job.clip)
    tracker = Tracker(model, fitting, threshold=job.threshold)
    for index, image in enumerate(iter_video(job.clip)):
        result = tracker.track(image)
        out.seconds += result.seconds
        out.cpu_seconds += result.cpu_seconds
        out.frames += 1
        out.detector_starts += result.start == "detector"
        out.qualities.append(result.quality)
        out.flagged_lost += result.lost
        if index >= len(truth) or not np.all(np.isfinite(truth[index])):
            continue                      # no corpus landmarks to score this frame
        lm = truth[index].astype(np.float64)
        out.errors.append(nme(result.landmarks, lm))
        if job.psnr:
            out.tracked.add(image, render(model, result.frame.pose, result.frame.c, image), lm)
            pose, c = project(model, image, lm)
            out.landmarks.add(image, render(model, pose, c, image), lm)
    return out


def evaluate_tracking(model: Model, fitting: FittingModel, corpus: Corpus,
                      threshold: float = DEFAULT_THRESHOLD, progress: bool = True,
                      psnr: bool = True, client=None) -> dict:
    """Track every clip of ``corpus`` from the detector and score it (see module doc).

    ``client``: a ``distributed.Client`` to run the clips on, one task each (default: here)."""
    errors, qualities, flagged_lost = [], [], 0
    pool_track, pool_landmarks = ErrorPool(), ErrorPool()
    seconds, cpu_seconds, frames, detector_starts = 0.0, 0.0, 0, 0
    jobs = [ScoreJob(clip, threshold, psnr) for clip in corpus.clips]
    results = in_order(track_and_score, jobs, (model, fitting), client)
    for clip in track(results, "tracking", total=len(jobs), enabled=progress):
        errors += clip.errors
        qualities += clip.qualities
        flagged_lost += clip.flagged_lost
        detector_starts += clip.detector_starts
        frames += clip.frames
        seconds += clip.seconds
        cpu_seconds += clip.cpu_seconds
        clip.tracked.add_to(pool_track)
        clip.landmarks.add_to(pool_landmarks)
    if not errors:
        raise CorpusError(f"{corpus.root}: no frame with corpus landmarks to score")
    e = np.asarray(errors)
    q = np.asarray(qualities)
    out = {
        "frames": frames,
        "scored_frames": len(e),
        "clips": len(corpus.clips),
        "nme": round(float(e.mean()), 5),
        "nme_median": round(float(np.median(e)), 5),
        "nme_p95": round(float(np.percentile(e, 95)), 5),
        "lost_frames": int((e > LOST_NME).sum()),
        "flagged_frames": int(flagged_lost),
        "detector_starts": int(detector_starts),
        "quality_median": round(float(np.median(q)), 4),
        "quality_min": round(float(q.min()), 4),
        "fps": round(frames / seconds, 1) if seconds > 0 else 0.0,
        # the same per CPU second of this process: what one core does when it is not
        # shared (on a loaded machine the wall-clock fps includes waiting for a core)
        "cpu_fps": round(frames / cpu_seconds, 1) if cpu_seconds > 0 else 0.0,
    }
    if psnr:
        out["psnr_db"] = round(pool_track.psnr("face"), 3)
        out["psnr_landmarks_db"] = round(pool_landmarks.psnr("face"), 3)
        out["mouth_psnr_db"] = round(pool_track.psnr("mouth"), 3)
        out["mouth_psnr_landmarks_db"] = round(pool_landmarks.psnr("mouth"), 3)
    out["t_combined"] = model.t_combined
    out["model_id"] = model.model_id
    return out
