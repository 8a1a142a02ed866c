"""The tracker's matrices kept beside the model (track/precompute.py), the frame budget of
a fit (deadline, cut short, skipped) and the folded projection, on the synthetic talker."""

from __future__ import annotations

import time

import numpy as np
import pytest
from facecast.model.combined import project
from facecast.model.modelio import load_model
from facecast.track import precompute
from facecast.track.aam import FittingModel, model_appearance, to_gray
from facecast.track.precompute import (
    FORMAT_VERSION,
    blas_threads,
    fitting_model_for,
    fitting_path,
    load_levels,
    save_levels,
)
from facecast.track.tracker import FoldedProjection, Tracker

from facecast.files import write_bytes


@pytest.fixture()
def model_copy(model_file, tmp_path):
    """The default synthetic model in a folder of its own (each test its own cache file)."""
    path = tmp_path / "talker.fcm"
    path.write_bytes(model_file.read_bytes())
    return path, load_model(path)


@pytest.fixture(scope="module")
def frames(synthetic_corpus):
    from facecast.corpus.reader import iter_video, read_landmarks
    clip = synthetic_corpus.clips[-1]               # held out
    return list(iter_video(clip))[:8], read_landmarks(clip)[:8]


def _same_levels(a: FittingModel, b: FittingModel) -> None:
    assert len(a.levels) == len(b.levels)
    for la, lb in zip(a.levels, b.levels):
        for name in ("bary", "template", "basis", "update", "pull", "warp_basis"):
            x, y = getattr(la, name), getattr(lb, name)
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)
        assert (la.stride, la.sigma, la.n_shape) == (lb.stride, lb.sigma, lb.n_shape)


def test_levels_are_kept_beside_the_model_and_read_back_exactly(model_copy, frames):
    path, model = model_copy
    first, where = fitting_model_for(model, path)
    assert where.startswith("computed, kept") and fitting_path(path).is_file()
    second, where = fitting_model_for(model, path)
    assert where.startswith("read from")
    _same_levels(first, second)
    _same_levels(first, FittingModel(model))          # what the tracker computed before
    images, truth = frames
    a = Tracker(model, first, start=truth[0]).track_all(images)
    b = Tracker(model, second, start=truth[0]).track_all(images)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.landmarks, y.landmarks)
        np.testing.assert_array_equal(x.frame.c, y.frame.c)


