"""``facecast bootstrap``: the design paper's section 4 in one command.

"A statistical model trained on just 50 images tracked the face across the
remaining images using the Active Appearance Model algorithm": build a model of
the labelled frames only, track every clip of the corpus with it (each clip from
the detector, never from corpus landmarks), write the tracked landmarks as a
corpus of their own (``WORK/landmarks/<clip>.npy``, NaN rows where the fit was
lost; ``WORK/video`` and ``WORK/align`` are links to the corpus), and build the
full model from that corpus.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from facecast.model.build import build_model
from facecast.model.modelio import save_model
from facecast.corpus.reader import iter_video, open_corpus, read_labelled_list
from facecast.errors import CorpusError
from facecast.progress import Progress
from facecast.track.aam import FittingModel
from facecast.track.appearance import (GROW, appearance_path, corpus_appearance, save_appearance,
                                       store_fitting_appearance)
from facecast.track.tracker import DEFAULT_THRESHOLD, Tracker


def _link(target: Path, link: Path) -> None:
    if link.is_symlink() or link.exists():
        if link.is_symlink() and Path(os.readlink(link)) == target:
            return
        raise CorpusError(f"{link}: already exists and is not a link to {target}; "
                          f"use an empty --work folder")
    link.symlink_to(target, target_is_directory=True)


def bootstrap(corpus_root, labels, output, work=None, variance: float = 0.95,
              threshold: float = DEFAULT_THRESHOLD, build_clips: int | None = None,
              progress: bool = True) -> dict:
    """Run the bootstrap; returns a summary (also written to ``WORK/bootstrap.json``)."""
    corpus = open_corpus(corpus_root)
    frames = read_labelled_list(labels)          # before anything is written
    output = Path(output)
    work = Path(work) if work is not None else output.with_suffix(".work")
    (work / "landmarks").mkdir(parents=True, exist_ok=True)
    root = corpus.root.resolve()
    _link(root / "video", work / "video")
    if (root / "align").is_dir():
        _link(root / "align", work / "align")

    start = time.perf_counter()
    small, _ = build_model(corpus, variance=variance, frames=frames, progress=progress)
    small_path = work / "labelled.fcm"
    small_id = save_model(small, small_path)
    app = corpus_appearance(small, corpus, progress=False)
    save_appearance(app, appearance_path(small_path), small_id, GROW)
    fitting = FittingModel(small, appearance=app)

    tracked, lost = 0, 0
    bar = Progress("tracking the corpus", total=len(corpus.clips), enabled=progress)
    for clip in corpus.clips:
        tracker = Tracker(small, fitting, threshold=threshold)
        rows = []
        for image in iter_video(clip):
            result = tracker.track(image)
            rows.append(np.full((small.n_landmarks, 2), np.nan) if result.lost else result.landmarks)
            lost += result.lost
        tracked += len(rows)
        np.save(work / "landmarks" / f"{clip.name}.npy", np.asarray(rows, np.float32))
        bar.update()
    bar.close()
    track_seconds = time.perf_counter() - start

    full_corpus = open_corpus(work, clips=build_clips)
    full, report = build_model(full_corpus, variance=variance, progress=progress)
    full_id = save_model(full, output)
    store_fitting_appearance(replace(full, model_id=full_id), output, full_corpus, progress=progress)
    summary = {
        "labelled_model": str(small_path), "labelled_model_id": small_id,
        "labelled_frames": small.meta["n_train"], "labelled_t_combined": small.t_combined,
        "tracked_frames": tracked, "lost_frames": lost, "tracked_clips": len(corpus.clips),
        "model": str(output), "model_id": full_id, "n_train": full.meta["n_train"],
        "build_clips": len(full_corpus.clips), "t_combined": full.t_combined,
        "seconds": round(time.perf_counter() - start, 1), "track_seconds": round(track_seconds, 1),
        "work": str(work),
    }
    (work / "bootstrap.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
