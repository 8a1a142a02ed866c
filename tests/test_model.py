"""The combined model (model/combined.py, build.py, modelio.py) on the synthetic talker, and on GRID."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from facecast.model.build import build_model
from facecast.model.combined import check_c, check_landmarks, instance, project, render, shape_params
from facecast.model.modelfile import read_model_file, write_model_file
from facecast.model.modelio import load_model, model_info, save_model
from facecast.model.procrustes import apply_pose
from facecast.model.warp import sample_frame, signed_areas
from facecast.corpus.reader import Corpus, iter_labelled_frames, open_corpus
from facecast.errors import ModelError, ModelFileError
from facecast.model.regions import LEFT_EYE, MOUTH, RIGHT_EYE, hull_mask, psnr_from_mse

# GRID s1, read in place beside the checkout (never copied into it).
from facecast.evaluation.reconstruct import reconstruct
GRID_ROOT = Path(__file__).resolve().parents[1].parent / "shared/data/grid-s1"

TRAIN_FRAMES = [("syn000", 0), ("syn000", 13), ("syn001", 7), ("syn002", 29)]
HELD_OUT_FRAMES = [("syn003", 2), ("syn003", 15), ("syn003", 27)]


def frames(corpus, pairs):
    return [(image, lm) for _c, _i, image, lm in
            iter_labelled_frames(corpus, progress=False, frames=pairs)]


@pytest.fixture(scope="module")
def train_frames(train_corpus):
    return frames(train_corpus, TRAIN_FRAMES)


@pytest.fixture(scope="module")
def held_out_frames(held_out_corpus):
    return frames(held_out_corpus, HELD_OUT_FRAMES)


def noise_background(shape, seed=0):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


# --- reconstruction at 100 % ---------------------------------------------------------

def test_full_shape_model_reproduces_training_landmarks(full_model, train_frames):
    m = full_model
    for _image, lm in train_frames:
        pose, b_s = shape_params(m, lm)
        shape = (m.mean_shape.ravel() + m.shape_modes @ b_s).reshape(-1, 2)
        np.testing.assert_allclose(apply_pose(pose, shape), lm, atol=1e-4)


def test_full_appearance_model_reproduces_training_appearance(full_model, train_frames):
    m = full_model
    for image, lm in train_frames:
        g = sample_frame(m.reference, image, lm).ravel()
        b_a = m.appearance_modes.T @ (g - m.appearance_mean)
        rebuilt = m.appearance_mean + m.appearance_modes @ b_a
        np.testing.assert_allclose(rebuilt, g, atol=0.05)


def test_project_then_instance_at_full_variance_reproduces_training_frames(full_model, train_frames):
    m = full_model
    for image, lm in train_frames:
        pose, c = project(m, image, lm)
        landmarks, appearance = instance(m, pose, c)
        np.testing.assert_allclose(landmarks, lm, atol=1e-3)
        np.testing.assert_allclose(appearance, sample_frame(m.reference, image, lm), atol=0.05)


def test_instance_shapes_and_types(model):
    landmarks, appearance = instance(model, np.array([40.0, 0.0, 80.0, 64.0]), np.zeros(1))
    assert landmarks.shape == (68, 2) and landmarks.dtype == np.float64
    assert appearance.shape == (model.reference.n_pixels, 3) and appearance.dtype == np.float32
    # c = 0 is the mean face
    np.testing.assert_allclose(appearance.ravel(), model.appearance_mean, atol=1e-4)
    np.testing.assert_allclose(landmarks, apply_pose([40.0, 0.0, 80.0, 64.0], model.mean_shape),
                               atol=1e-9)


def well_conditioned(model, landmarks) -> np.ndarray:
    """Mask pixels whose appearance survives a trip through the image.

    Two pixels or more inside the mask (the border reads the background too), in
    triangles whose area in the image is within a factor of two of the reference
    (relative to the whole face), and with no vertex shared with one that is not:
    a closed mouth squeezes its inner triangles to nothing, and what is not in
    the image cannot come back out of it.
    """
    ref = model.reference
    mask = np.zeros(ref.size, np.uint8)
    mask[ref.pixels[:, 1], ref.pixels[:, 0]] = 1
    inner = cv2.erode(mask, np.ones((5, 5), np.uint8))[ref.pixels[:, 1], ref.pixels[:, 0]] > 0
    ratio = signed_areas(landmarks, ref.triangles) / signed_areas(ref.points, ref.triangles)
    ratio /= np.median(ratio)
    squeezed = np.unique(ref.triangles[(ratio < 0.5) | (ratio > 2.0)])
    good = ~np.isin(ref.triangles, squeezed).any(axis=1)
    return inner & good[ref.tri_index]


def test_render_then_sample_returns_the_appearance(model, held_out_frames):
    m = model
    for image, lm in held_out_frames:
        pose, c = project(m, image, lm)
        landmarks, appearance = instance(m, pose, c)
        sel = well_conditioned(m, landmarks)
        assert sel.mean() > 0.7
        again = sample_frame(m.reference, render(m, pose, c, image), landmarks)
        err = (again - np.clip(appearance, 0, 255))[sel]
        assert psnr_from_mse(float(np.mean(err ** 2))) > 37.0
        assert np.median(np.abs(err)) < 1.0
        # a different face does not pass: the check has teeth
        other = instance(m, pose, c + 3 * np.sqrt(m.combined_variances))[1]
        err = (again - np.clip(other, 0, 255))[sel]
        assert psnr_from_mse(float(np.mean(err ** 2))) < 30.0


def test_psnr_rises_with_the_variance_kept(build, held_out_corpus):
    psnr = [reconstruct(build(v), held_out_corpus, progress=False)["psnr_db"]
            for v in (0.5, 0.8, 0.95, 1.0)]
    assert all(b > a + 0.1 for a, b in zip(psnr, psnr[1:])), psnr
    assert psnr[-1] > 28.0, psnr


# --- rendering -----------------------------------------------------------------------

def test_render_leaves_pixels_away_from_the_face_untouched(model, held_out_frames):
    image, lm = held_out_frames[0]
    pose, c = project(model, image, lm)
    background = noise_background(image.shape)
    kept = background.copy()
    out = render(model, pose, c, background)
    np.testing.assert_array_equal(background, kept)                # the input is not modified
    assert out.shape == background.shape and out.dtype == np.uint8
    landmarks = instance(model, pose, c)[0]
    near = hull_mask(landmarks, image.shape[:2], grow=2)
    np.testing.assert_array_equal(out[~near], background[~near])
    face = hull_mask(landmarks, image.shape[:2], grow=-3)
    assert (out[face] != background[face]).any(axis=1).mean() > 0.9  # the face is drawn


@pytest.mark.parametrize("tx, ty", [(-500.0, 64.0), (800.0, 64.0), (80.0, -400.0), (80.0, 900.0)],
                         ids=["left", "right", "above", "below"])
def test_render_of_a_face_off_the_frame_returns_the_background(model, tx, ty):
    background = noise_background((128, 160, 3), seed=1)
    out = render(model, np.array([40.0, 0.0, tx, ty]), np.zeros(model.t_combined), background)
    np.testing.assert_array_equal(out, background)
    assert out is not background


@pytest.mark.parametrize("tx, ty", [(5.0, 64.0), (155.0, 64.0), (80.0, 3.0), (158.0, 126.0)],
                         ids=["left-edge", "right-edge", "top-edge", "corner"])
def test_render_of_a_face_partly_off_the_frame(model, tx, ty):
    background = noise_background((128, 160, 3), seed=2)
    pose = np.array([40.0, 0.0, tx, ty])
    out = render(model, pose, np.zeros(model.t_combined), background)
    landmarks = instance(model, pose, np.zeros(1))[0]
    near = hull_mask(landmarks, (128, 160), grow=2)
    np.testing.assert_array_equal(out[~near], background[~near])
    assert (out != background).any()


# --- arguments -----------------------------------------------------------------------

def test_check_c_pads_short_and_rejects_long(model):
    t = model.t_combined
    padded = check_c(model, [1.5])
    assert padded.shape == (t,) and padded.dtype == np.float64
    assert padded[0] == 1.5 and np.all(padded[1:] == 0)
    np.testing.assert_array_equal(check_c(model, np.arange(t)), np.arange(t))
    pose = np.array([40.0, 0.0, 80.0, 64.0])
    short, full = instance(model, pose, [2.0]), instance(model, pose, padded * 2.0 / 1.5)
    np.testing.assert_array_equal(short[0], full[0])
    np.testing.assert_array_equal(short[1], full[1])
    with pytest.raises(ModelError, match=rf"c: has {t + 1} weights.*{t}"):
        check_c(model, np.zeros(t + 1))
    with pytest.raises(ModelError, match="c:"):
        render(model, pose, np.zeros(t + 3), np.zeros((128, 160, 3), np.uint8))


@pytest.mark.parametrize("bad", [np.zeros((67, 2)), np.zeros((68, 3)),
                                 np.full((68, 2), np.nan)], ids=["67", "3-columns", "nan"])
def test_project_rejects_bad_landmarks_by_name(model, bad):
    with pytest.raises(ModelError, match="landmarks"):
        check_landmarks(model, bad)
    with pytest.raises(ModelError, match="landmarks"):
        project(model, np.zeros((128, 160, 3), np.uint8), bad)


# --- the model file ------------------------------------------------------------------

@pytest.fixture(scope="module")
def saved(model, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "talker.fcm"
    model_id = save_model(model, path)
    return path, model_id


def test_save_load_round_trip_renders_identically(model, saved, held_out_frames):
    path, model_id = saved
    loaded = load_model(path)
    assert loaded.model_id == model_id and len(model_id) == 32
    assert load_model(path).model_id == model_id
    for image, lm in held_out_frames:
        pose, c = project(model, image, lm)
        pose2, c2 = project(loaded, image, lm)
        np.testing.assert_array_equal(pose, pose2)
        np.testing.assert_allclose(c, c2, rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(render(loaded, pose, c, image), render(model, pose, c, image))
        a, b = instance(loaded, pose, c), instance(model, pose, c)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    info = model_info(loaded)
    assert info["model_id"] == model_id
    assert info["t_combined"] == model.t_combined and info["n_pixels"] == model.reference.n_pixels


def test_saving_a_loaded_model_gives_the_same_id(saved, tmp_path):
    path, model_id = saved
    assert save_model(load_model(path), tmp_path / "again.fcm") == model_id


def test_model_ids_differ_between_models(build, saved, tmp_path):
    assert save_model(build(0.8), tmp_path / "other.fcm") != saved[1]


def _refused(path, *words):
    with pytest.raises(ModelFileError) as info:
        load_model(path)
    message = str(info.value)
    assert str(path) in message, message
    for w in words:
        assert w in message, message
    return message


@pytest.mark.parametrize("keep", [0, 10, 100, "half", "minus1"])
def test_load_refuses_a_truncated_file(saved, tmp_path, keep):
    data = saved[0].read_bytes()
    n = {"half": len(data) // 2, "minus1": len(data) - 1}.get(keep, keep)
    bad = tmp_path / "truncated.fcm"
    bad.write_bytes(data[:n])
    _refused(bad)


@pytest.mark.parametrize("where", ["header", "middle", "last"])
def test_load_refuses_a_flipped_byte(saved, tmp_path, where):
    data = bytearray(saved[0].read_bytes())
    at = {"header": 30, "middle": len(data) // 2, "last": len(data) - 1}[where]
    data[at] ^= 0x10
    bad = tmp_path / "flipped.fcm"
    bad.write_bytes(bytes(data))
    _refused(bad)


def test_load_refuses_a_png(tmp_path):
    ok, png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))
    assert ok
    bad = tmp_path / "picture.fcm"
    bad.write_bytes(png.tobytes())
    _refused(bad)


def test_load_refuses_a_missing_file(tmp_path):
    _refused(tmp_path / "nothing-here.fcm")


def _rewrite(saved, tmp_path, edit):
    """The saved model, rewritten through the container writer after ``edit(meta, arrays)``."""
    meta, arrays, _ = read_model_file(saved[0])
    arrays = {k: np.array(v) for k, v in arrays.items()}
    edit(meta, arrays)
    bad = tmp_path / "inconsistent.fcm"
    write_model_file(bad, meta, arrays)
    return bad


def _set(name, fn):
    def edit(meta, arrays):
        arrays[name] = fn(arrays[name], arrays)
    return edit


def _fold(points, arrays):
    tri = arrays["triangles"][0]
    points = points.copy()
    points[tri[0]] = points[tri[1]] + points[tri[2]] - points[tri[0]]
    return points


def _nan(a, arrays):
    a = a.copy()
    a[1, 0] = np.nan
    return a


INCONSISTENT = {
    "appearance_mean-length": (_set("appearance_mean", lambda a, _: a[:-3]), "appearance_mean"),
    "appearance_modes-rows": (_set("appearance_modes", lambda a, _: a[:-3]), "appearance_modes"),
    "shape_variances-length": (_set("shape_variances", lambda a, _: np.r_[a, 1.0]), "shape_variances"),
    "shape_modes-rows": (_set("shape_modes", lambda a, _: a[:-2]), "shape_modes"),
    "combined_modes-rows": (_set("combined_modes", lambda a, _: a[:-1]), "combined_modes"),
    "combined_variances": (_set("combined_variances", lambda a, _: a[:-1]), "combined_variances"),
    "mean_shape-points": (_set("mean_shape", lambda a, _: a[:-1]), "shape"),
    "triangle-landmark": (_set("triangles", lambda a, _: np.where(a == a.max(), 68, a).astype("<i4")),
                          "triangle"),
    "pixel-triangle": (_set("pixel_triangles", lambda a, ar: np.r_[a[:-1], len(ar["triangles"])]
                            .astype("<i4")), "pixel_triangles"),
    "pixels-dtype": (_set("pixels", lambda a, _: a.astype("<i8")), "pixels"),
    "nan": (_set("appearance_modes", _nan), "NaN"),
    "folded-reference": (_set("reference_points", _fold), "folded"),
    "missing-array": (lambda meta, arrays: arrays.pop("combined_modes"), "combined_modes"),
    "content-version": (lambda meta, arrays: meta.update(content_version=99), "version"),
    "foreign-format": (lambda meta, arrays: meta.update(format="something-else"), "format"),
    "shape_weight": (lambda meta, arrays: meta.update(shape_weight=-1.0), "shape_weight"),
}


@pytest.mark.parametrize("case", list(INCONSISTENT), ids=list(INCONSISTENT))
def test_load_refuses_inconsistent_arrays(saved, tmp_path, case):
    edit, word = INCONSISTENT[case]
    _refused(_rewrite(saved, tmp_path, edit), word)


def test_load_refuses_a_pixel_outside_the_reference_texture(saved, tmp_path):
    def edit(meta, arrays):
        limit = np.ceil(arrays["reference_points"].max(axis=0)).astype("<i4") + 2
        arrays["pixels"][0] = limit
    bad = _rewrite(saved, tmp_path, edit)
    try:
        m = load_model(bad)
    except ModelFileError as exc:
        assert str(bad) in str(exc)
        return
    render(m, np.array([40.0, 0.0, 80.0, 64.0]), np.zeros(1), np.zeros((128, 160, 3), np.uint8))
    pytest.fail("a model whose pixels lie outside its reference texture loaded")


# --- reference shapes ----------------------------------------------------------------

def _feature_share(ref) -> float:
    """Fraction of the model's pixels inside the mouth and eye hulls of the reference shape."""
    mask = (hull_mask(ref.points[MOUTH], ref.size) | hull_mask(ref.points[LEFT_EYE], ref.size)
            | hull_mask(ref.points[RIGHT_EYE], ref.size))
    return float(mask[ref.pixels[:, 1], ref.pixels[:, 0]].mean())


