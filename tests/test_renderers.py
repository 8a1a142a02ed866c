"""Renderer plugins (plugins/renderers.py, player/renderers.py): the contract every registered
renderer keeps, and the built-in's known answer."""

from __future__ import annotations

import numpy as np
import pytest

from facecast.model.procrustes import align_similarity
from facecast.params import FrameParams
from facecast.player.renderers import padded_c, renderers

RENDERERS = list(renderers)


def _frame(model, seed=0, n_c=None) -> tuple[FrameParams, np.ndarray]:
    """A face of the model at a random c, placed in a grey canvas of its own size."""
    rng = np.random.default_rng(seed)
    h, w = model.reference.size
    background = np.full((h + 16, w + 16, 3), 128, np.uint8)
    pose = align_similarity(model.mean_shape, model.reference.points + 8)
    n_c = model.t_combined if n_c is None else n_c
    c = rng.standard_normal(n_c) * np.sqrt(model.combined_variances[:n_c]) * 0.5
    return FrameParams(3, pose, c), background


def test_the_built_in_renderer_is_registered():
    assert "model" in renderers.names()


@pytest.mark.parametrize("renderer", RENDERERS, ids=[r.name for r in RENDERERS])
def test_renderer_contract(renderer, model):
    assert isinstance(renderer.name, str) and renderer.name and isinstance(renderer.description, str)
    renderer.prepare(model)
    frame, background = _frame(model)
    kept_bg, kept_c, kept_pose = background.copy(), frame.c.copy(), frame.pose.copy()
    out = renderer.render(model, frame, background)
    assert out.dtype == np.uint8 and out.shape == background.shape
    assert np.array_equal(background, kept_bg) and np.array_equal(frame.c, kept_c)   # inputs untouched
    assert np.array_equal(frame.pose, kept_pose)
    assert np.array_equal(out, renderer.render(model, frame, background))            # deterministic
    assert not np.array_equal(out, background)                                       # a face was drawn
    # a stream of fewer components than the model: the rest are zero
    short, _ = _frame(model, n_c=2)
    assert renderer.render(model, short, background).shape == background.shape


def test_the_model_renderer_is_the_models_own_render(model):
    renderer = renderers.get("model")
    frame, background = _frame(model, seed=1)
    expected = model.renderer.render(frame.pose, frame.c, background)
    assert np.array_equal(renderer.render(model, frame, background), expected)
    short, _ = _frame(model, seed=2, n_c=3)
    assert np.array_equal(renderer.render(model, short, background),
                          model.renderer.render(short.pose, padded_c(model, short.c), background))
