"""``facecast eval reconstruct``: project every frame with its landmarks, render it back, measure.

Regions and PSNR as :mod:`facecast.model.regions` defines them.
"""

from __future__ import annotations

import time

from facecast.corpus.reader import Corpus, FrameReport, held_out_corpus, iter_labelled_frames
from facecast.errors import CorpusError
from facecast.model.combined import Model, project, render
from facecast.model.regions import ErrorPool, finite_or_none


def reconstruct(model: Model, corpus: Corpus, progress: bool = True,
                held_out: bool = False) -> dict:
    """Project every frame of ``corpus`` with its landmarks, render it back, and measure.

    ``held_out`` skips the clips the model was trained on (by name).
    """
    from facecast.model.segments import render_with_segments, segment_weights
    from facecast.evaluation.sharpness import Sharpness, add_sharpness

    if held_out:
        corpus = held_out_corpus(model, corpus)
    pool, report = ErrorPool(), FrameReport()
    sharp = Sharpness()
    render_seconds, frames = 0.0, 0
    for _clip, _index, image, landmarks in iter_labelled_frames(corpus, report, progress):
        pose, c = project(model, image, landmarks)
        # A multi-segment model is rebuilt as a decoder would: c plus its open segments.
        weights = segment_weights(model, image, landmarks, pose, c) if model.segments else None
        start = time.perf_counter()
        rebuilt = render_with_segments(model, pose, c, weights, image) if model.segments else \
            render(model, pose, c, image)
        render_seconds += time.perf_counter() - start
        pool.add(image, rebuilt, landmarks)
        add_sharpness(sharp, model, image, landmarks, {"rebuilt": rebuilt})
        frames += 1
    if frames == 0:
        raise CorpusError(f"{corpus.root}: no frame with landmarks to evaluate")
    return {
        "frames": frames,
        "clips": len(corpus.clips),
        "frames_skipped": report.frames_skipped,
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
