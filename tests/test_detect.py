"""Automatic landmarks (enrol/detect.py, ``facecast landmarks``): dlib's points on real and
synthetic faces, the face chosen among several, frames with none, the corpus written and
resumed, and the one-line error without the extra."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_helpers import run_cli
from facecast.corpus.reader import iter_video, open_corpus, read_landmarks
from facecast.corpus.synthetic import write_synthetic_corpus
from facecast.enrol import detect
from facecast.enrol.detect import (
    Detector,
    LandmarksExtraMissing,
    detect_clip,
    read_confidence,
    write_landmarks_corpus,
)

from facecast.errors import CorpusError, FacecastError

GRID_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid-s1"
GRID_CLIP = "bbaf2n"
on_grid = pytest.mark.skipif(not (GRID_ROOT / "video").is_dir(), reason=f"{GRID_ROOT} not present")


def nme(points, truth) -> np.ndarray:
    """Per frame: mean point distance over the inter-ocular distance (outer corners 36, 45)."""
    points, truth = np.atleast_3d(points).reshape(-1, 68, 2), np.asarray(truth).reshape(-1, 68, 2)
    iod = np.linalg.norm(truth[:, 36] - truth[:, 45], axis=1)
    return np.linalg.norm(points - truth, axis=2).mean(axis=1) / iod


@pytest.fixture(scope="module")
def extra():
    """Skip unless the extra is installed: dlib and the predictor file."""
    pytest.importorskip("dlib")
    try:
        detect.predictor_path()
    except LandmarksExtraMissing as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def grid_frame():
    """(frame 0 of a GRID clip, its corpus landmarks)."""
    video = GRID_ROOT / "video" / f"{GRID_CLIP}.mpg"
    return next(iter_video(video)), read_landmarks(GRID_ROOT / "landmarks" / f"{GRID_CLIP}.npy")[0]


# ---------------------------------------------------------------- without the extra


def test_without_dlib_one_line_error_naming_the_extra_and_exit_2(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "dlib", None)          # `import dlib` now fails
    video = tmp_path / "talker.mpg"
    video.write_bytes(b"not read: the extra is checked first")
    out = tmp_path / "corpus"
    code, _, err = run_cli(["landmarks", video, "-o", out], capsys)
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("facecast: error: ")
    assert 'pip install "facecast[landmarks]"' in err and "facecast label" in err
    assert not out.exists()                                  # nothing written
    with pytest.raises(LandmarksExtraMissing) as info:
        Detector()
    assert isinstance(info.value, FacecastError) and isinstance(info.value, ImportError)


def test_without_the_predictor_package_the_error_names_the_extra(monkeypatch):
    monkeypatch.setattr(detect, "PREDICTOR_PACKAGE", "facecast_no_such_predictor_package")
    with pytest.raises(LandmarksExtraMissing, match=r"facecast\[landmarks\]"):
        detect.predictor_path()


def test_bad_arguments_are_refused_before_any_work(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "talker.mpg").write_bytes(b"x")
    (b / "talker.mp4").write_bytes(b"x")
    with pytest.raises(CorpusError, match="talker.*taken twice"):
        write_landmarks_corpus([a, b], tmp_path / "out")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "README.md").write_text("no video here")
    with pytest.raises(CorpusError, match="no videos in this folder"):
        write_landmarks_corpus([tmp_path / "notes"], tmp_path / "out")
    with pytest.raises(CorpusError, match="no such video or folder"):
        write_landmarks_corpus([tmp_path / "missing.mpg"], tmp_path / "out")
    code, _, err = run_cli(["landmarks", a, "-o", tmp_path / "out", "--face", "0"], capsys)
    assert code == 2 and "--face" in err
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- one image


def test_a_frame_without_a_face_gives_nan_rows_and_nan_confidence(extra):
    detector = Detector()
    for image in (np.zeros((288, 360, 3), np.uint8), np.full((120, 90, 3), 128, np.uint8)):
        points, confidence = detector.landmarks(image)
        assert points.shape == (68, 2) and points.dtype == np.float32
        assert np.isnan(points).all() and np.isnan(confidence)


@pytest.mark.corpus
@on_grid
@pytest.mark.parametrize("scale", [0.4, 0.5, 2.0, 3.0])
def test_faces_of_other_sizes_are_found_and_placed(extra, grid_frame, scale):
    """GRID's face (~125 px box) at 0.4x and 0.5x (the finer search), 2x and 3x (the frame
    shrunk for detection): within 0.03 of the inter-ocular distance of the corpus's
    points scaled alike (pixel centres at integers)."""
    image, truth = grid_frame
    resized = cv2.resize(image, None, fx=scale, fy=scale,
                         interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC)
    detector, searched = Detector(), []
    real_detect = detector._detect
    detector._detect = lambda small, *rest: searched.append(small.shape) or real_detect(small, *rest)
    points, confidence = detector.landmarks(resized)
    assert np.isfinite(confidence)
    assert nme(points, (truth + 0.5) * scale - 0.5)[0] < 0.03
    assert max(max(shape[:2]) for shape in searched) <= detect.DETECT_SIDE   # the cost is bounded


def _paste(canvas, image, truth, scale, at):
    """Paste the face region of ``image`` into ``canvas`` at ``at`` scaled by ``scale``;
    returns where ``truth`` lands."""
    x0, y0, x1, y1 = 80, 110, 230, 280                    # GRID's face and some hair
    crop = image[y0:y1, x0:x1]
    small = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    h, w = small.shape[:2]
    canvas[at[1]:at[1] + h, at[0]:at[0] + w] = small
    return ((truth + 0.5 - (x0, y0)) * scale - 0.5 + at).astype(np.float32)


def two_faces(grid_frame, left_scale, right_scale):
    image, truth = grid_frame
    canvas = np.full((300, 600, 3), 110, np.uint8)
    left = _paste(canvas, image, truth, left_scale, (30, 40))
    right = _paste(canvas, image, truth, right_scale, (330, 30))
    return canvas, left, right


@pytest.mark.corpus
@on_grid
def test_the_largest_face_is_taken_and_face_2_the_other(extra, grid_frame):
    canvas, small, large = two_faces(grid_frame, 0.75, 1.1)
    points, _ = Detector().landmarks(canvas)
    assert nme(points, large)[0] < 0.05
    points, _ = Detector(face=2).landmarks(canvas)
    assert nme(points, small)[0] < 0.05
    points, confidence = Detector(face=3).landmarks(canvas)
    assert np.isnan(points).all() and np.isnan(confidence)


@pytest.mark.corpus
@on_grid
def test_the_face_followed_is_kept_when_another_grows_larger(extra, grid_frame):
    """The right face grows from 0.6x to 1.3x while the left stays at 0.9x: every frame
    keeps the left one; a reset chooses anew, the right one, now the largest."""
    detector = Detector()
    for right_scale in np.linspace(0.6, 1.3, 8):
        canvas, left, _ = two_faces(grid_frame, 0.9, right_scale)
        points, _ = detector.landmarks(canvas)
        assert nme(points, left)[0] < 0.05, right_scale
    detector.reset()
    canvas, _, right = two_faces(grid_frame, 0.9, 1.3)
    assert nme(detector.landmarks(canvas)[0], right)[0] < 0.05


@pytest.mark.corpus
@on_grid
def test_sparse_frames_choose_anew_after_a_second_unseen(extra, grid_frame, monkeypatch):
    """detect_clip on frames far apart: frame 0 shows the left face larger; from frame 1
    on the right one is. Frame 10 still follows the left face; frame 60, more than
    LOST_FRAMES later, takes the largest again, the right one."""
    before, left0, _ = two_faces(grid_frame, 1.1, 0.8)
    after, left, right = two_faces(grid_frame, 0.8, 1.1)
    n = 2 * detect.LOST_FRAMES + 20
    monkeypatch.setattr(detect, "iter_video", lambda video: iter([before] + [after] * (n - 1)))
    points, _ = detect_clip("in-memory", frames=[0, 10, 60])
    assert nme(points[0], left0)[0] < 0.05
    assert nme(points[10], left)[0] < 0.05
    assert nme(points[60], right)[0] < 0.05


# ---------------------------------------------------------------- clips


@pytest.mark.corpus
@on_grid
def test_a_grid_clip_agrees_with_the_corpus_landmarks(extra):
    """GRID's landmarks were made by this predictor on dlib's own box, so the bound is
    tight: median error 0.005 of the inter-ocular distance, none above 0.02, a face in
    every frame the corpus has one."""
    truth = read_landmarks(GRID_ROOT / "landmarks" / f"{GRID_CLIP}.npy")
    points, confidence = detect_clip(GRID_ROOT / "video" / f"{GRID_CLIP}.mpg")
    assert points.shape == truth.shape and points.dtype == np.float32
    assert confidence.shape == (len(truth),) and confidence.dtype == np.float32
    has_face = np.isfinite(truth).all(axis=(1, 2))
    assert np.isfinite(confidence[has_face]).all() and (confidence[has_face] > 0).all()
    error = nme(points[has_face], truth[has_face])
    assert np.median(error) <= 0.005 and error.max() <= 0.02


@pytest.mark.corpus
@on_grid
def test_only_the_frames_asked_for_are_detected(extra):
    video = GRID_ROOT / "video" / f"{GRID_CLIP}.mpg"
    truth = read_landmarks(GRID_ROOT / "landmarks" / f"{GRID_CLIP}.npy")
    points, confidence = detect_clip(video, frames=[3, 40])
    assert len(points) == len(truth)
    found = np.flatnonzero(np.isfinite(confidence))
    assert list(found) == [3, 40]
    assert np.isnan(np.delete(points, found, axis=0)).all()
    assert (nme(points[found], truth[found]) <= 0.02).all()
    with pytest.raises(CorpusError, match="frame 500 requested"):
        detect_clip(video, frames=[500])


# ---------------------------------------------------------------- the corpus


N_FRAMES = 10       # frames per clip of the small synthetic talker these tests detect


@pytest.fixture(scope="module")
def talker(tmp_path_factory) -> Path:
    """The synthetic talker, 3 clips of 10 frames: its own video/ and exact landmarks/."""
    return write_synthetic_corpus(tmp_path_factory.mktemp("talker"), n_clips=3,
                                  n_frames=N_FRAMES, progress=False)


def _sources(talker, tmp_path, n=2) -> Path:
    """A folder of ``n`` of the talker's videos of our own (their times may be changed)."""
    src = tmp_path / "src"
    src.mkdir()
    for video in sorted((talker / "video").iterdir())[:n]:
        shutil.copy2(video, src / video.name)
    return src


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): (p.lstat().st_ino, p.lstat().st_mtime_ns)
            for p in sorted(root.rglob("*"))}


