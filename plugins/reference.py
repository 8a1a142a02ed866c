"""Reference-shape plugins: the shape every training image is warped to.

====================  ===================================================
name                  reference shape
====================  ===================================================
``mean`` (default)    the Procrustes mean shape
``canonical``         the mean shape with the eyes and mouth magnified
                      (``enlarge``, default 1.5), so the appearance model
                      spends more of its pixels on them (design paper 5.2.2,
                      Figure 5)
====================  ===================================================

A plugin maps the mean shape (p, 2), in any units, to a shape in the same
units; the model builder then scales the result to the pixel budget, so
plugins compare at an equal number of model pixels.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from facecast.errors import PluginError
from facecast.plugins.registry import Registry

# iBUG 68-point regions that "canonical" magnifies.
REGIONS = {"right_eye": range(36, 42), "left_eye": range(42, 48), "mouth": range(48, 68)}


class ReferenceShape(Protocol):
    """What a reference-shape plugin provides."""

    name: str
    defaults: Mapping[str, float]

    def make(self, mean_shape: np.ndarray, **params: float) -> np.ndarray:
        """The reference shape (p, 2) for ``mean_shape`` (p, 2)."""
        ...


def check_params(plugin: ReferenceShape, params: Mapping[str, float] | None) -> dict[str, float]:
    """Merge ``params`` over the plugin's defaults; unknown keys name the plugin."""
    merged = dict(plugin.defaults)
    for key, value in (params or {}).items():
        if key not in merged:
            raise PluginError(f"reference {plugin.name!r}: unknown parameter {key!r}; "
                              f"known: {', '.join(sorted(merged)) or 'none'}")
        merged[key] = float(value)
    return merged


@dataclass(frozen=True)
class MeanReference:
    name: str = "mean"
    defaults: Mapping[str, float] = field(default_factory=dict)

    def make(self, mean_shape: np.ndarray, **params: float) -> np.ndarray:
        return np.array(mean_shape, dtype=np.float64)


@dataclass(frozen=True)
class CanonicalReference:
    """Magnify the eyes and mouth about their centres with a smooth radial fall-off.

    A point at distance r from a region's centre moves to ``r * m(r)``, with
    ``m(r) = 1 + (k - 1) exp(-(r/R)^2)`` and R 1.5 times the region's radius.
    ``r m(r)`` is increasing for k < 3.2, so one region never folds the mesh;
    the builder still checks every triangle and refuses a folded reference.
    """

    name: str = "canonical"
    defaults: Mapping[str, float] = field(default_factory=lambda: {"enlarge": 1.5})

    def make(self, mean_shape: np.ndarray, enlarge: float = 1.5) -> np.ndarray:
        if not 1.0 <= enlarge <= 3.0:
            raise PluginError(f"reference 'canonical': enlarge must be in [1, 3], got {enlarge}")
        shape = np.array(mean_shape, dtype=np.float64)
        if len(shape) != 68:
            raise PluginError(f"reference 'canonical': needs the 68 iBUG landmarks, got {len(shape)}")
        out = shape.copy()
        for idx in REGIONS.values():
            pts = shape[list(idx)]
            centre = pts.mean(axis=0)
            radius = 1.5 * np.linalg.norm(pts - centre, axis=1).max()
            d = shape - centre
            r2 = (d ** 2).sum(axis=1) / radius ** 2
            out += d * ((enlarge - 1.0) * np.exp(-r2))[:, None]
        return out


reference_shapes: Registry[ReferenceShape] = Registry(
    "reference shape", ReferenceShape, "facecast.reference_shapes")
reference_shapes.register(MeanReference())
reference_shapes.register(CanonicalReference())
