"""The renderer registry and the built-in renderer (plugins/renderers.py says what one is)."""

from __future__ import annotations

import numpy as np

from facecast.params import FrameParams
from facecast.plugins.registry import Registry
from facecast.plugins.renderers import Renderer

__all__ = ["ModelRenderer", "renderers"]


def padded_c(model, c: np.ndarray) -> np.ndarray:
    """A stream's first n_c weights as the model's t_combined (the rest zero)."""
    return np.concatenate([c, np.zeros(model.t_combined - len(c))])


class ModelRenderer:
    """The model's own renderer: equation (2), the warp, and the segments that are open."""

    name = "model"
    description = "the model's renderer (equation (2), piecewise-affine warp, open segments)"

    def prepare(self, model) -> None:
        model.renderer.render(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(model.t_combined),
                              np.zeros((32, 32, 3), np.uint8))

    def render(self, model, frame: FrameParams, background: np.ndarray) -> np.ndarray:
        pose = np.asarray(frame.pose, dtype=np.float64)
        c = padded_c(model, frame.c)
        segments = frame.segments
        if getattr(model, "segments", ()) and any(w is not None for w in segments):
            from facecast.model.segments import render_with_segments
            weights = list(segments) + [None] * (len(model.segments) - len(segments))
            return render_with_segments(model, pose, c, weights[:len(model.segments)], background)
        return model.renderer.render(pose, c, background)


renderers: Registry[Renderer] = Registry("renderer", Renderer, "facecast.renderers")
renderers.register(ModelRenderer())