def test_the_corpus_opens_holds_the_faces_and_builds(extra, talker, tmp_path, capsys):
    out = tmp_path / "corpus"
    summary = write_landmarks_corpus([talker / "video"], out, progress=False)
    corpus = open_corpus(out)
    names = [c.name for c in corpus.clips]
    assert names == sorted(p.stem for p in (talker / "video").iterdir())
    assert summary["clips"] == summary["written"] == len(names) and summary["detection_rate"] == 1.0
    for clip in corpus.clips:
        assert clip.video.is_symlink()
        points = read_landmarks(clip)
        truth = read_landmarks(talker / "landmarks" / f"{clip.name}.npy")
        assert points.shape == truth.shape
        # The synthetic face is drawn, not photographed: dlib places its points within
        # 0.1 of the inter-ocular distance (median 0.05, benchmarks/bench_detect.py).
        assert np.median(nme(points, truth)) < 0.1
        confidence = read_confidence(out, clip.name)
        assert confidence.shape == (len(points),) and np.isfinite(confidence).all()
    code, _, err = run_cli(["build", out, "-o", tmp_path / "talker.fcm", "--variance", "0.9", "-q"], capsys)
    assert code == 0, err
    from facecast.model.modelio import load_model
    assert load_model(tmp_path / "talker.fcm").meta["n_train"] == summary["frames"]


