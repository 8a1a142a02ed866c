"""Tests for the synthetic talker: exact geometry, determinism, lossless corpus."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facecast.corpus import synthetic as S

SIZE = (160, 128)


@pytest.fixture(scope="module")
def clip3():
    return S.synthetic_clip(3)


# --- shapes -------------------------------------------------------------------

def test_base_shape_is_a_centred_frontal_face():
    b = S.base_shape()
    assert b.shape == (68, 2) and b.dtype == np.float64
    np.testing.assert_allclose(b.mean(axis=0), 0.0, atol=1e-12)
    y = b[:, 1]
    # y points down: brows above eyes above nose tip above mouth above chin
    assert y[17:27].max() < y[36:48].min() < y[30] < y[48:68].min() < y[8]
    assert b[8, 1] == y[0:17].max()  # chin is the lowest jaw point
    # subject's right features are on the image left
    assert b[36:42, 0].max() < 0 < b[42:48, 0].min()
    assert b[0, 0] < b[8, 0] < b[16, 0]
    # mirror symmetric under the iBUG left/right permutation
    mirror = np.r_[16:-1:-1, 26:16:-1, 27:31, 35:30:-1, 45, 44, 43, 42, 47, 46,
                   39, 38, 37, 36, 41, 40, 54:47:-1, 59:54:-1, 64:59:-1, 67:64:-1]
    assert sorted(mirror) == list(range(68))
    flipped = b[mirror] * [-1, 1]
    np.testing.assert_allclose(flipped, b, atol=1e-12)
    # face width about 2 units: "unit-ish"
    assert 1.5 < np.ptp(b[:, 0]) < 2.5


@pytest.mark.parametrize("eye,smile", [(0.0, 0.0), (1.0, 0.0), (0.5, 1.0), (0.3, -1.0)])
def test_closed_mouth_inner_lips_coincide(eye, smile):
    s = S.talker_shape(0.0, eye, smile)
    for a, b in ((62, 66), (61, 67), (63, 65)):
        np.testing.assert_array_equal(s[a], s[b])


def test_open_mouth_separates_inner_lips_and_drops_jaw():
    closed, wide = S.talker_shape(0.0, 1.0), S.talker_shape(1.0, 1.0)
    for a, b in ((62, 66), (61, 67), (63, 65)):
        assert wide[b, 1] - wide[a, 1] > 0.15
    assert wide[8, 1] > closed[8, 1] + 0.1
    # brows, eyes and nose do not move with the mouth
    np.testing.assert_array_equal(wide[17:48], closed[17:48])
    # opening is monotone
    gaps = [np.linalg.norm(S.talker_shape(o, 1.0)[66] - S.talker_shape(o, 1.0)[62])
            for o in np.linspace(0, 1, 6)]
    assert np.all(np.diff(gaps) > 0)


def test_eye_open_zero_closes_lids():
    shut, wide = S.talker_shape(0.3, 0.0), S.talker_shape(0.3, 1.0)
    for a, b in ((37, 41), (38, 40), (43, 47), (44, 46)):
        np.testing.assert_array_equal(shut[a], shut[b])
        assert wide[b, 1] - wide[a, 1] > 0.08


def test_smile_moves_corners_out_and_up():
    n, s = S.talker_shape(0.2, 1.0, 0.0), S.talker_shape(0.2, 1.0, 1.0)
    assert s[48, 0] < n[48, 0] and s[54, 0] > n[54, 0]
    assert s[48, 1] < n[48, 1] and s[54, 1] < n[54, 1]


@pytest.mark.parametrize("args", [(-0.1, 1.0, 0.0), (1.2, 1.0, 0.0), (0.5, 1.5, 0.0),
                                  (0.5, 0.5, 2.0), (float("nan"), 1.0, 0.0)])
def test_talker_shape_rejects_out_of_range(args):
    with pytest.raises(ValueError):
        S.talker_shape(*args)


@settings(max_examples=40, deadline=None)
@given(scale=st.floats(0.1, 200.0), angle=st.floats(-np.pi, np.pi),
       tx=st.floats(-500, 500), ty=st.floats(-500, 500))
def test_pose_shape_is_an_exact_similarity(scale, angle, tx, ty):
    b = S.base_shape()
    p = S.pose_shape(b, scale, angle, tx, ty)
    assert p.shape == (68, 2) and p.dtype == np.float64
    db = np.linalg.norm(b[:, None] - b[None], axis=-1)
    dp = np.linalg.norm(p[:, None] - p[None], axis=-1)
    np.testing.assert_allclose(dp, scale * db, rtol=1e-9, atol=1e-9 * scale)
    # angles (with orientation) preserved: compare normalised cross and dot products
    i, j, k = 8, 30, 45
    u, v = b[j] - b[i], b[k] - b[i]
    pu, pv = p[j] - p[i], p[k] - p[i]
    cos_b = u @ v / (np.linalg.norm(u) * np.linalg.norm(v))
    cos_p = pu @ pv / (np.linalg.norm(pu) * np.linalg.norm(pv))
    crs = lambda a, c: a[0] * c[1] - a[1] * c[0]  # noqa: E731
    sin_b = crs(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
    sin_p = crs(pu, pv) / (np.linalg.norm(pu) * np.linalg.norm(pv))
    assert abs(cos_b - cos_p) < 1e-9 and abs(sin_b - sin_p) < 1e-9
    # the origin goes to (tx, ty)
    np.testing.assert_allclose(S.pose_shape(np.zeros((1, 2)), scale, angle, tx, ty), [[tx, ty]])


def test_pose_shape_direction_convention():
    p = S.pose_shape(np.array([[1.0, 0.0]]), 2.0, np.pi / 2, 10.0, 20.0)
    np.testing.assert_allclose(p, [[10.0, 22.0]], atol=1e-12)


def test_texture_mesh_never_folds():
    ref, tri = S._mesh()

    def areas(p):
        a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
        return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])

    a_ref = areas(ref)
    assert np.all(a_ref > 0)
    for o, e, s in itertools.product(np.linspace(0, 1, 6), np.linspace(0, 1, 4), np.linspace(-1, 1, 5)):
        pts = S._extend(S.pose_shape(S.talker_shape(o, e, s), 40.0, 0.3, 80.0, 60.0))
        assert np.all(areas(pts) >= -1e-9), (o, e, s)


# --- clips --------------------------------------------------------------------

def test_clip_is_deterministic_and_index_dependent(clip3):
    again = S.synthetic_clip(3)
    assert again.name == clip3.name == "syn003"
    np.testing.assert_array_equal(again.frames, clip3.frames)
    np.testing.assert_array_equal(again.landmarks, clip3.landmarks)
    assert again.words == clip3.words
    other = S.synthetic_clip(4)
    assert not np.array_equal(other.frames, clip3.frames)
    assert not np.array_equal(other.landmarks, clip3.landmarks)


def test_clip_types_and_frames_are_renders_of_landmarks(clip3):
    assert clip3.frames.shape == (50, 128, 160, 3) and clip3.frames.dtype == np.uint8
    assert clip3.landmarks.shape == (50, 68, 2) and clip3.landmarks.dtype == np.float32
    for i in (0, 17, 49):
        np.testing.assert_array_equal(S.render_face(clip3.landmarks[i], SIZE), clip3.frames[i])


@pytest.mark.parametrize("size", [SIZE, (360, 288)])
def test_landmarks_inside_image_with_margin(size):
    w, h = size
    for idx in range(6):
        lm = S.synthetic_clip(idx, n_frames=50, size=size).landmarks if size == SIZE else \
            S.synthetic_clip(idx, n_frames=8, size=size).landmarks
        margin = 0.04 * w
        assert lm[..., 0].min() > margin and lm[..., 0].max() < w - 1 - margin
        assert lm[..., 1].min() > margin and lm[..., 1].max() < h - 1 - margin
        width = np.ptp(lm[:, 0:17, 0], axis=1)
        assert np.all((0.35 * w < width) & (width < 0.65 * w))  # about half the width


def test_clip_motion_mouth_blinks_and_head(clip3):
    lm = clip3.landmarks.astype(np.float64)
    gap = np.linalg.norm(lm[:, 66] - lm[:, 62], axis=1)
    lid = np.linalg.norm(lm[:, 41] - lm[:, 37], axis=1)
    assert gap.max() > 5.0 and np.any(gap == 0.0)
    assert np.any(lid == 0.0) and lid.max() > 2.0
    centre = lm[:, 27:36].mean(axis=1)
    assert np.ptp(centre[:, 0]) > 1.0 and np.ptp(centre[:, 1]) > 0.5
    tilt = np.arctan2(*(lm[:, 45] - lm[:, 36])[:, ::-1].T)
    assert np.ptp(tilt) > 0.01
    # mouth shut exactly during silence
    t = (np.arange(50) + 0.5) / 25
    for a, b, w in clip3.words:
        if w == "sil":
            inside = (t >= a) & (t <= b)
            assert np.all(gap[inside] == 0.0)


def test_words_are_a_grid_sentence_covering_the_clip():
    for idx in range(5):
        c = S.synthetic_clip(idx, n_frames=30)
        words = c.words
        assert [w for _, _, w in words][0] == "sil" == words[-1][2]
        assert len(words) == 8
        for (_, _, w), group in zip(words[1:-1], S.GRID_VOCABULARY):
            assert w in group
        assert words[0][0] == 0.0 and words[-1][1] == pytest.approx(30 / 25)
        for (a0, b0, _), (a1, b1, _) in zip(words, words[1:]):
            assert b0 == a1 and a0 < b0
        assert words[-1][0] < words[-1][1]


# --- rendering ----------------------------------------------------------------

def test_render_changes_mouth_but_not_far_background():
    pose = (40.0, 0.05, 80.0, 62.0)
    closed = S.pose_shape(S.talker_shape(0.0, 1.0), *pose)
    wide = S.pose_shape(S.talker_shape(1.0, 1.0), *pose)
    a, b = S.render_face(closed, SIZE), S.render_face(wide, SIZE)
    assert a.shape == (128, 160, 3) and a.dtype == np.uint8
    diff = np.abs(a.astype(int) - b.astype(int)).sum(axis=2)
    x0, y0 = np.floor(wide[60:68].min(0)).astype(int)
    x1, y1 = np.ceil(wide[60:68].max(0)).astype(int)
    assert diff[y0:y1, x0:x1].mean() > 60  # the mouth region changed a lot
    # far from either head outline nothing changed, and it is the background
    import cv2
    mask = np.zeros((128, 160), np.uint8)
    for lm in (closed, wide):
        cv2.fillPoly(mask, [np.round(S.face_outline(lm)).astype(np.int32)], 1)
    far = cv2.dilate(mask, np.ones((7, 7), np.uint8)) == 0
    assert far.mean() > 0.4
    assert np.all(diff[far] == 0)
    bg = S.render_face(np.full((68, 2), -1000.0), SIZE)  # face off-screen
    np.testing.assert_array_equal(a[far], bg[far])
    assert bg.reshape(-1, 3).std(axis=0).min() > 5  # background is not flat


def test_render_draws_dark_mouth_teeth_and_eyes():
    lm = S.pose_shape(S.talker_shape(1.0, 1.0), 40.0, 0.0, 80.0, 62.0)
    img = S.render_face(lm, SIZE).astype(int)
    import cv2
    m_in = np.zeros((128, 160), np.uint8)
    cv2.fillPoly(m_in, [np.round(lm[60:68]).astype(np.int32)], 1)
    mouth = img[m_in.astype(bool)]
    lum = mouth.mean(axis=1)
    assert (lum < 70).mean() > 0.15 and (lum > 190).any()  # dark cavity, white teeth
    eye = np.zeros((128, 160), np.uint8)
    cv2.fillPoly(eye, [np.round(lm[36:42]).astype(np.int32)], 1)
    e = img[eye.astype(bool)].mean(axis=1)
    assert e.max() > 200 and e.min() < 60  # sclera and iris
    shut = S.render_face(S.pose_shape(S.talker_shape(1.0, 0.0), 40.0, 0.0, 80.0, 62.0), SIZE).astype(int)
    assert np.abs(shut - img)[eye.astype(bool)].mean() > 30


def test_render_rejects_bad_landmarks():
    with pytest.raises(ValueError):
        S.render_face(np.zeros((67, 2)), SIZE)
    with pytest.raises(ValueError):
        S.render_face(np.full((68, 2), np.nan), SIZE)


def test_render_speed():
    lm = S.synthetic_clip(1, n_frames=5).landmarks[0]
    t = time.perf_counter()
    for _ in range(50):
        S.render_face(lm, SIZE)
    assert time.perf_counter() - t < 1.5  # typically ~0.1 s


# --- corpus -------------------------------------------------------------------

def test_written_corpus_round_trips(tmp_path):
    n_frames = 12
    root = S.write_synthetic_corpus(tmp_path / "syn", n_clips=2, n_frames=n_frames, progress=False)
    assert root == tmp_path / "syn"
    S.write_synthetic_corpus(root, n_clips=2, n_frames=n_frames, progress=False)  # idempotent
    assert sorted(p.name for p in (root / "video").iterdir()) == ["syn000.mkv", "syn001.mkv"]
    for i in range(2):
        clip = S.synthetic_clip(i, n_frames=n_frames)
        frames = S.read_video_frames(root / "video" / f"{clip.name}.mkv")
        assert frames.dtype == np.uint8 and np.array_equal(frames, clip.frames)
        lm = np.load(root / "landmarks" / f"{clip.name}.npy")
        assert lm.dtype == np.float32 and np.array_equal(lm, clip.landmarks)
        rows = [line.split() for line in (root / "align" / f"{clip.name}.align").read_text().splitlines()]
        assert len(rows) == 8
        starts, ends = [int(r[0]) for r in rows], [int(r[1]) for r in rows]
        assert starts[0] == 0 and ends[-1] == n_frames * 1000 and starts[1:] == ends[:-1]
        assert [r[2] for r in rows] == [w for _, _, w in clip.words]
        assert [s / 25000 for s in starts] == [a for a, _, _ in clip.words]
    assert S.lossless_pix_fmt() in ("rgb24", "gbrp", "bgr0", "bgra")
