"""The renderer registry and the built-in renderer (plugins/renderers.py says what one is)."""

from __future__ import annotations

import numpy as np

from facecast.model.plate import plate_of
from facecast.params import FrameParams
from facecast.plugins.registry import Registry
from facecast.plugins.renderers import Renderer

__all__ = ["ModelRenderer", "face_mask", "renderers"]


def padded_c(model, c: np.ndarray) -> np.ndarray:
    """A stream's first n_c weights as the model's t_combined (the rest zero)."""
    return np.concatenate([c, np.zeros(model.t_combined - len(c))])


def face_mask(model, frame: FrameParams, size: tuple[int, int]) -> np.ndarray:
    """(h, w) bool: where the model's renderer draws the face of ``frame`` (its posed
    triangles, rasterised as model/combined.py does): the pixels a renderer comparison
    (the browser's against this one) is scored on."""
    from facecast.model.warp import rasterise

    r = model.renderer
    lm = r.landmarks(np.asarray(frame.pose, np.float64), padded_c(model, frame.c))
    h, w = size
    x0, y0 = np.floor(lm.min(axis=0)).astype(int)
    x1, y1 = np.ceil(lm.max(axis=0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    mask = np.zeros(size, bool)
    if x1 > x0 and y1 > y0:
        mask[y0:y1, x0:x1] = rasterise(lm, r.triangles, (y1 - y0, x1 - x0), (x0, y0)) >= 0
    return mask


class ModelRenderer:
    """The model's own renderer: equation (2), the warp, and the segments that are open."""

    name = "model"
    description = "the model's renderer (equation (2), piecewise-affine warp, open segments)"

    def prepare(self, model) -> None:
        model.renderer.render(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(model.t_combined),
                              np.zeros((32, 32, 3), np.uint8))
        if plate_of(model) is not None:
            from facecast.model.plate import alpha_renderer
            alpha_renderer(model, plate_of(model))       # its matrices too, before frame 1

    def render(self, model, frame: FrameParams, background: np.ndarray) -> np.ndarray:
        pose = np.asarray(frame.pose, dtype=np.float64)
        c = padded_c(model, frame.c)
        segments = frame.segments
        if getattr(model, "segments", ()) and any(w is not None for w in segments):
            from facecast.model.segments import render_with_segments
            weights = list(segments) + [None] * (len(model.segments) - len(segments))
            return render_with_segments(model, pose, c, weights[:len(model.segments)], background)
        plate = plate_of(model)
        if plate is not None:
            # A codec model with a background plate: the face blended in by its alpha, which
            # goes through the warp as its colour does (spec/model.md "Background plate").
            from facecast.model.plate import composite
            return composite(model, plate, pose, c, background)
        return model.renderer.render(pose, c, background)


renderers: Registry[Renderer] = Registry("renderer", Renderer, "facecast.renderers")
renderers.register(ModelRenderer())
