"""``facecast enrol``: videos and labels (or the detector) to a model, the last 10 % held out.

On the synthetic talker (exact landmarks), on another synthetic talker of another
geometry, size, place in the frame and texture (``write_other_talker``), and on one
GRID clip with the real detector when dlib is installed.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_cli
from conftest import GRID_ROOT
from facecast.cli.main import main
from facecast.corpus.reader import open_corpus, read_landmarks
from facecast.corpus.synthetic import render_face, synthetic_clip
from facecast.enrol.enrol_inputs import held_out_count, split_recordings
from facecast.enrol.labels import write_labels
from facecast.enrol.pipeline import sample_frames
from facecast.evaluation.reconstruct import reconstruct
from facecast.model.modelio import load_model
from facecast.player.mp4 import write_mp4
from facecast.track.evaluate import nme


def write_other_talker(folder: Path, n_clips: int = 3, n_frames: int = 30, size=(200, 160),
                       seed: int = 1) -> dict[str, np.ndarray]:
    """Another synthetic talker as H.264 videos ``folder/other<i>.mp4``; returns its exact
    landmarks by clip.

    The face is wider and shorter than the synthetic talker's, with a longer chin, at
    0.8 of its size in a larger frame, left of centre and lower, with another skin
    texture and background (``seed``)."""
    folder.mkdir(parents=True, exist_ok=True)
    truth = {}
    w, h = size
    for i in range(n_clips):
        lm = synthetic_clip(20 + i, n_frames, size).landmarks.astype(np.float64)
        centre = lm.mean(axis=1, keepdims=True)
        lm = centre + (lm - centre) * np.array([1.12, 0.9]) * 0.8
        height = np.ptp(lm[:, :, 1], axis=1)[:, None]
        lm[:, 6:11, 1] += 0.06 * height                     # the chin's five points
        lm += np.array([-0.12 * w, 0.05 * h])
        write_mp4(folder / f"other{i}.mp4", [render_face(p, size, seed=seed) for p in lm])
        truth[f"other{i}"] = lm.astype(np.float32)
    return truth


def enrol_cli(*argv) -> tuple[int, str, str]:
    """``facecast enrol ARGV --json -q`` in process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(["enrol", *map(str, argv), "--json", "-q"])
        except SystemExit as exc:
            code = exc.code
    return code, out.getvalue(), err.getvalue()


def enrol_json(*argv) -> dict:
    code, out, err = enrol_cli(*argv)
    assert code == 0, err
    return json.loads(out)


def fake_detector(truth: dict[str, np.ndarray], asked: list | None = None, noise: float = 0.5):
    """A ``detect_clip`` that returns the exact landmarks plus noise on the frames asked."""
    rng = np.random.default_rng(3)

    def detect_clip(video, frames=None, face=None, progress=False):
        exact = truth[Path(video).stem]
        out = np.full_like(exact, np.nan)
        wanted = range(len(exact)) if frames is None else list(frames)
        for i in wanted:
            out[i] = exact[i] + rng.normal(0.0, noise, exact[i].shape)
            if asked is not None:
                asked.append((Path(video).stem, i))
        confidence = np.where(np.isfinite(out[:, 0, 0]), 1.0, np.nan).astype(np.float32)
        return out, confidence

    return detect_clip


@pytest.fixture(scope="module")
def labels(synthetic_root, tmp_path_factory):
    """Every third frame of the synthetic corpus (4 clips of 30), its exact landmarks."""
    folder = tmp_path_factory.mktemp("labels")
    write_labels(folder, {(c.name, i): read_landmarks(c)[i]
                          for c in open_corpus(synthetic_root).clips for i in range(0, 30, 3)})
    return folder


@pytest.fixture(scope="module")
def enrolled(synthetic_root, labels, tmp_path_factory):
    """(JSON, model path) of one enrolment of the synthetic corpus, with the MAM and the codec model."""
    model = tmp_path_factory.mktemp("enrolled") / "talker.fcm"
    return enrol_json(synthetic_root / "video", "-o", model, "--labels", labels,
                      "--segments", "mam", "--compact"), model


# --------------------------------------------------------------------------- the split


def test_the_held_out_tail_is_the_last_tenth_of_the_timeline_in_the_order_given():
    recs = split_recordings([("a", Path("a.mp4"), 75), ("b", Path("b.mp4"), 75), ("c", Path("c.mp4"), 50)])
    assert [(r.name, r.train, r.held_out) for r in recs] == [("a", 75, 0), ("b", 75, 0), ("c", 30, 20)]
    # the same videos in another order hold out another one's frames
    recs = split_recordings([("c", Path("c.mp4"), 50), ("b", Path("b.mp4"), 75), ("a", Path("a.mp4"), 75)])
    assert [(r.name, r.train) for r in recs] == [("c", 50), ("b", 75), ("a", 55)]
    # one 3-second clip: its last 8 frames; rounded up, in integers (10 % of 750 is 75)
    assert split_recordings([("g", Path("g.mpg"), 75)])[0].train == 67
    assert (held_out_count(750), held_out_count(751), held_out_count(2)) == (75, 76, 1)


