"""``facecast eval reconstruct``: project every frame with its landmarks, render it back, measure.

Regions and PSNR as :mod:`facecast.model.regions` defines them. Each clip is one job
(``reconstruct_clip``), run here or as a Dask task (``model.engine.in_order``); the clips'
frame-by-frame sums are pooled in clip order, so the figures are the same either way.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from facecast.corpus.reader import Clip, Corpus, FrameReport, held_out_corpus, iter_labelled_frames, read_landmarks
from facecast.errors import CorpusError
from facecast.evaluation.sharpness import Sharpness, add_sharpness
from facecast.model.combined import Model, project, render
from facecast.model.engine import FrameErrors, in_order
from facecast.model.regions import ErrorPool, finite_or_none
from facecast.progress import track


class FrameSharpness:
    """One clip's additions to a ``Sharpness``, frame by frame (why: ``FrameErrors``)."""

    def __init__(self):
        self.rows: list[tuple[dict, dict]] = []      # (rebuilt, original) per open-mouth frame

    def add(self, model: Model, image, landmarks, rebuilt: dict) -> None:
        one = Sharpness()
        add_sharpness(one, model, image, landmarks, rebuilt)
        if one.frames:
            self.rows.append((one.rebuilt, one.original))

    def add_to(self, sharp: Sharpness) -> None:
        for rebuilt, original in self.rows:
            for name in rebuilt:
                sharp.rebuilt[name] = sharp.rebuilt.get(name, 0.0) + rebuilt[name]
                sharp.original[name] = sharp.original.get(name, 0.0) + original[name]
            sharp.frames += 1


@dataclass(frozen=True)
class ClipJob:
    """One clip of a corpus to measure: the corpus folder and the clip (paths and a name)."""

    root: Path
    clip: Clip


@dataclass
class ClipReconstruction:
    """What one clip adds to ``eval reconstruct``'s figures."""

    points: int                   # landmark points (every clip of a corpus must agree)
    frames: int = 0
    frames_skipped: int = 0
    render_seconds: float = 0.0
    errors: FrameErrors = field(default_factory=FrameErrors)
    sharp: FrameSharpness = field(default_factory=FrameSharpness)


def reconstruct_clip(job: ClipJob, model: Model) -> ClipReconstruction:
    """Project each labelled frame of one clip, render it back, and keep its errors."""
    from facecast.model.segments import render_with_segments, segment_weights

    report = FrameReport()
    out = ClipReconstruction(points=read_landmarks(job.clip).shape[1])
    for _clip, _index, image, landmarks in iter_labelled_frames(Corpus(job.root, (job.clip,)),
                                                                report, progress=False):
        pose, c = project(model, image, landmarks)
        # A multi-segment model is rebuilt as a decoder would: c plus its open segments.
        weights = segment_weights(model, image, landmarks, pose, c) if model.segments else None
        start = time.perf_counter()
        rebuilt = render_with_segments(model, pose, c, weights, image) if model.segments else \
            render(model, pose, c, image)
        out.render_seconds += time.perf_counter() - start
        out.errors.add(image, rebuilt, landmarks)
        out.sharp.add(model, image, landmarks, {"rebuilt": rebuilt})
        out.frames += 1
    out.frames_skipped = report.frames_skipped
    return out


def reconstruct(model: Model, corpus: Corpus, progress: bool = True,
                held_out: bool = False, client=None) -> dict:
    """Project every frame of ``corpus`` with its landmarks, render it back, and measure.

    ``held_out`` skips the clips the model was trained on (by name). ``client``: a
    ``distributed.Client`` to run the clips on, one task each (default: here).
    """
    if held_out:
        corpus = held_out_corpus(model, corpus)
    pool, sharp = ErrorPool(), Sharpness()
    render_seconds, frames, skipped, first = 0.0, 0, 0, None
    jobs = [ClipJob(corpus.root, clip) for clip in corpus.clips]
    results = in_order(reconstruct_clip, jobs, (model,), client)
    for job, clip in zip(jobs, track(results, "reconstructing", total=len(jobs), enabled=progress)):
        if first is None:
            first = (job.clip.landmarks, clip.points)
        elif clip.points != first[1]:
            raise CorpusError(f"{job.clip.landmarks}: {clip.points} landmark points, but "
                              f"{first[0]} has {first[1]}")
        clip.errors.add_to(pool)
        clip.sharp.add_to(sharp)
        render_seconds += clip.render_seconds
        frames += clip.frames
        skipped += clip.frames_skipped
    if frames == 0:
        raise CorpusError(f"{corpus.root}: no frame with landmarks to evaluate")
    return {
        "frames": frames,
        "clips": len(corpus.clips),
        "frames_skipped": skipped,
        "psnr_db": round(pool.psnr("face"), 3),
        "mouth_psnr_db": round(pool.psnr("mouth"), 3),
        "eyes_psnr_db": round(pool.psnr("eyes"), 3),
        # mean gradient inside the open mouth, rebuilt over original (segments_eval)
        "mouth_sharpness_ratio": finite_or_none(sharp.ratio("rebuilt"), 4),
        "mouth_open_frames": sharp.frames,
        "fps": round(frames / render_seconds, 1) if render_seconds else 0.0,
        "t_combined": model.t_combined,
        "model_id": model.model_id,
    }