def test_a_second_run_skips_and_rewrites_nothing(extra, talker, tmp_path, capsys):
    src, out = _sources(talker, tmp_path), tmp_path / "corpus"
    code, stdout, err = run_cli(["landmarks", src, "-o", out, "--json", "-q"], capsys)
    assert code == 0, err
    assert json.loads(stdout)["written"] == 2
    before = _snapshot(out)
    code, stdout, err = run_cli(["landmarks", src, "-o", out, "--json", "-q"], capsys)
    assert code == 0, err
    summary = json.loads(stdout)
    assert (summary["written"], summary["skipped"]) == (0, 2)
    assert _snapshot(out) == before
    # A source that changed is done again, and only that one.
    changed = sorted(src.iterdir())[1]
    os.utime(changed, ns=(changed.stat().st_atime_ns, changed.stat().st_mtime_ns + 10**9))
    summary = write_landmarks_corpus([src], out, progress=False)
    assert [c["clip"] for c in summary["per_clip"] if not c["skipped"]] == [changed.stem]


@pytest.mark.parametrize("stage", ["detecting", "writing the scores", "placing the video"])
def test_a_run_killed_mid_clip_leaves_whole_files_and_resumes(extra, talker, tmp_path,
                                                              monkeypatch, stage):
    src, out = _sources(talker, tmp_path), tmp_path / "corpus"
    first, second = sorted(p.stem for p in src.iterdir())
    if stage == "detecting":
        calls = {"n": 0}
        real = Detector.landmarks

        def landmarks(self, image):
            calls["n"] += 1
            if calls["n"] == N_FRAMES + 5:             # inside the second clip
                raise KeyboardInterrupt
            return real(self, image)
        monkeypatch.setattr(Detector, "landmarks", landmarks)
    elif stage == "writing the scores":
        real_save = detect._save_npy

        def save(path, array):
            if path.parent.name == "detect" and path.stem == second:
                raise KeyboardInterrupt
            real_save(path, array)
        monkeypatch.setattr(detect, "_save_npy", save)
    else:
        real_place = detect._place_video

        def place(source, target, copy):
            if source.stem == second:
                raise KeyboardInterrupt
            real_place(source, target, copy)
        monkeypatch.setattr(detect, "_place_video", place)
    with pytest.raises(KeyboardInterrupt):
        write_landmarks_corpus([src], out, progress=False)
    monkeypatch.undo()
    assert [c.name for c in open_corpus(out).clips] == [first]     # the second is not in it
    assert not [p for p in out.rglob(".*")]                        # no temporary files left
    assert not (out / "detect" / f"{second}.json").exists()
    summary = write_landmarks_corpus([src], out, progress=False)
    assert [(c["clip"], c["skipped"]) for c in summary["per_clip"]] == [(first, True), (second, False)]
    assert [c.name for c in open_corpus(out).clips] == [first, second]