def test_canonical_reference_spends_more_pixels_on_mouth_and_eyes(build):
    mean, canonical = build(0.95), build(0.95, reference="canonical")
    assert canonical.meta["reference"] == {"name": "canonical", "params": {"enlarge": 1.5}}
    n0, n1 = mean.reference.n_pixels, canonical.reference.n_pixels
    assert abs(n1 - n0) <= 0.05 * n0, (n0, n1)
    assert _feature_share(canonical.reference) > 1.2 * _feature_share(mean.reference)
    # the triangles are the mean shape's, whatever the reference
    np.testing.assert_array_equal(canonical.reference.triangles, mean.reference.triangles)


def test_unknown_reference_is_refused_by_name(train_corpus):
    from facecast.errors import PluginError
    with pytest.raises(PluginError, match="'nope'.*canonical.*mean"):
        build_model(train_corpus, reference="nope", progress=False)


# --- real data -----------------------------------------------------------------------

@pytest.mark.corpus
@pytest.mark.skipif(not (GRID_ROOT / "video").is_dir(), reason=f"{GRID_ROOT} not present")
def test_grid_psnr_rises_with_variance_on_held_out_clips():
    corpus = open_corpus(GRID_ROOT)
    train = Corpus(corpus.root, corpus.clips[:6])
    test = Corpus(corpus.root, corpus.clips[6:8])
    psnr = {}
    for v in (0.7, 0.9, 0.95):
        model = build_model(train, variance=v, progress=False)[0]
        result = reconstruct(model, test, progress=False)
        assert result["frames"] >= 140
        psnr[v] = result["psnr_db"]
    assert psnr[0.7] < psnr[0.9] < psnr[0.95], psnr
    assert psnr[0.95] > 30.0, psnr


@pytest.mark.corpus
@pytest.mark.skipif(not (GRID_ROOT / "video").is_dir(), reason=f"{GRID_ROOT} not present")
def test_grid_render_never_samples_off_the_texture():
    # Regression: sliver triangles along the jaw used to send their edge pixels far
    # outside the reference texture, painting black dots on the cheek (24 pixels in
    # these 750 frames with the canonical reference, which stretches the cheeks). A
    # black pixel where the original face is bright can only come from such a miss.
    from facecast.corpus.reader import iter_labelled_frames

    corpus = open_corpus(GRID_ROOT)
    model = build_model(Corpus(corpus.root, corpus.clips[:5]), reference="canonical",
                        progress=False)[0]
    black, frames = 0, 0
    for _, _, image, landmarks in iter_labelled_frames(Corpus(corpus.root, corpus.clips[-10:]),
                                                       progress=False):
        pose, c = project(model, image, landmarks)
        rebuilt = render(model, pose, c, image)
        black += int(((rebuilt.sum(axis=2) < 30) & (image.sum(axis=2) > 150)).sum())
        frames += 1
    assert frames >= 700
    assert black == 0
