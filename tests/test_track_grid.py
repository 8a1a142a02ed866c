"""The tracker on real GRID video: a model of the labelled frames, one held-out clip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from facecast.model.build import build_model
from facecast.corpus.reader import iter_video, open_corpus, read_labelled_list, read_landmarks
from facecast.track.aam import FittingModel
from facecast.track.appearance import corpus_appearance
from facecast.corpus.synthetic import synthetic_clip
from facecast.track.evaluate import nme
from facecast.track.tracker import Tracker
from facecast.track.video import track_frames

GRID_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid-s1"

pytestmark = [pytest.mark.corpus,
              pytest.mark.skipif(not (GRID_ROOT / "video").is_dir(), reason=f"{GRID_ROOT} not present")]


@pytest.fixture(scope="module")
def grid_model():
    corpus = open_corpus(GRID_ROOT)
    # 20 of the 50 labelled frames keep the test quick; the benchmark uses all 50.
    labels = read_labelled_list(GRID_ROOT / "labelled-50.txt")[:20]
    model, _ = build_model(corpus, frames=labels, progress=False)
    return corpus, labels, model, FittingModel(model, appearance=corpus_appearance(model, corpus))


def test_model_of_labelled_frames_tracks_a_held_out_clip(grid_model):
    corpus, labels, model, fitting = grid_model
    trained = {name for name, _ in labels}
    clip = next(c for c in corpus.clips if c.name not in trained
                and np.isfinite(read_landmarks(c)).all())
    truth = read_landmarks(clip).astype(np.float64)
    frames = list(iter_video(clip))[:40]
    results = track_frames(model, fitting, frames)
    errors = np.array([nme(r.landmarks, truth[i]) for i, r in enumerate(results)])
    assert results[0].start == "detector"
    assert errors.mean() < 0.02 and errors.max() < 0.05
    assert not any(r.lost for r in results)


def test_another_face_gets_no_confidence(grid_model):
    # The synthetic talker, at GRID's frame size, is another person to the GRID model:
    # whether started by the detector or at its exact landmarks, every frame is flagged.
    _corpus, _labels, model, fitting = grid_model
    clip = synthetic_clip(0, 12, size=(360, 288))
    for start in (None, clip.landmarks[0]):
        results = Tracker(model, fitting, start=start).track_all(clip.frames)
        assert all(r.lost and r.quality < 0.2 for r in results)
