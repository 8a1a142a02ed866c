"""Renderer plugins: how the player turns a frame's parameters into pixels.

``facecast play --renderer NAME`` picks one (default ``model``, the model's own
renderer: equation (2) and the piecewise-affine warp, segments drawn where open).
The registry, ``renderers``, lives with the built-in in player/renderers.py (it
needs the model, which sits above this layer); this module holds what a plugin
is written against.

A renderer is an object with ``name``, ``description`` and:

- ``prepare(model)``: called once per model before the display clock starts, so
  the first frame is not late (build matrices, upload textures);
- ``render(model, frame, background) -> image``: the face of ``frame`` (a
  ``FrameParams``: pts, pose, c of the stream's length, segment weights or None
  per segment) composited into a copy of ``background`` (RGB uint8, (h, w, 3));
  returns an RGB uint8 image of the same size and never modifies its inputs.

Register a third-party renderer through the ``facecast.renderers`` entry-point
group; ``tests/test_outputs.py`` runs one contract over every registered one.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from facecast.params import FrameParams

__all__ = ["Renderer"]


class Renderer(Protocol):
    name: str
    description: str

    def prepare(self, model) -> None: ...

    def render(self, model, frame: FrameParams, background: np.ndarray) -> np.ndarray: ...