def test_detector_frames_are_spread_over_the_training_part_only():
    recs = split_recordings([("a", Path("a.mp4"), 40), ("b", Path("b.mp4"), 60)])   # b: 50 train
    frames = sample_frames(recs, 10)
    assert len(frames) == 10 and frames[0] == ("a", 0) and frames[-1] == ("b", 49)
    assert all(i < (40 if clip == "a" else 50) for clip, i in frames)
    assert len(sample_frames(recs, 1000)) == 90          # never more than there are


# --------------------------------------------------------------------------- one enrolment


def test_enrol_reports_its_fields_and_the_held_out_psnr_eval_reconstruct_gives(enrolled):
    result, model_path = enrolled
    for key in ("frames", "frames_used", "lost_frames", "held_out_frames", "held_out_psnr_db",
                "held_out_mouth_psnr_db", "held_out_eyes_psnr_db", "t_combined", "model_bytes",
                "seconds"):
        assert key in result, key
    assert (result["frames"], result["held_out_frames"], result["lost_frames"]) == (120, 12, 0)
    assert result["held_out_from"] == {"clip": "syn003", "frame": 18}
    assert result["frames_used"] == 108
    assert result["model_bytes"] == model_path.stat().st_size
    model = load_model(model_path)
    assert (result["model_id"], result["t_combined"]) == (model.model_id, model.t_combined)
    # the figure is eval reconstruct's on the held-out corpus, and a good one
    again = reconstruct(model, open_corpus(result["work"] + "/held-out"), progress=False)
    assert again["frames"] == 12 and again["psnr_db"] == result["held_out_psnr_db"]
    assert result["held_out_psnr_db"] > 28 and result["segment_held_out_psnr_db"] > 28


def test_bootstrap_tracking_follows_the_exact_landmarks(enrolled, synthetic_root):
    result, _ = enrolled
    for clip in open_corpus(synthetic_root).clips:
        tracked = np.load(Path(result["work"]) / "tracked" / f"{clip.name}.npy")
        truth = read_landmarks(clip)
        assert np.mean([nme(t, g) for t, g in zip(tracked, truth)]) < 0.01


def test_no_held_out_frame_is_trained_on_by_any_model(enrolled):
    result, model_path = enrolled
    work = Path(result["work"])
    models = [load_model(work / "labelled" / "labelled.fcm"), load_model(model_path),
              load_model(result["segment_model"])]
    for model in models:
        frames = {(model.meta["clips"][c], int(i)) for c, i in model.training_frames}
        assert frames and not {f for f in frames if f[0] == "syn003" and f[1] >= 18}
    # labels in the tail (syn003 frames 18, 21, 24, 27) are dropped, not used
    assert (result["labels_given"], result["labelled_frames"]) == (40, 36)
    assert models[0].meta["n_train"] == 36
    assert models[1].meta["n_train"] == 108


def test_the_segment_and_codec_models_are_written_beside_it(enrolled):
    result, model_path = enrolled
    mam, codec = load_model(result["segment_model"]), load_model(result["codec_model"])
    assert result["segment_model"] == str(model_path.with_name("talker.mam.fcm"))
    assert result["codec_model"] == str(model_path.with_name("talker.fcm.codec.fcm"))
    assert [s.name for s in mam.segments][:2] == ["mouth", "closed_mouth"]
    assert codec.meta["format"] == "facecast-codec-model"
    assert codec.meta["source_model_id"] == result["model_id"]
    assert result["codec_model_bytes"] == Path(result["codec_model"]).stat().st_size
    # with a background plate of one of its own training frames
    from facecast.model.plate import plate_of
    from facecast.track.appearance import training_frames
    plate, where = plate_of(codec), codec.meta["plate"]
    assert plate is not None and plate.image.shape == (where["height"], where["width"], 3)
    assert (where["clip"], where["frame"]) in training_frames(load_model(model_path))


def test_a_second_run_resumes_and_retracks_only_a_changed_video(synthetic_root, labels, tmp_path,
                                                                  monkeypatch):
    videos = tmp_path / "videos"
    shutil.copytree(synthetic_root / "video", videos)
    first = enrol_json(videos, "-o", tmp_path / "t.fcm", "--labels", labels)
    os.utime(videos / "syn001.mkv")                     # a changed video is tracked afresh
    from facecast.track.tracker import Tracker
    calls = []
    real = Tracker.track
    monkeypatch.setattr(Tracker, "track", lambda self, frame: calls.append(1) or real(self, frame))
    second = enrol_json(videos, "-o", tmp_path / "t.fcm", "--labels", labels)
    assert (first["resumed_recordings"], second["resumed_recordings"]) == (0, 3)
    assert len(calls) == 30
    assert second["model_id"] == first["model_id"]