def test_copy_and_the_corpus_own_video_folder(extra, talker, tmp_path):
    src, out = _sources(talker, tmp_path), tmp_path / "corpus"
    write_landmarks_corpus([src], out, copy=True, progress=False)
    for video in src.iterdir():
        target = out / "video" / video.name
        assert not target.is_symlink() and target.read_bytes() == video.read_bytes()
    # The corpus's own videos given as input (landmarks redone, here because --copy
    # changed): each video is its own source and must be kept, not replaced by a link to
    # itself.
    before = {p.name: p.read_bytes() for p in (out / "video").iterdir()}
    summary = write_landmarks_corpus([out / "video"], out, copy=False, progress=False)
    assert summary["written"] == 2 and summary["detected"] > 0
    assert {p.name: p.read_bytes() for p in (out / "video").iterdir()} == before
    # Another face rank, with one face in view: no clip has a face, so nothing is written
    # and the run is one error naming the videos.
    with pytest.raises(CorpusError, match="no face found in any frame"):
        write_landmarks_corpus([out / "video"], out, face=2, copy=False, progress=False)
    assert {p.name: p.read_bytes() for p in (out / "video").iterdir()} == before
    assert not any(p.is_symlink() for p in (out / "video").iterdir())
    (out / "video" / f"{min(before).rsplit('.', 1)[0]}.mp4").write_bytes(b"another")
    with pytest.raises(CorpusError, match="already holds a video"):
        write_landmarks_corpus([src], out, progress=False)
