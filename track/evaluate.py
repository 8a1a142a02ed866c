"""``facecast eval track``: track held-out clips from scratch and score against the corpus.

The corpus landmarks are used only to score: nme (mean point-to-point error over
the 68 points divided by the outer-eye-corner distance, points 36 and 45), its
95th percentile, lost frames (nme above 0.05), and the face-region PSNR of
``render(tracked pose, tracked c)`` against the frame beside the same with the
corpus landmarks projected instead (``psnr_landmarks_db``; regions as in
``facecast.model.regions``). fps counts tracking work only (fit, projection,
detection when needed) on one thread, decoding excluded; ``cpu_fps`` the same per
second of the process's CPU time.
"""

from __future__ import annotations


import numpy as np

from facecast.model.combined import Model, project, render
from facecast.corpus.reader import Corpus, iter_video, read_landmarks
from facecast.errors import CorpusError
from facecast.model.regions import ErrorPool
from facecast.corpus.reader import held_out_corpus
from facecast.progress import Progress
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


def evaluate_tracking(model: Model, fitting: FittingModel, corpus: Corpus,
                      threshold: float = DEFAULT_THRESHOLD, progress: bool = True,
                      psnr: bool = True) -> dict:
    """Track every clip of ``corpus`` from the detector and score it (see module doc)."""
    errors, qualities, flagged_lost = [], [], 0
    pool_track, pool_landmarks = ErrorPool(), ErrorPool()
    seconds, cpu_seconds, frames, detector_starts = 0.0, 0.0, 0, 0
    bar = Progress("tracking", total=len(corpus.clips), enabled=progress)
    for clip in corpus.clips:
        truth = read_landmarks(clip)
        tracker = Tracker(model, fitting, threshold=threshold)
        for index, image in enumerate(iter_video(clip)):
            result = tracker.track(image)
            seconds += result.seconds
            cpu_seconds += result.cpu_seconds
            frames += 1
            detector_starts += result.start == "detector"
            qualities.append(result.quality)
            flagged_lost += result.lost
            if index >= len(truth) or not np.all(np.isfinite(truth[index])):
                continue                      # no corpus landmarks to score this frame
            lm = truth[index].astype(np.float64)
            errors.append(nme(result.landmarks, lm))
            if psnr:
                pool_track.add(image, render(model, result.frame.pose, result.frame.c, image), lm)
                pose, c = project(model, image, lm)
                pool_landmarks.add(image, render(model, pose, c, image), lm)
        bar.update()
    bar.close()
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
