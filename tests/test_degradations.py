"""The contract every degradation plugin must keep, run over every registered plugin.

Level 0 is no degradation; every objective distance the observer uses grows with
the level (on the synthetic talker, and on a real GRID clip when the corpus is
there); bad levels and clips are clear errors; a constant clip stays constant.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facecast.errors import FacecastError, PluginError
from facecast.perceptual.measures import MEASURES, distances
from facecast.perceptual.movies import degraded, load_view
from facecast.plugins.degradations import (PAPER_ORDER, Degradation, DegradationError, degrade,
                                           degradations, warp_weights)
from facecast.plugins.registry import Registry

NAMES = degradations.names()
GRID_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid-s1"


@pytest.fixture(scope="module")
def view(synthetic_corpus):
    return load_view(synthetic_corpus.clips[-1], max_frames=16)


def test_the_papers_four_are_registered():
    assert set(PAPER_ORDER) <= set(NAMES)
    assert degradations.group == "facecast.degradations"


@pytest.mark.parametrize("name", NAMES)
def test_level_zero_is_the_clip_itself(name, view):
    clip = view.crop(view.frames)
    out = degrade(name, clip, 0.0, view.size)
    assert out.dtype == np.uint8 and out.shape == clip.shape
    assert np.array_equal(out, clip)


@pytest.mark.parametrize("name", NAMES)
def test_every_distance_grows_with_the_level(name, view):
    original = view.original
    ladder = [distances(original, degraded(view, name, lv), view.masks)
              for lv in np.linspace(0, 1, 6)]
    for m in MEASURES:
        values = [d[m] for d in ladder]
        assert values[0] == 0.0
        assert all(b >= a - 1e-9 for a, b in zip(values, values[1:])), (m, values)
        assert values[-1] > values[1] > 0, (m, values)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=4, deadline=None)
@given(a=st.floats(0, 1), b=st.floats(0, 1))
def test_monotone_between_any_two_levels(name, view, a, b):
    lo, hi = sorted((a, b))
    d_lo = distances(view.original, degraded(view, name, lo), view.masks)
    d_hi = distances(view.original, degraded(view, name, hi), view.masks)
    # small slack: rounding to 8 bits can reverse two levels a hair apart
    for m in MEASURES:
        assert d_hi[m] >= d_lo[m] * (1 - 0.02) - 1e-6, (m, lo, hi, d_lo[m], d_hi[m])


@pytest.mark.parametrize("name", NAMES)
def test_a_constant_clip_stays_constant(name):
    clip = np.full((9, 40, 30, 3), 77, np.uint8)
    assert np.array_equal(degrade(name, clip, 0.7, 30.0), clip)


@pytest.mark.parametrize("name", NAMES)
def test_the_same_call_gives_the_same_clip(name, view):
    clip = view.crop(view.frames)
    assert np.array_equal(degrade(name, clip, 0.37, view.size), degrade(name, clip, 0.37, view.size))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("level", [-0.01, 1.01, float("nan")])
def test_a_level_outside_0_1_names_the_level(name, level):
    with pytest.raises(DegradationError, match="level"):
        degrade(name, np.zeros((3, 8, 8, 3), np.uint8), level, 8.0)


@pytest.mark.parametrize("name", NAMES)
def test_a_bad_clip_names_the_frames(name):
    with pytest.raises(DegradationError, match="frames"):
        degrade(name, np.zeros((8, 8, 3), np.uint8), 0.5, 8.0)
    with pytest.raises(DegradationError, match="frames"):
        degrade(name, np.zeros((2, 8, 8, 3), np.float32), 0.5, 8.0)
    with pytest.raises(FacecastError, match="size"):
        degrade(name, np.zeros((2, 8, 8, 3), np.uint8), 0.5, 0.0)


def test_warp_weights_known_answers():
    anchor, w = warp_weights(10, 0.0, 4)
    assert np.array_equal(anchor, [0, 0, 0, 0, 4, 4, 4, 4, 8, 8]) and not w.any()
    assert np.array_equal(warp_weights(10, 1.0, 4)[1], np.ones(10))
    # half of each 4-frame period frozen: frames 0, 1 of each show the anchor (frame 0 is it)
    assert np.array_equal(warp_weights(8, 0.5, 4)[1], [1, 1, 0, 0, 1, 1, 0, 0])
    assert np.allclose(warp_weights(4, 0.6, 4)[1], [1, 1, 0.4, 0])
    # nested: what a level freezes, every higher level freezes at least as much
    levels = np.linspace(0, 1, 21)
    ws = np.stack([warp_weights(50, a, 7)[1] for a in levels])
    assert np.all(np.diff(ws, axis=0) >= 0)


def test_temporal_warp_shows_a_slide_show_at_level_one():
    clip = np.random.default_rng(0).integers(0, 255, (12, 4, 4, 3), dtype=np.uint8)
    out = degrade("temporal_warp", clip, 1.0, 4.0, fps=5.0)        # period 5 frames
    assert np.array_equal(out, clip[[0, 0, 0, 0, 0, 5, 5, 5, 5, 5, 10, 10]])


def test_unknown_degradation_lists_the_known_ones():
    with pytest.raises(PluginError, match="gaussian_blur"):
        degradations.get("sepia")


def test_a_plugin_without_apply_is_refused():
    registry = Registry("degradation", Degradation, "facecast.tests.degradations")

    class NoApply:
        name = "broken"
        description = "has no apply"

    with pytest.raises(PluginError, match="apply"):
        registry.register(NoApply())


@pytest.mark.corpus
@pytest.mark.parametrize("name", NAMES)
def test_every_distance_grows_with_the_level_on_grid(name, grid_clip_view):
    view = grid_clip_view
    ladder = [distances(view.original, degraded(view, name, lv), view.masks)
              for lv in np.linspace(0, 1, 6)]
    for m in MEASURES:
        values = [d[m] for d in ladder]
        # 1e-3 relative slack: once a temporal blur is longer than the clip it has
        # saturated at the clip's mean, and 8-bit rounding alone moves SSIM by ~1e-5
        assert all(b >= a * (1 - 1e-3) for a, b in zip(values, values[1:])), (m, values)
        assert values[-1] > 2 * values[1] > 0, (m, values)


@pytest.fixture(scope="module")
def grid_clip_view():
    if not (GRID_ROOT / "video").is_dir():
        pytest.skip(f"corpus not found at {GRID_ROOT}")
    from facecast.corpus.reader import open_corpus
    from facecast.perceptual.movies import complete_clips
    clip = complete_clips(open_corpus(GRID_ROOT, clips=160))[-1]     # one the 100-clip models never saw
    return load_view(clip, max_frames=16)