# --------------------------------------------------------------------------- another talker


def test_auto_enrols_another_talker_from_detections(tmp_path, monkeypatch):
    truth = write_other_talker(tmp_path / "videos")
    asked: list = []
    monkeypatch.setattr("facecast.enrol.detect.detect_clip", fake_detector(truth, asked))
    result = enrol_json(tmp_path / "videos", "-o", tmp_path / "other.fcm", "--auto",
                        "--detect", "sample", "--auto-frames", 40)
    # 40 frames spread over the 81 of the training part, none from the held-out tail
    assert len(asked) == result["detector_frames"] == result["labelled_frames"] == 40
    assert all(i < 21 for clip, i in asked if clip == "other2")
    assert result["lost_frames"] == 0 and result["held_out_frames"] == 9
    errors = [nme(t, g) for clip, g in truth.items()
              for t, g in zip(np.load(tmp_path / "other.work" / "tracked" / f"{clip}.npy"), g)]
    assert np.mean(errors) < 0.015
    assert result["held_out_psnr_db"] > 28
    # the detections are kept as a labels folder, for correcting by hand
    assert (tmp_path / "other.work" / "auto-labels" / "labelled.txt").is_file()


def missing_every(detect_clip, k: int):
    """``detect_clip`` that finds no face in every ``k``-th frame."""
    def detect(video, frames=None, face=None, progress=False):
        points, confidence = detect_clip(video, frames=frames, face=face, progress=progress)
        points[::k], confidence[::k] = np.nan, np.nan
        return points, confidence
    return detect


def test_auto_trains_on_the_detector_on_every_training_frame_and_the_tracker_fills_its_misses(
        tmp_path, monkeypatch):
    truth = write_other_talker(tmp_path / "videos")
    asked: list = []
    monkeypatch.setattr("facecast.enrol.detect.detect_clip",
                        missing_every(fake_detector(truth, asked, noise=0.7), 7))
    monkeypatch.setattr("facecast.enrol.detect.detector_version", lambda: "fake 1")
    result = enrol_json(tmp_path / "videos", "-o", tmp_path / "other.fcm", "--auto",
                        "--auto-frames", 20)
    work = tmp_path / "other.work"
    train = {rec.name: rec.train for rec in split_recordings(
        [(clip, Path(clip), len(g)) for clip, g in sorted(truth.items())])}
    # every training frame searched, none of the held-out tail
    assert sorted(asked) == sorted((clip, i) for clip, n in train.items() for i in range(n))
    assert result["detector_frames"] == sum(train.values()) == 81
    missed = sum(len(range(0, n, 7)) for n in train.values())
    assert result["detected_training_frames"] == 81 - missed
    assert result["labelled_frames"] == 20 and result["lost_frames"] == 0
    for clip, n in train.items():
        rows = np.load(work / "train" / "landmarks" / f"{clip}.npy")
        detected = np.load(work / "detected" / f"{clip}.npy")
        tracked = np.load(work / "tracked" / f"{clip}.npy")
        found = np.isfinite(detected).all(axis=(1, 2))
        # the detector's points where it found the face, the tracker's where it did not
        assert found[:n].sum() == n - len(range(0, n, 7))
        np.testing.assert_array_equal(rows[:n][found[:n]], detected[:n][found[:n]])
        np.testing.assert_array_equal(rows[:n][~found[:n]], tracked[:n][~found[:n]])
        assert np.isnan(rows[n:]).all()
        np.testing.assert_array_equal(
            np.load(work / "train-tracked" / "landmarks" / f"{clip}.npy")[:n], tracked[:n])
    # the tracker's fitting appearance learnt the tracked points, not the detector's
    from facecast.track.appearance import GROW, appearance_path, corpus_appearance, load_appearance
    model = load_model(tmp_path / "other.fcm")
    stored = load_appearance(appearance_path(tmp_path / "other.fcm"), model.model_id, GROW)
    of_tracked = corpus_appearance(model, open_corpus(work / "train-tracked"))
    of_detected = corpus_appearance(model, open_corpus(work / "train"))
    np.testing.assert_allclose(stored.mean, of_tracked.mean, atol=1e-4)
    assert np.abs(stored.mean - of_detected.mean).max() > 1e-2
    assert result["held_out_psnr_db"] > 28
    # a second run reads the detections back: the detector is not run again
    asked.clear()
    again = enrol_json(tmp_path / "videos", "-o", tmp_path / "other.fcm", "--auto",
                       "--auto-frames", 20)
    assert asked == [] and again["model_id"] == result["model_id"]


