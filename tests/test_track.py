"""The AAM tracker on the synthetic talker (exact ground truth) and on frames with no talker."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facecast.cli.main import main
from facecast.model.modelio import load_model, save_model
from facecast.corpus.reader import iter_video, read_landmarks
from facecast.params import load_params
from facecast.corpus.synthetic import render_face
from facecast.track.aam import FittingModel, to_gray
from facecast.track.appearance import (appearance_path, corpus_appearance, extension_matrix,
                                       fitting_appearance, load_appearance)
from facecast.track.evaluate import nme
from facecast.track.tracker import Tracker
from facecast.track.video import track_frames, track_video


@pytest.fixture(scope="session")
def fitting(model, train_corpus):
    return FittingModel(model, appearance=corpus_appearance(model, train_corpus))


@pytest.fixture(scope="session")
def held_out(held_out_corpus):
    clip = held_out_corpus.clips[0]
    return clip, list(iter_video(clip)), read_landmarks(clip).astype(np.float64)


def test_fit_recovers_exact_landmarks_from_a_perturbed_start(model, fitting, held_out):
    _clip, frames, truth = held_out
    for i in (0, 10, 20):
        centre = truth[i].mean(axis=0)
        start = (truth[i] - centre) * 1.04 + centre + np.array([2.5, -2.0])   # ~3 px off
        assert nme(start, truth[i]) > 0.04
        fit = fitting.fit(to_gray(frames[i]), start, (20, 20))
        assert nme(fit.landmarks, truth[i]) < 0.004
        assert fit.explained > 0.98


def test_tracking_a_held_out_clip_from_the_detector(model, fitting, held_out):
    _clip, frames, truth = held_out
    results = track_frames(model, fitting, frames)
    assert results[0].start == "detector"
    assert all(r.start == "previous" for r in results[1:])
    errors = [nme(r.landmarks, truth[i]) for i, r in enumerate(results)]
    assert np.mean(errors) < 0.003 and np.max(errors) < 0.006
    assert min(r.quality for r in results) > 0.9 and not any(r.lost for r in results)
    # c is the model's own projection of the tracked landmarks
    assert all(r.frame.c.shape == (model.t_combined,) and np.all(np.isfinite(r.frame.c)) for r in results)
    assert [r.frame.pts for r in results] == list(range(len(results)))     # pts: the frame index


def test_a_wrong_start_is_worse_than_the_fit(model, fitting, held_out):
    # The fit must actually do the work: the start alone is far off.
    _clip, frames, truth = held_out
    start = truth[5] + np.array([4.0, 3.0])
    fit = fitting.fit(to_gray(frames[5]), start, (20, 20))
    assert nme(fit.landmarks, truth[5]) < nme(start, truth[5]) / 5


def test_another_person_is_flagged(model, fitting, held_out):
    # Same landmarks and motion, another skin texture and background (seed 1):
    # even started at the exact landmarks, the model cannot explain the face.
    _clip, _frames, truth = held_out
    h, w = _frames[0].shape[:2]
    other = [render_face(lm, (w, h), seed=1) for lm in truth[:10]]
    results = Tracker(model, fitting, start=truth[0]).track_all(other)
    assert all(r.lost and r.quality < 0.5 for r in results)
    own = Tracker(model, fitting, start=truth[0]).track_all(_frames[:10])
    assert min(r.quality for r in own) > 2 * max(r.quality for r in results)


@pytest.mark.parametrize("kind", ["noise", "blank"])
def test_no_face_is_flagged_without_a_crash(model, fitting, held_out, kind):
    _clip, frames, truth = held_out
    rng = np.random.default_rng(3)
    shape = frames[0].shape
    if kind == "noise":
        video = [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(4)]
    else:
        video = [np.full(shape, 140, np.uint8) for _ in range(4)]
    for start in (None, truth[0]):
        results = Tracker(model, fitting, start=start).track_all(video)
        assert all(r.lost and r.quality < 0.2 for r in results)
        assert all(np.all(np.isfinite(r.frame.pose)) and np.all(np.isfinite(r.frame.c)) for r in results)


def test_recovers_after_frames_with_no_face(model, fitting, held_out):
    _clip, frames, truth = held_out
    blank = np.full_like(frames[0], 90)
    video = frames[:3] + [blank, blank] + frames[3:8]
    results = Tracker(model, fitting).track_all(video)
    assert [r.lost for r in results] == [False] * 3 + [True] * 2 + [False] * 5
    assert results[5].start == "detector"
    for r, i in zip(results[5:], range(3, 8)):
        assert nme(r.landmarks, truth[i]) < 0.006


def test_params_file_round_trip(model, fitting, held_out, tmp_path):
    clip, frames, _truth = held_out
    out = tmp_path / "p.npz"
    summary = track_video(model, fitting, clip.video, out, progress=False)
    p = load_params(out)
    assert summary["frames"] == len(frames) == len(p.sequence.pose)
    assert p.sequence.c.shape == (len(frames), model.t_combined)
    assert p.quality.shape == (len(frames),) and p.landmarks.shape == (len(frames), 68, 2)
    assert p.sequence.rate == 25
    with np.load(out, allow_pickle=False) as z:      # readable without facecast
        assert set(z.files) >= {"pose", "c", "fps", "pts", "quality", "landmarks"}


def test_appearance_file_is_tied_to_its_model(model, train_corpus, tmp_path):
    path = tmp_path / "m.fcm"
    model_id = save_model(model, path)
    model = load_model(path)
    app, source = fitting_appearance(model, path, train_corpus)
    assert "training frames" in source and appearance_path(path).is_file()
    assert load_appearance(appearance_path(path), model_id, 0.12) is not None
    assert load_appearance(appearance_path(path), "0" * 32, 0.12) is None
    again, source = fitting_appearance(model, path, None)
    assert source == str(appearance_path(path))
    assert np.array_equal(again.mean, app.mean)


def test_extension_ring_is_linear_in_the_landmarks(held_out):
    _clip, _frames, truth = held_out
    e = extension_matrix(68)
    assert e.shape == (68 + 27, 68)
    assert np.allclose(e.sum(axis=1), 1.0)                  # translations carry through
    moved = truth[0] * 2.0 + 5.0
    assert np.allclose(e @ moved, (e @ truth[0]) * 2.0 + 5.0)


def test_cli_track_and_eval(model, synthetic_root, train_corpus, tmp_path, capsys):
    from facecast.corpus.reader import open_corpus

    path = tmp_path / "m.fcm"
    save_model(model, path)
    corpus = open_corpus(synthetic_root)
    video = corpus.clips[-1].video
    assert main(["track", str(path), str(video), "-o", str(tmp_path / "t.npz"), "-q",
                 "--corpus", str(synthetic_root), "--json"]) == 0
    capsys.readouterr()
    assert load_params(tmp_path / "t.npz").quality.min() > 0.5
    # started from imported landmarks instead of the detector
    assert main(["track", str(path), str(video), "-o", str(tmp_path / "s.npz"), "-q",
                 "--start", str(corpus.clips[-1].landmarks)]) == 0
    capsys.readouterr()
    started = load_params(tmp_path / "s.npz")
    truth = read_landmarks(corpus.clips[-1])
    assert nme(started.landmarks[0], truth[0]) < 0.004
    assert main(["eval", "track", str(path), str(synthetic_root), "--json", "-q"]) == 0
    result = json.loads(capsys.readouterr().out)
    # The model names only syn000..syn002: one held-out clip.
    assert result["clips"] == 1 and result["frames"] == 30 and result["lost_frames"] == 0
    assert result["nme"] < 0.003
    assert result["psnr_db"] >= result["psnr_landmarks_db"] - 0.3


def test_cli_errors_name_the_file(tmp_path, capsys):
    assert main(["track", str(tmp_path / "missing.fcm"), "v.mkv", "-o", str(tmp_path / "o.npz")]) == 2
    assert "missing.fcm" in capsys.readouterr().err


def test_bootstrap_on_the_synthetic_talker(synthetic_root, tmp_path):
    from facecast.model.modelio import load_model as load
    from facecast.track.bootstrap import bootstrap

    labels = tmp_path / "labels.txt"
    labels.write_text("# clip frame\nsyn000 0\nsyn000 12\nsyn001 5\nsyn001 20\nsyn002 9\nsyn002 27\n")
    summary = bootstrap(synthetic_root, labels, tmp_path / "full.fcm", work=tmp_path / "work",
                        progress=False)
    assert summary["labelled_frames"] == 6 and summary["tracked_frames"] == 120
    assert summary["lost_frames"] == 0
    full = load(tmp_path / "full.fcm")
    assert full.meta["n_train"] == 120
    # the tracked corpus: the video is the original's, the landmarks are the tracker's
    assert (tmp_path / "work" / "video").resolve() == (synthetic_root / "video").resolve()
    for name in ("syn000", "syn003"):
        tracked = np.load(tmp_path / "work" / "landmarks" / f"{name}.npy")
        truth = read_landmarks(synthetic_root / "landmarks" / f"{name}.npy")
        errors = [nme(t, g) for t, g in zip(tracked.astype(np.float64), truth.astype(np.float64))]
        assert np.mean(errors) < 0.006