def _damage(kind: str, path, model, fitting):
    """Spoil the kept file at ``path`` in one way."""
    key = precompute.levels_key(model.model_id, fitting.appearance, fitting.options)
    if kind == "truncated":
        data = path.read_bytes()
        write_bytes(path, data[:len(data) // 2])
    elif kind == "not an npz":
        write_bytes(path, b"\x00" * 1000)
    elif kind == "another model":
        save_levels(path, fitting, "0" * 32, key)
    elif kind == "other options":
        save_levels(path, fitting, model.model_id, "f" * 64)
    else:
        with np.load(path, allow_pickle=False) as z:
            arrays = dict(z)
        if kind == "old format":
            arrays["format"] = np.array(FORMAT_VERSION - 1)
        elif kind == "a level's shape":
            arrays["1_update"] = arrays["1_update"][:, :-1]
        elif kind == "NaN":
            arrays["0_basis"] = arrays["0_basis"].copy()
            arrays["0_basis"][0, 0] = np.nan
        elif kind == "a missing member":
            del arrays["1_pull"]
        elif kind == "a pickled member":
            arrays["0_template"] = np.array([object()], dtype=object)
        with open(path, "wb") as f:
            np.savez(f, **arrays)


@pytest.mark.parametrize("kind", ["truncated", "not an npz", "another model", "other options",
                                  "old format", "a level's shape", "NaN", "a missing member",
                                  "a pickled member"])
def test_a_foreign_stale_or_damaged_file_is_rebuilt_silently(model_copy, kind):
    path, model = model_copy
    fitting, _ = fitting_model_for(model, path)
    cache = fitting_path(path)
    _damage(kind, cache, model, fitting)
    key = precompute.levels_key(model.model_id, fitting.appearance, fitting.options)
    assert load_levels(cache, model.model_id, key, fitting.appearance, fitting.options) is None
    rebuilt, where = fitting_model_for(model, path)
    assert where.startswith("computed, kept")
    _same_levels(fitting, rebuilt)
    assert fitting_model_for(model, path)[1].startswith("read from")      # and rewritten whole


def test_other_options_or_another_appearance_are_not_served_the_kept_levels(model_copy):
    path, model = model_copy
    fitting_model_for(model, path)
    fewer, where = fitting_model_for(model, path, n_appearance=(10, 20))
    assert where.startswith("computed")
    assert fewer.levels[1].basis.shape[1] <= 21
    app = model_appearance(model)
    other = type(app)(app.reference, app.extension, app.mean + 1.0, app.modes, app.variances,
                      app.residual)
    assert fitting_model_for(model, path, other)[1].startswith("computed")


def test_a_folder_that_cannot_be_written_tracks_without_the_file(model_copy, monkeypatch):
    # As root a read-only mode does not stop a write, so the write itself is made to fail
    # as it does in a read-only folder.
    path, model = model_copy

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(precompute, "atomic_write", refuse)
    fitting, where = fitting_model_for(model, path)
    assert "not written: Permission denied" in where
    assert not fitting_path(path).exists()
    _same_levels(fitting, FittingModel(model))


def test_a_model_without_a_file_computes_its_levels(model):
    fitting, where = fitting_model_for(model, None)
    assert where == "computed (no model file)"
    _same_levels(fitting, FittingModel(model))


def test_fitting_model_refuses_levels_for_another_number_of_strides(model):
    levels = FittingModel(model).levels
    with pytest.raises(ValueError, match="levels"):
        FittingModel(model, strides=(4,), n_shape=(5,), n_appearance=(30,), levels=levels)


# ---------------------------------------------------------------- the frame budget


def test_a_fit_past_its_deadline_is_cut_short_and_says_so(loaded, frames):
    images, truth = frames
    fitting = FittingModel(loaded)
    gray = to_gray(images[1])
    start = truth[0] + 2.0                                  # off the face: the fit has work to do
    free = fitting.fit(gray, start, (5, 10))
    assert not free.cut_short and free.iterations > 0
    late = fitting.fit(gray, start, (5, 10), deadline=time.perf_counter() - 1.0)
    assert late.cut_short and late.iterations == 0
    far = fitting.fit(gray, start, (5, 10), deadline=time.perf_counter() + 60.0)
    assert not far.cut_short and far.iterations == free.iterations
    tracker = Tracker(loaded, fitting, start=truth[0])
    assert tracker.track(images[0], deadline=time.perf_counter() - 1.0).cut_short
    assert not tracker.track(images[1]).cut_short


def test_a_skipped_frame_repeats_the_last_parameters_under_the_next_pts(loaded, frames):
    images, truth = frames
    tracker = Tracker(loaded, FittingModel(loaded), start=truth[0])
    with pytest.raises(ValueError, match="no frame tracked yet"):
        tracker.skip()
    first = tracker.track(images[0])
    skipped = tracker.skip()
    assert skipped.start == "skipped" and skipped.frame.pts == first.frame.pts + 1
    np.testing.assert_array_equal(skipped.frame.c, first.frame.c)
    np.testing.assert_array_equal(skipped.frame.pose, first.frame.pose)
    after = tracker.track(images[2])
    assert after.frame.pts == first.frame.pts + 2 and after.start == "previous"


def test_the_folded_projection_is_the_models_own_projection(loaded, frames):
    images, truth = frames
    folded = FoldedProjection(loaded)
    for image, lm in zip(images, truth):
        pose, c = project(loaded, image, lm)
        pose2, c2 = folded(image, lm)
        np.testing.assert_allclose(pose2, pose, rtol=1e-12)
        np.testing.assert_allclose(c2, c, rtol=1e-4, atol=1e-4 * np.abs(c).max())


def test_blas_threads_limits_the_pools_within_the_block():
    threadpoolctl = pytest.importorskip("threadpoolctl")

    def blas():
        return [p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]

    if not blas():
        pytest.skip("no BLAS pool that threadpoolctl can see")
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        before = blas()
        with blas_threads(1):
            assert blas() == [1] * len(before)
        assert blas() == before