# --------------------------------------------------------------------------- errors


def _noise_video(path: Path, n: int = 12) -> None:
    rng = np.random.default_rng(0)
    write_mp4(path, [rng.integers(0, 256, (96, 128, 3), np.uint8) for _ in range(n)])


@pytest.mark.parametrize("case", ["no videos", "unreadable video", "missing input", "too few labels",
                                  "unknown clip", "face never detected", "face never tracked"])
def test_bad_input_is_one_line_and_writes_no_model(case, synthetic_root, labels, tmp_path, monkeypatch):
    videos, out = synthetic_root / "video", tmp_path / "m.fcm"
    args = [videos, "-o", out, "--labels", labels]
    if case == "no videos":
        (tmp_path / "empty").mkdir()
        args[0], expected = tmp_path / "empty", "no videos"
    elif case == "unreadable video":
        (tmp_path / "bad.mp4").write_text("not a video\n")
        args[0], expected = tmp_path / "bad.mp4", "bad.mp4: cannot read video"
    elif case == "missing input":
        args[0], expected = tmp_path / "nothing.mp4", "nothing.mp4: no such video or folder"
    elif case == "too few labels":
        few = tmp_path / "few"
        write_labels(few, {("syn000", i): read_landmarks(open_corpus(synthetic_root).clips[0])[i]
                           for i in (0, 5, 10)})
        args[4], expected = few, "too few labelled frames: 3"
    elif case == "unknown clip":
        other = tmp_path / "other"
        write_labels(other, {("nobody", 0): np.zeros((68, 2)) + 50})
        args[4], expected = other, "labels clip 'nobody'"
    elif case == "face never detected":
        _noise_video(tmp_path / "noise.mp4")
        monkeypatch.setattr("facecast.enrol.detect.detect_clip",
                            fake_detector({"noise": np.full((12, 68, 2), np.nan, np.float32)}))
        args, expected = [tmp_path / "noise.mp4", "-o", out, "--auto"], "a face was never found"
    else:
        from dataclasses import replace

        from facecast.track.tracker import Tracker
        real = Tracker.track                                # every fit fails
        monkeypatch.setattr(Tracker, "track", lambda self, frame: replace(real(self, frame), lost=True))
        expected = "the face was never found: tracking kept 0 of the 108 training frames"
    code, stdout, err = enrol_cli(*args)
    assert code == 2 and stdout == ""
    assert err.count("\n") == 1 and err.startswith("facecast: error: ") and expected in err, err
    assert not out.exists()


def test_labels_or_auto_is_required(synthetic_root, tmp_path, capsys):
    code, _, err = run_cli(["enrol", synthetic_root / "video", "-o", tmp_path / "m.fcm"], capsys)
    assert code == 2 and "one of the arguments --auto --labels is required" in err


def test_detect_goes_with_auto_only(synthetic_root, labels, tmp_path):
    code, out, err = enrol_cli(synthetic_root / "video", "-o", tmp_path / "m.fcm", "--labels", labels,
                               "--detect", "sample")
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "--detect goes with --auto" in err and not (tmp_path / "m.fcm").exists()


# --------------------------------------------------------------------------- real data


@pytest.mark.corpus
@pytest.mark.skipif(not (GRID_ROOT / "video").is_dir(), reason=f"{GRID_ROOT} not present")
def test_auto_with_the_real_detector_on_one_grid_clip(tmp_path):
    pytest.importorskip("dlib")
    from facecast.enrol.detect import LandmarksExtraMissing, predictor_path
    try:
        predictor_path()
    except LandmarksExtraMissing as exc:
        pytest.skip(str(exc))
    clip = open_corpus(GRID_ROOT).clip("bbaf2n")
    result = enrol_json(clip.video, "-o", tmp_path / "s1.fcm", "--auto", "--auto-frames", 30)
    assert result["labelled_frames"] >= 25 and result["lost_frames"] == 0
    assert result["held_out_frames"] == 8 and result["held_out_psnr_db"] > 32
    tracked = np.load(tmp_path / "s1.work" / "tracked" / "bbaf2n.npy")
    corpus = read_landmarks(clip)           # dlib's own landmarks, so only roughly the truth
    assert np.mean([nme(t, g) for t, g in zip(tracked, corpus)]) < 0.03


def test_the_cli_offers_the_pipelines_detect_modes():
    from facecast.cli import enrol as cli_enrol
    from facecast.enrol import pipeline

    assert cli_enrol.DETECT_MODES == pipeline.DETECT_MODES
