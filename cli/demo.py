"""The newcomer's end-to-end run: build a model, rebuild a clip it never saw, write a video.

Uses the GRID s1 corpus at ../shared/data/grid-s1 when it is there, a corpus the
user names, or, with neither, a small synthetic talker drawn on the spot.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from facecast.model.build import build_model
from facecast.model.combined import project, render
from facecast.model.modelio import save_model
from facecast.corpus.reader import Corpus, FrameReport, iter_labelled_frames, open_corpus
from facecast.errors import CorpusError
from facecast.model.regions import ErrorPool
from facecast.player.mp4 import write_mp4
from facecast.corpus.synthetic import write_synthetic_corpus

SHARED_CORPUS = Path("shared") / "data" / "grid-s1"


def find_default_corpus() -> Path | None:
    """``$FACECAST_CORPUS``, else ``../shared/data/grid-s1`` from here or from the source tree."""
    env = os.environ.get("FACECAST_CORPUS")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for base in (Path.cwd(), *here.parents):
        candidate = base.parent / SHARED_CORPUS
        if (candidate / "video").is_dir():
            return candidate
    return None


def side_by_side(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    return np.concatenate([left, right], axis=1)


def run_demo(out_dir: str | os.PathLike = "out", corpus_path: str | os.PathLike | None = None,
             train_clips: int = 20, variance: float = 0.95, reference: str = "mean",
             progress: bool = True, synthetic: bool = False) -> dict:
    """Build, reconstruct one held-out clip, write ``out_dir/demo.mp4``; returns the figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    source = "named corpus"
    if corpus_path is None and not synthetic:
        corpus_path = find_default_corpus()
        source = "GRID s1 (../shared/data/grid-s1)"
    if corpus_path is None:
        source = "synthetic talker" if synthetic else "synthetic talker (no corpus found)"
        print(f"facecast demo: {source}: drawing it", file=sys.stderr)
        corpus_path = write_synthetic_corpus(out / "synthetic-corpus", n_clips=8, n_frames=50,
                                             progress=progress)
        train_clips = min(train_clips, 7)
    corpus = open_corpus(corpus_path)
    if len(corpus.clips) < 2:
        raise CorpusError(f"{corpus.root}: the demo needs at least 2 clips (one is held out)")
    train_clips = min(train_clips, len(corpus.clips) - 1)
    train = Corpus(corpus.root, corpus.clips[:train_clips])
    held_out = Corpus(corpus.root, corpus.clips[train_clips:train_clips + 1])
    print(f"facecast demo: {source}; training on {train_clips} clips, "
          f"rebuilding {held_out.clips[0].name}", file=sys.stderr)
    model, report = build_model(train, variance=variance, reference=reference, progress=progress)
    model_path = out / "demo-model.fcm"
    model_id = save_model(model, model_path)
    pool, frames_report, frames = ErrorPool(), FrameReport(), []
    for _clip, _i, image, landmarks in iter_labelled_frames(held_out, frames_report, progress):
        pose, c = project(model, image, landmarks)
        rebuilt = render(model, pose, c, image)
        pool.add(image, rebuilt, landmarks)
        frames.append(side_by_side(image, rebuilt))
    video = out / "demo.mp4"
    write_mp4(video, frames)
    return {
        "corpus": str(corpus.root), "source": source, "train_clips": train_clips,
        "train_frames": report.frames_used, "held_out_clip": held_out.clips[0].name,
        "frames": len(frames), "t_combined": model.t_combined, "model": str(model_path),
        "model_id": model_id, "video": str(video),
        "psnr_db": round(pool.psnr("face"), 2), "mouth_psnr_db": round(pool.psnr("mouth"), 2),
        "eyes_psnr_db": round(pool.psnr("eyes"), 2),
    }
